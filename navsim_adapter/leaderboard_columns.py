"""The leaderboard's columns and names, shared by its markdown table and its HTML page."""

from __future__ import annotations

from navsim_adapter.metrics.proposals import V1_METRICS, V2_COLUMNS, V2_METRICS

__all__ = ["SHORT_NAMES", "display_columns", "scenes_text", "short_name"]

#: NAVSIM CSV column -> (short name, long name), from the sub-metric tables.
SHORT_NAMES: dict[str, tuple[str, str]] = {
    m.column: (m.short, m.title) for m in (*V1_METRICS, *V2_METRICS)
}


def display_columns(metric_version: str | None) -> list[str]:
    """Metric columns in board order: the score first, then NAVSIM's order (NC DAC DDC TTC EP C)."""
    if metric_version == "v2":
        return ["score", *(c for c in V2_COLUMNS if c != "score")]
    order = ("no_at_fault_collisions", "drivable_area_compliance", "driving_direction_compliance",
             "time_to_collision_within_bound", "ego_progress", "comfort")  # fmt: skip
    return ["score", *order]


def short_name(column: str, metric_version: str | None) -> tuple[str, str]:
    if column == "score":
        return ("EPDMS", "extended PDM score (v2)") if metric_version == "v2" else (
            "PDMS", "PDM score (v1.1)")  # fmt: skip
    return SHORT_NAMES.get(column, (column, column))


def scenes_text(n: int) -> str:
    return f"{n} scene" if n == 1 else f"{n} scenes"

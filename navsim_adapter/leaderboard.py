"""A local leaderboard: entries in SQLite, rendered as Markdown or a static HTML page.

Each entry stores the name, metric version (``v1.1`` / ``v2``), split, the scene set it was scored
on (a hash of its tokens), the number of scenes, date, the run's config (JSON) and the per-metric
means of a results CSV (the ``average`` row NAVSIM writes). Scores are only comparable on the same
scenes, so entries are ranked within groups of one split and one scene set, never across them.
Every value is checked when an entry is added (numbers, finite, within [0, 1]); a name is given
once per version and split (``replace=True`` replaces the old entry).

Examples:
    >>> import tempfile, pathlib
    >>> db = Leaderboard(pathlib.Path(tempfile.mkdtemp()) / "lb.sqlite")
    >>> _ = db.add("cv", "v1.1", "navtest", {"score": 0.2, "no_at_fault_collisions": 0.7}, num_scenes=10)
    >>> _ = db.add("mlp", "v1.1", "navtest", {"score": 0.6, "no_at_fault_collisions": 0.9}, num_scenes=10)
    >>> [e["name"] for e in db.entries("v1.1")]
    ['mlp', 'cv']
"""

from __future__ import annotations

import csv
import datetime as dt
import hashlib
import json
import math
import sqlite3
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from navsim_adapter.leaderboard_columns import SHORT_NAMES, display_columns, scenes_text, short_name
from navsim_adapter.leaderboard_page import render_page

__all__ = [
    "SHORT_NAMES",
    "Leaderboard",
    "LeaderboardError",
    "Results",
    "display_columns",
    "read_results",
]

_SCHEMA = """
CREATE TABLE IF NOT EXISTS entries (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    name TEXT NOT NULL,
    metric_version TEXT NOT NULL,
    split TEXT NOT NULL,
    date TEXT NOT NULL,
    num_scenes INTEGER NOT NULL,
    config TEXT NOT NULL,
    metrics TEXT NOT NULL,
    scene_set TEXT NOT NULL DEFAULT ''
)
"""

#: metric column -> (NAVSIM's short name on its public board, the long name for tooltips).


class LeaderboardError(ValueError):
    """A bad leaderboard file, version, entry or results CSV."""


@dataclass(frozen=True)
class Results:
    """What a results CSV contributes to an entry."""

    metrics: dict[str, float]
    num_scenes: int
    version: str
    scene_set: str


def _scene_set(tokens: list[str]) -> str:
    return hashlib.sha1("\n".join(sorted(tokens)).encode()).hexdigest()[:10]


def _bad_value(column: str, value) -> str | None:
    """Why ``value`` cannot be ``column``'s mean (None: it can). A sub-score may be NaN where
    no scene defines it (v2 extended comfort without a previous frame); the score may not."""
    ok = isinstance(value, (int, float)) and not isinstance(value, bool)
    if not ok:
        return "is not a number"
    if math.isnan(value) and column != "score":
        return None
    if not math.isfinite(value) or not 0.0 <= value <= 1.0:
        return "must be a finite number in [0, 1]"
    return None


def _metric_value(path, column: str, value: str) -> float:
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise LeaderboardError(f"{path}: average {column} = {value!r} is not a number") from None
    why = _bad_value(column, number)
    if why:
        raise LeaderboardError(f"{path}: average {column} = {value!r} {why}")
    return number


def read_results(path: str | Path) -> Results:
    """The ``average`` row, scene count, version and scene set of a ``bevad score``/NAVSIM CSV.

    Raises:
        FileNotFoundError: no such file.
        LeaderboardError: no ``average`` row, no scene rows, or a value that is not a number in
            [0, 1] (names the column and the value).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"results CSV not found: {path}")
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    avg = [r for r in rows if r.get("token") == "average"]
    if not avg:
        raise LeaderboardError(
            f"{path}: no 'average' row; is this a bevad score / NAVSIM results CSV?"
        )
    tokens = [str(r.get("token")) for r in rows if r.get("token") != "average"]
    if not tokens:
        raise LeaderboardError(f"{path}: no scene rows besides 'average'")
    if len(set(tokens)) != len(tokens):
        raise LeaderboardError(f"{path}: a token appears twice; one row per scene")
    cols = [c for c in avg[0] if c not in ("token", "valid")]
    if "score" not in cols:
        raise LeaderboardError(f"{path}: no 'score' column")
    version = "v2" if "traffic_light_compliance" in cols else "v1.1"
    metrics = {c: _metric_value(path, c, avg[0][c]) for c in cols}
    return Results(metrics, len(tokens), version, _scene_set(tokens))


def _check_metrics(metrics: Mapping[str, float]) -> dict[str, float]:
    if "score" not in metrics:
        raise LeaderboardError("metrics need a 'score' (the mean per-scene PDMS/EPDMS)")
    out = {}
    for k, v in metrics.items():
        why = _bad_value(k, v)
        if why:
            raise LeaderboardError(f"metric {k} = {v!r} {why}")
        out[k] = float(v)
    return out


class Leaderboard:
    """Entries in one SQLite file.

    Args:
        path: the SQLite file.
        create: make the file when it is missing (``add``); False (``show``) refuses a missing
            file instead of creating an empty board under a mistyped name.
    """

    def __init__(self, path: str | Path, *, create: bool = True) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            if not create:
                raise LeaderboardError(
                    f"no leaderboard at {self.path} (mistyped? `bevad leaderboard add --db "
                    f"{self.path} ...` creates it)"
                )
            self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            with self._connect() as con:
                con.execute(_SCHEMA)
                columns = {row[1] for row in con.execute("PRAGMA table_info(entries)")}
                if "scene_set" not in columns:  # a board made before scene sets were recorded
                    con.execute("ALTER TABLE entries ADD COLUMN scene_set TEXT NOT NULL DEFAULT ''")
        except sqlite3.DatabaseError as err:
            raise LeaderboardError(f"{self.path} is not a leaderboard SQLite file ({err})") from err

    def _connect(self) -> sqlite3.Connection:
        return sqlite3.connect(self.path)

    def add(
        self,
        name: str,
        metric_version: str,
        split: str,
        metrics: Mapping[str, float],
        *,
        num_scenes: int,
        scene_set: str = "",
        config: Mapping | None = None,
        date: str | None = None,
        replace: bool = False,
    ) -> int:
        """Insert an entry; returns its id.

        Raises:
            LeaderboardError: an unknown version, an empty name, a name already on the board
                for this version and split (unless ``replace``), a bad metric value.
        """
        if metric_version not in ("v1.1", "v2"):
            raise LeaderboardError(f"metric_version {metric_version!r}: use 'v1.1' or 'v2'")
        name = str(name).strip()
        if not name:
            raise LeaderboardError("an entry needs a non-empty name")
        if not str(split).strip():
            raise LeaderboardError("an entry needs a non-empty split")
        metrics = _check_metrics(metrics)
        if int(num_scenes) < 1:
            raise LeaderboardError(f"num_scenes = {num_scenes!r} must be >= 1")
        date = date or dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%d %H:%M")
        with self._connect() as con:
            same = "name = ? AND metric_version = ? AND split = ?"
            old = con.execute(f"SELECT id FROM entries WHERE {same}", (name, metric_version, split))
            if old.fetchall():
                if not replace:
                    raise LeaderboardError(
                        f"{name!r} is already on the board for {metric_version} / {split}; "
                        "give another --name, or --replace to replace that entry"
                    )
                con.execute(f"DELETE FROM entries WHERE {same}", (name, metric_version, split))
            cur = con.execute(
                "INSERT INTO entries (name, metric_version, split, date, num_scenes, config, "
                "metrics, scene_set) VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                (
                    name,
                    metric_version,
                    split,
                    date,
                    int(num_scenes),
                    json.dumps(dict(config or {})),
                    json.dumps(metrics),
                    scene_set,
                ),
            )
            return int(cur.lastrowid)

    def entries(self, metric_version: str | None = None, split: str | None = None) -> list[dict]:
        """Entries, best score first."""
        query = (
            "SELECT id, name, metric_version, split, date, num_scenes, config, metrics, scene_set "
            "FROM entries"
        )
        where, args = [], []
        if metric_version:
            where.append("metric_version = ?")
            args.append(metric_version)
        if split:
            where.append("split = ?")
            args.append(split)
        if where:
            query += " WHERE " + " AND ".join(where)
        with self._connect() as con:
            rows = con.execute(query, args).fetchall()
        keys = ("id", "name", "metric_version", "split", "date", "num_scenes", "config",
                "metrics", "scene_set")  # fmt: skip
        out = [dict(zip(keys, r, strict=True)) for r in rows]
        for e in out:
            e["config"], e["metrics"] = json.loads(e["config"]), json.loads(e["metrics"])
        return sorted(out, key=lambda e: -e["metrics"].get("score", float("-inf")))

    def groups(self, metric_version: str | None = None, split: str | None = None) -> list[dict]:
        """Entries grouped by split and scene set (the only fair comparison), each ranked.

        Returns:
            ``[{"metric_version", "split", "scene_set", "num_scenes", "entries"}]`` by split,
            largest scene set first, then best entry first;
            entries carry their ``rank`` within the group. Entries from boards made before scene
            sets were recorded are grouped by split and scene count.
        """
        groups: dict[tuple, dict] = {}
        for e in self.entries(metric_version, split):
            key = (e["metric_version"], e["split"], e["scene_set"] or f"n={e['num_scenes']}")
            group = groups.setdefault(
                key,
                {"metric_version": key[0], "split": key[1], "scene_set": e["scene_set"],
                 "num_scenes": e["num_scenes"], "entries": []},
            )  # fmt: skip
            group["entries"].append({**e, "rank": len(group["entries"]) + 1})

        def order(g: dict) -> tuple:
            return g["split"], -g["num_scenes"], -g["entries"][0]["metrics"]["score"]

        return sorted(groups.values(), key=order)

    def to_markdown(self, metric_version: str | None = "v1.1", split: str | None = None) -> str:
        """One ranked table per split and scene set; scores in percent."""
        cols = display_columns(metric_version)
        parts = []
        for g in self.groups(metric_version, split):
            set_note = f", scene set {g['scene_set']}" if g["scene_set"] else ""
            parts.append(
                f"**{_md(g['metric_version'])}, split {_md(g['split'])}: "
                f"{scenes_text(g['num_scenes'])}{set_note}** (scores in %)\n"
            )
            header = ["#", "name", *(short_name(c, metric_version)[0] for c in cols),
                      "split", "scenes", "date"]  # fmt: skip
            lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
            for e in g["entries"]:
                values = [_percent(e["metrics"].get(c)) for c in cols]
                row = [str(e["rank"]), _md(e["name"]), *values, _md(e["split"]),
                       str(e["num_scenes"]), _md(e["date"])]  # fmt: skip
                lines.append("| " + " | ".join(row) + " |")
            parts.append("\n".join(lines) + "\n")
        if not parts:
            return "(no entries)\n"
        legend = ", ".join(
            f"{short_name(c, metric_version)[0]} = {short_name(c, metric_version)[1]}" for c in cols
        )
        return "\n".join(parts) + f"\n{legend}\n"

    def to_html(
        self,
        metric_version: str | None = "v1.1",
        split: str | None = None,
        title: str = "bevad leaderboard",
    ) -> str:
        """A static, sortable page (see :mod:`navsim_adapter.leaderboard_page`)."""
        return render_page(self.groups(metric_version, split), metric_version, title)


def _percent(value) -> str:
    if value is None:
        return ""
    return "n/a" if math.isnan(value) else f"{100 * value:.2f}"


def _md(text) -> str:
    """A table cell: ``|`` escaped, line breaks as spaces (both would break the table)."""
    text = str(text).replace("\\", "\\\\").replace("|", "\\|")
    return " ".join(text.splitlines()) if text else ""

"""``bevad demo``'s report: ``report.md`` (tables, loss curves, planned vs expert paths) and
``report.json``, from the stages' results (:func:`bevad.demo.run_demo`)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

__all__ = ["cut_routes", "fits_range", "pct", "write_report"]


def cut_routes(records) -> dict:
    """SR over the routes that ended on their own, and the routes the tick cap cut.

    A route cut at ``max_ticks`` (failure ``TickRuntime``) was neither finished nor failed: it
    counts in neither the numerator nor the denominator of SR, and is reported with its route
    completion (issue 12.6: the demo showed the expert at SR 33 % on routes it was only cut on).

    Returns:
        ``{"SR": percent or None, "ended": n, "cut": n, "cut_RC": mean RC percent or None}``.
    """
    cut = [r for r in records if r.failure == "TickRuntime"]
    ended = [r for r in records if r.failure != "TickRuntime"]
    return {
        "SR": 100.0 * float(np.mean([r.success for r in ended])) if ended else None,
        "ended": len(ended),
        "cut": len(cut),
        "cut_RC": float(np.mean([r.route_completion for r in cut])) if cut else None,
    }


def pct(value, digits: int = 1) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def fits_range(pdms_fits) -> str:
    """``[0.61, 0.63, 0.62]`` -> ``"mean of 3 fits, 61.0-63.0"`` (percent).

    >>> fits_range([0.61, 0.63, 0.62])
    'mean of 3 fits, 61.0-63.0'
    """
    return f"mean of {len(pdms_fits)} fits, {100 * min(pdms_fits):.1f}-{100 * max(pdms_fits):.1f}"


def _collection_rows(table: list[dict]) -> list[str]:
    """Markdown rows: expert success among the finished episodes, the cut ones apart."""
    out = []
    for r in table:
        rate = "-" if r["success_rate"] is None else f"{r['success_rate']:.0%}"
        cut = f"{r['cut']} (RC {r['cut_rc']:.0%})" if r["cut_rc"] is not None else str(r["cut"])
        out.append(
            f"| {r['scenario']} | {r['episodes']} | {r['frames']} | {r['success']}/{r['finished']}"
            f" ({rate}) | {cut} |"
        )
    return out


def _loss_curve(run: Path) -> tuple[list[float], list[float]]:
    import csv

    path = next((run / "logs").rglob("train/loss.csv"), None)
    if path is None:
        return [], []
    steps, values = [], []
    with path.open() as f:
        for row in csv.reader(f):
            try:
                steps.append(float(row[0]))
                values.append(float(row[1]))
            except (ValueError, IndexError):
                continue
    return steps, values


def write_report(cfg, stages: dict, timings: dict) -> Path:
    from bevad.report_plots import bev_plan_view, line_chart

    lines = ["# bevad demo", ""]
    lines += [f"Sizes: {cfg}", ""]
    lines += ["## Timings", "", "| stage | seconds |", "|---|---|"]
    lines += [f"| {k} | {v:.1f} |" for k, v in timings.items()]
    lines += [f"| total | {sum(timings.values()):.1f} |"]
    cap = f"{cfg.max_frames} frames" if cfg.max_frames else "none"
    lines += [
        "",
        "## Collection",
        "",
        f"Training: the `train_{cfg.episodes}` route instances, logged clean and under "
        f"{cfg.noise_draws} steering-noise draw(s) (the clean logs below). Held out: "
        f"{cfg.heldout} episodes on the evaluation maps, scored open loop. Cap per episode: "
        f"{cap}. Expert success counts only the episodes that reached their route's end (or "
        "failed); the ones cut by the cap are neither, and are listed with their mean route "
        "completion.",
        "",
        "| scenario | episodes | frames | expert success (finished) | cut (RC) |",
        "|---|---|---|---|---|",
    ]
    lines += _collection_rows(stages["collect"]["table"])
    curves = {
        label: curve
        for label, run in (("stage 1 (perception)", "perception"), ("stage 2 (planner)", "train"))
        if (curve := _loss_curve(cfg.out / run))[0]
    }
    if curves:
        line_chart(
            curves,
            cfg.out / "loss.png",
            title="training loss",
            x_label="optimizer step",
            y_label="loss",
            log_y=True,
        )
        lines += ["", "## Training", "", "![loss curves](loss.png)", ""]
    for label, key in (("stage 1", "perceive"), ("stage 2", "plan")):
        last = stages[key]["last"]
        lines += [
            f"- {label} {k}: {v:.4f}"
            for k, v in sorted(last.items())
            if k.startswith(("train/loss", "eval/"))
        ]
    score = stages["score"]
    lines += [
        "",
        f"## Open loop (PDMS on {score['num_scenes']} scenes of the held-out maps, in %)",
        "",
        "| planner | PDMS | NC | DAC | EP |",
        "|---|---|---|---|---|",
    ]
    for name, r in score["results"].items():
        # Percent, as `bevad score` and the leaderboard print them.
        label = f"{name} ({fits_range(r['pdms_fits'])})" if "pdms_fits" in r else name
        lines.append(
            f"| {label} | {100 * r['pdms']:.1f} | {100 * r.get('nc', float('nan')):.1f} | "
            f"{100 * r.get('dac', float('nan')):.1f} | {100 * r.get('ep', float('nan')):.1f} |"
        )
    if score["panels"]:
        bev_plan_view(score["panels"], cfg.out / "plans.png", titles=score.get("panel_titles"))
        lines += [
            "",
            "Planned (BevAD) vs expert paths, ego frame, x up:",
            "",
            "![plans](plans.png)",
        ]
    lines += [
        "",
        f"## Closed loop ({cfg.routes} held-out routes, at most {cfg.max_ticks} ticks)",
        "",
        f"Routes still running at {cfg.max_ticks} ticks are cut: SR counts only the routes that "
        f"ended on their own; DS and RC count every route. BevAD's PID brakes below "
        f"{cfg.brake_speed} m/s.",
        "",
        f"| agent | DS | SR % (ended) | RC | IR_s | IR_d | cut at {cfg.max_ticks} ticks (RC) |",
        "|---|---|---|---|---|---|---|",
    ]
    lines += [
        f"| {n} | {r['DS']:.1f} | {pct(r['SR'])} ({r['ended']}) | {r['RC']:.1f} | "
        f"{r['IR_s']:.2f} | {r['IR_d']:.2f} | "
        + (f"{r['cut']} (RC {r['cut_RC']:.0f} %) |" if r["cut"] else "0 |")
        for n, r in stages["drive"].items()
    ]
    path = cfg.out / "report.md"
    path.write_text("\n".join(lines) + "\n")
    (cfg.out / "report.json").write_text(
        json.dumps(
            {
                "timings": timings,
                "score": score["results"],
                "drive": stages["drive"],
                "perception": stages["perceive"]["last"],
                "train": stages["plan"]["last"],
            },
            indent=2,
            default=float,
        )
    )
    return path

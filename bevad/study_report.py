"""The report of ``bevad study``: the seed summary, ``report.md`` and its four plots.

Reads only the rows :func:`bevad.study.collect_rows` gathered from the stored evaluations, so a
report can be rebuilt at any time (``bevad study ... --report-only``) without evaluating again.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

__all__ = ["METRICS", "summarize_seeds", "write_report"]


def _plot(series: dict, references: dict, path: Path, *, xlabel: str, ylabel: str) -> Path:
    """One line per planner (markers at the evaluated points), references as dashed lines."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as err:
        raise ImportError("the study's plots need matplotlib: pip install 'bevad[viz]'") from err
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for name, (xs, ys) in series.items():
        ax.plot(xs, ys, marker="o", label=name)
    for i, (name, value) in enumerate(references.items()):
        ax.axhline(value, linestyle="--", color=f"C{len(series) + i}", label=name)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(f"{ylabel} against {xlabel}")
    ax.grid(alpha=0.3)
    ax.legend(fontsize="small")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


METRICS = ("PDMS", "DS", "SR", "RC", "IR_s", "IR_d", "samples_per_s")


def summarize_seeds(rows: list[dict]) -> list[dict]:
    """One line per (planner, split, variant) at its last step: the mean over seeds of each metric
    and the per-seed values (``values``: metric -> [(seed, value), ...])."""
    last: dict[tuple, dict] = {}
    for r in rows:
        key = (r["planner"], r["split"], r["variant"], r["seed"])
        if key not in last or r["step"] > last[key]["step"]:
            last[key] = r
    groups: dict[tuple, list[dict]] = {}
    for (planner, split, variant, _), r in sorted(last.items()):
        groups.setdefault((planner, split, variant), []).append(r)
    out = []
    order = sorted(groups, key=lambda g: (g[0], g[2], groups[g][0]["episodes"], g[1]))
    for planner, split, variant in order:
        rs = groups[planner, split, variant]
        line = {"planner": planner, "split": split, "variant": variant,
                "episodes": rs[0]["episodes"], "step": max(r["step"] for r in rs),
                "seeds": [r["seed"] for r in rs], "values": {}}  # fmt: skip
        for m in METRICS:
            vals = [(r["seed"], r[m]) for r in rs if m in r]
            if vals:
                line[m] = sum(v for _, v in vals) / len(vals)
                line["values"][m] = vals
        out.append(line)
    return out


def _number(metric: str, value: float) -> str:
    return {"PDMS": "{:.3f}", "IR_s": "{:.2f}", "IR_d": "{:.2f}"}.get(metric, "{:.1f}").format(
        value
    )


def _fmt(row: dict, metric: str) -> str:
    return _number(metric, row[metric]) if metric in row else "-"


def _cell(line: dict, metric: str) -> str:
    """The seed mean, then each seed's value when there are several."""
    if metric not in line:
        return "-"
    vals = line["values"][metric]
    text = _number(metric, line[metric])
    return text if len(vals) == 1 else f"{text} ({', '.join(_number(metric, v) for _, v in vals)})"


def write_report(cfg: Any, results: dict) -> Path:
    """``report.md`` (and its plots) under ``cfg.out`` from ``results`` (rows and references);
    ``cfg`` is the :class:`bevad.study.StudyConfig` (not imported: the study imports this)."""
    rows, refs = results["rows"], results["references"]
    summary = summarize_seeds(rows)
    largest = cfg.data_sizes[-1]
    plots = []
    base = [r for r in rows if not r["variant"]]
    for metric in ("PDMS", "DS"):
        ref_lines = {f"{n}": v[metric] for n, v in refs.items() if metric in v}
        by_steps, by_data = {}, {}
        for kind in cfg.planners:
            pts: dict[int, list[float]] = {}
            for r in base:
                if r["planner"] == kind and r["split"] == largest and metric in r:
                    pts.setdefault(r["step"], []).append(r[metric])
            if pts:
                by_steps[kind] = (sorted(pts), [sum(pts[k]) / len(pts[k]) for k in sorted(pts)])
            lines = [
                x for x in summary if x["planner"] == kind and not x["variant"] and metric in x
            ]
            lines.sort(key=lambda x: x["episodes"])
            if lines:
                by_data[kind] = ([x["episodes"] for x in lines], [x[metric] for x in lines])
        for axis, series, xlabel in (
            ("steps", by_steps, f"training steps ({largest})"),
            ("data", by_data, f"training episodes ({results.get('steps', cfg.steps)} steps)"),
        ):
            if series:
                path = cfg.out / f"{metric.lower()}_vs_{axis}.png"
                _plot(series, ref_lines, path, xlabel=xlabel, ylabel=f"{metric} (seed mean)")
                plots.append(path.name)
    where = cfg.eval_split or cfg.eval_scenes
    routes = cfg.route_suite or "held-out maps"
    lines = ["# bevad study", "", f"Sizes: {cfg}", "", f"Steps per run: {results.get('steps')}"]
    lines += ["", "## Timings (this process)", "", "| stage | seconds |", "|---|---|"]
    lines += [f"| {k} | {v:.1f} |" for k, v in results.get("timings", {}).items()]
    lines += ["", f"## Summary over seeds ({results.get('num_scenes', '?')} scenes of {where} open "
              f"loop, {cfg.routes} routes of {routes}, at most {cfg.max_ticks} ticks)", "",
              "Each cell: the mean over seeds (each seed's value).", ""]  # fmt: skip
    head = ["planner", "variant", "split", "episodes", "step", "seeds", *METRICS]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for x in summary:
        cells = [x["planner"], x["variant"] or "-", x["split"], str(x["episodes"]), str(x["step"]),
                 ",".join(map(str, x["seeds"])), *(_cell(x, m) for m in METRICS)]  # fmt: skip
        lines.append("| " + " | ".join(cells) + " |")
    lines += [
        "",
        "| reference | PDMS | DS | SR | RC | IR_s | IR_d |",
        "|---|---|---|---|---|---|---|",
    ]
    for n, v in refs.items():
        cells = [_fmt(v, m) for m in ("PDMS", "DS", "SR", "RC", "IR_s", "IR_d")]
        lines.append(f"| {n} | " + " | ".join(cells) + " |")
    lines += ["", "## Every evaluation", ""]
    head = ["planner", "variant", "split", "seed", "step", "PDMS", "DS", "SR", "RC", "IR_s", "IR_d"]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in sorted(
        rows, key=lambda r: (r["planner"], r["variant"], r["episodes"], r["seed"], r["step"])
    ):
        vals = [_fmt(r, m) for m in head[5:]]
        lines.append("| " + " | ".join([r["planner"], r["variant"] or "-", r["split"],
                                        str(r["seed"]), str(r["step"]), *vals]) + " |")  # fmt: skip
    lines += [""] + [f"![{p}]({p})" for p in plots]
    path = cfg.out / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path

"""A run directory's life: refuse to mix runs, replace one on request, trim logs on resume, and
say where everything is at the end.

``bevad train`` into a directory that already holds anything is refused unless ``--resume``
(continue the run there) or ``--overwrite`` (replace it) says what is meant, so a second run can
never silently mix its checkpoints and loss curves with the first one's. ``--overwrite`` removes
only what a run writes (``config.yaml``, ``checkpoints/``, ``logs/``) and refuses a directory that
holds no run, so ``output_dir=.`` cannot wipe a working directory.
"""

from __future__ import annotations

import csv
import logging
import shutil
from pathlib import Path

from bevad.config import ConfigError

log = logging.getLogger(__name__)

__all__ = ["RUN_ARTEFACTS", "check_run_dir", "clear_run", "run_summary", "trim_logs_after"]

#: what a training run writes into its output directory (and ``--overwrite`` removes).
RUN_ARTEFACTS = ("config.yaml", "checkpoints", "logs")


def _last_step(run_dir: Path) -> str | None:
    last = run_dir / "checkpoints" / "last"
    return last.read_text().strip() if last.is_file() else None


def check_run_dir(output_dir: str | Path, *, resume: bool = False, overwrite: bool = False) -> None:
    """Refuse ``output_dir`` unless it is empty, or ``resume``/``overwrite`` says what to do.

    Changes nothing on disk.

    Raises:
        ConfigError: naming the directory, what it holds and the flag that would accept it.
    """
    run_dir = Path(output_dir)
    if run_dir.exists() and not run_dir.is_dir():
        raise ConfigError(f"output_dir={run_dir} is a file, not a directory")
    held = sorted(p.name for p in run_dir.iterdir()) if run_dir.is_dir() else []
    last = _last_step(run_dir)
    if resume:
        if last is None:
            raise ConfigError(
                f"--resume: output_dir={run_dir} holds no checkpoint to continue "
                f"(no checkpoints/last); drop --resume to start a new run there"
            )
        return
    if not held:
        return
    is_run = any(name in RUN_ARTEFACTS for name in held)
    if overwrite:
        if not is_run:
            raise ConfigError(
                f"--overwrite: output_dir={run_dir} is not empty but holds no bevad run "
                f"({', '.join(held[:5])}); --overwrite only replaces a run, pick another output_dir"
            )
        return
    what = f"a run with checkpoints up to step {int(last)}" if last else ", ".join(held[:5])
    raise ConfigError(
        f"output_dir={run_dir} already holds {what}; continue it with --resume, replace it with "
        f"--overwrite, or pick another output_dir=DIR"
    )


def clear_run(output_dir: str | Path) -> list[str]:
    """Remove what a run wrote in ``output_dir`` (``--overwrite``); returns the removed names."""
    run_dir = Path(output_dir)
    removed = []
    for name in RUN_ARTEFACTS:
        path = run_dir / name
        if path.is_dir():
            shutil.rmtree(path)
        elif path.exists():
            path.unlink()
        else:
            continue
        removed.append(name)
    if removed:
        log.info("--overwrite: removed %s from %s", ", ".join(removed), run_dir)
    return removed


def trim_logs_after(log_dir: str | Path, step: int) -> int:
    """Drop the CSV metric rows logged after ``step`` (the checkpoint a resumed run starts from).

    A run killed between two checkpoints has logged steps its resumed run logs again; without
    this the curves would hold those steps twice. Returns the number of rows dropped.
    """
    dropped = 0
    for path in sorted(Path(log_dir).rglob("*.csv")):
        with path.open(newline="") as f:
            rows = list(csv.reader(f))
        keep = [r for r in rows if not r or not r[0].isdigit() or int(r[0]) <= step]
        if len(keep) == len(rows):
            continue
        dropped += len(rows) - len(keep)
        tmp = path.with_suffix(".csv.tmp")
        with tmp.open("w", newline="") as f:
            csv.writer(f).writerows(keep)
        tmp.replace(path)
    for path in sorted(Path(log_dir).glob("samples_rank*.txt")):
        # `step episode frame`, step counted before the optimizer step it feeds.
        lines = path.read_text().splitlines(keepends=True)
        keep = [line for line in lines if int(line.split()[0]) < step]
        if len(keep) != len(lines):
            dropped += len(lines) - len(keep)
            path.write_text("".join(keep))
    if dropped:
        log.info("resume: dropped %d log rows after step %d (they are logged again)", dropped, step)
    return dropped


#: the validation score that picks the best checkpoint: (scalar, higher is better).
_BEST_BY = (("eval/pdms", True), ("eval/l2_traj_2s", False), ("eval/l2_path_20m", False))


def _best_checkpoint(run_dir: Path, history: list[dict]) -> tuple[str, str, float] | None:
    """``(step dir, scalar, value)`` of the saved checkpoint with the best validation score."""
    saved = {int(p.name) for p in (run_dir / "checkpoints").glob("[0-9]*") if p.is_dir()}
    for key, higher in _BEST_BY:
        scored = [(h["step"], h[key]) for h in history if key in h and h["step"] in saved]
        if scored:
            step, value = (max if higher else min)(scored, key=lambda sv: sv[1])
            return f"{step:06d}", key, value
    return None


def _saved_history(checkpoint: Path) -> list[dict]:
    import torch

    state = torch.load(checkpoint / "training_state.pt", map_location="cpu", weights_only=False)
    return list(state.get("extra", {}).get("metrics_history", []))


def run_summary(
    cfg, last: dict[str, float], *, config: str | None = None, overrides: list[str] = ()
) -> str:
    """What ``bevad train`` prints at the end: where the run is, its last and best checkpoints,
    its last scalars with their names, and the next commands filled in.

    Args:
        cfg: the run's config.
        last: the last logged scalars.
        config: the config as given on the command line.
        overrides: the overrides given (repeated in the resume command, which must rebuild the
            same policy).
    """
    run_dir = Path(cfg.output_dir)
    step = _last_step(run_dir)
    ckpt = run_dir / "checkpoints" / step if step else None
    history = _saved_history(ckpt) if ckpt is not None else []
    lines = [f"run: {run_dir} ({cfg.steps} steps)"]
    lines.append(f"  last checkpoint: {ckpt}" if ckpt else "  no checkpoint was written")
    best = _best_checkpoint(run_dir, history)
    if best is not None:
        lines.append(
            f"  best checkpoint: {run_dir / 'checkpoints' / best[0]} ({best[1]} {best[2]:.4f})"
        )
    if last:
        lines.append("  last logged values:")
        width = max(len(k) for k in last)
        lines += [f"    {k.ljust(width)}  {v:.4g}" for k, v in sorted(last.items())]
    kept = [o for o in overrides if o.split("=")[0] not in ("output_dir", "steps")]
    resume = " ".join([*([config] if config else []), *kept, f"output_dir={run_dir}"])
    lines += [
        "next:",
        f"  train longer:  bevad train {resume} steps={cfg.steps * 2} --resume",
        f"  score:         bevad score --scenes LOGS --planner {run_dir} --out {run_dir / 'pdms.csv'}",
        f"  drive:         bevad drive --policy {run_dir} --out {run_dir / 'closed_loop'}",
    ]
    return "\n".join(lines)

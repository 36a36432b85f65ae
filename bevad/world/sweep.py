"""A seeded sweep of expert episodes over every scenario and map: crashes, success, infractions.

The world is only a benchmark if its own expert neither crashes it nor fails in it. The sweep
samples route-scenario instances with :func:`bevad.world.routes.sample_instances` over all
built-in maps (training and held-out), so every scenario meets every map it has trigger points
on and its parameters are drawn from their intervals; it simulates each with the expert,
without rendering, and reports per scenario:

* **crashes**: episodes where the world or the expert raised (with the traceback); must be 0;
* **cut**: episodes stopped by ``max_frames`` before they ended (only with a cap);
* **expert success** on the complete (not cut) episodes: route completed with no collision,
  red light or other infraction (the world's own outcome);
* collisions, red-light runs, other infractions and timeouts.

``benchmarks/sweep_world.py`` is the command; the table is in ``docs/world.md``.

Examples:
    >>> result = SweepResult([SweepEpisode(0, "RedLight", "town01", 5, 80, outcome={"success": True})])
    >>> row = result.table()[0]
    >>> row["name"], row["complete"], row["success_rate"], row["crashes"]
    ('RedLight', 1, 1.0, 0)
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import traceback
from collections import Counter
from collections.abc import Callable, Collection, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from typing import Any

__all__ = ["SweepEpisode", "SweepResult", "run_sweep", "sweep_episode", "sweep_plan"]

log = logging.getLogger(__name__)


@dataclass
class SweepEpisode:
    """What one expert episode of the sweep did."""

    index: int
    scenario: str
    map_id: str
    seed: int
    frames: int = 0
    cut: bool = False  # stopped by max_frames before the episode ended
    outcome: dict[str, Any] = field(default_factory=dict)
    error: str | None = None  # "Type: message" when it raised
    traceback: str | None = None

    @property
    def crashed(self) -> bool:
        return self.error is not None

    @property
    def complete(self) -> bool:
        return not self.crashed and not self.cut


def sweep_plan(episodes: int, seed: int, maps: Sequence[str] | None = None) -> list:
    """The sweep's instances: ``episodes`` over ``maps`` (default: every built-in map)."""
    from bevad.world.maps import BUILTIN_MAPS
    from bevad.world.routes import sample_instances

    return sample_instances(episodes, seed=seed, maps=tuple(maps or sorted(BUILTIN_MAPS)))


def sweep_episode(index: int, instance, max_frames: int | None = None) -> SweepEpisode:
    """Run one instance with the expert (no rendering); an exception is returned, not raised."""
    from bevad.world.sim import World

    ep = SweepEpisode(index, instance.scenario, instance.map_id, int(instance.seed))
    try:
        world = World(instance)
        world.reset()
        ep.frames = 1
        while not world.done:
            if max_frames is not None and ep.frames >= max_frames:
                ep.cut = True
                break
            world.step()
            ep.frames += 1
        ep.outcome = world.outcome()
    except Exception as err:
        ep.error, ep.traceback = f"{type(err).__name__}: {err}", traceback.format_exc()
    return ep


def _run_chunk(args: tuple) -> list[SweepEpisode]:
    items, max_frames = args
    return [sweep_episode(i, inst, max_frames) for i, inst in items]


@dataclass
class SweepResult:
    """Every episode of a sweep, in index order."""

    episodes: list[SweepEpisode]

    @property
    def crashes(self) -> list[SweepEpisode]:
        return [e for e in self.episodes if e.crashed]

    def _row(self, name: str, eps: list[SweepEpisode]) -> dict[str, Any]:
        done = [e for e in eps if e.complete]
        ok = sum(bool(e.outcome.get("success")) for e in done)
        other = Counter(i for e in done for i in e.outcome.get("infractions", []))
        return {
            "name": name,
            "episodes": len(eps),
            "crashes": sum(e.crashed for e in eps),
            "cut": sum(e.cut for e in eps),
            "complete": len(done),
            "success": ok,
            "success_rate": ok / len(done) if done else None,
            "collisions": sum(bool(e.outcome.get("collisions")) for e in done),
            "red_lights": sum(e.outcome.get("red_light_infractions", 0) > 0 for e in done),
            "timeouts": sum(e.outcome.get("reason") == "timeout" for e in done),
            "other_infractions": dict(sorted(other.items())),
            "frames": sum(e.frames for e in eps),
        }

    def table(self, by: str = "scenario") -> list[dict[str, Any]]:
        """Rows per ``scenario`` or ``map_id``, then ``total``."""
        groups: dict[str, list[SweepEpisode]] = {}
        for e in self.episodes:
            groups.setdefault(getattr(e, by), []).append(e)
        rows = [self._row(k, groups[k]) for k in sorted(groups)]
        return [*rows, self._row("total", self.episodes)]

    def format(self, by: str = "scenario") -> str:
        """A Markdown table of :meth:`table`."""
        head = (
            f"| {by} | episodes | crashes | cut | expert success (complete) | collisions "
            "| red lights | timeouts | other infractions |"
        )
        lines = [head, "|" + "---|" * 9]
        for r in self.table(by):
            rate = "-" if r["success_rate"] is None else f"{100 * r['success_rate']:.1f} %"
            other = ", ".join(f"{k} {v}" for k, v in r["other_infractions"].items()) or "0"
            name = f"**{r['name']}**" if r["name"] == "total" else r["name"]
            lines.append(
                f"| {name} | {r['episodes']} | {r['crashes']} | {r['cut']} "
                f"| {r['success']}/{r['complete']} ({rate}) | {r['collisions']} "
                f"| {r['red_lights']} | {r['timeouts']} | {other} |"
            )
        return "\n".join(lines)


def run_sweep(
    instances: Sequence,
    workers: int = 1,
    max_frames: int | None = None,
    chunk: int = 4,
    skip: Collection[int] = (),
    on_done: Callable[[list[SweepEpisode]], None] | None = None,
) -> SweepResult:
    """Run every instance with the expert (in ``workers`` processes); never raises per episode.

    Args:
        instances: the plan (:func:`sweep_plan`); episode ``i`` is ``instances[i]``.
        workers: processes (1: in this process).
        max_frames: cut episodes after this many frames (None: run each to its end).
        chunk: episodes per task.
        skip: indices not to run (done by an earlier, interrupted sweep).
        on_done: called with each finished chunk's episodes (to save them as they come).
    """
    items = [(i, inst) for i, inst in enumerate(instances) if i not in set(skip)]
    jobs = [(items[i : i + chunk], max_frames) for i in range(0, len(items), chunk)]
    out: list[SweepEpisode] = []

    def done(eps: list[SweepEpisode]) -> None:
        out.extend(eps)
        if on_done is not None:
            on_done(eps)
        log.info(
            "sweep: %d/%d episodes, %d crashes", len(out), len(items), sum(e.crashed for e in out)
        )

    if workers <= 1:
        for job in jobs:
            done(_run_chunk(job))
        return SweepResult(sorted(out, key=lambda e: e.index))
    with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as pool:
        for fut in as_completed([pool.submit(_run_chunk, job) for job in jobs]):
            done(fut.result())
    return SweepResult(sorted(out, key=lambda e: e.index))

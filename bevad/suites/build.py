"""Rebuild the shipped suite files after the world changes (maintenance; not run by users).

    python -m bevad.suites.build worldbench --version v2
    python -m bevad.suites.build worldtest-episodes --version v2
    bevad collect --split worldtest-v2 --out runs/worldtest --workers 2
    python -m bevad.suites.build worldtest-curate --version v2 --logs runs/worldtest
    python -m bevad.suites.build ego-mlp --out runs/ego_mlp.safetensors

``worldbench`` samples its routes on the held-out maps (uniform over scenarios, dealt in rounds,
so ``--per-scenario`` routes of each) and writes ``worldbench-<version>.json``.
``worldtest-episodes`` does the same for the worldtest episodes (another sampler seed, so the two
suites do not share routes by construction) and writes the file without tokens; after the logs
are collected, ``worldtest-curate`` scores every scene of them with constant velocity and the
expert's log (one PDM-Closed reference per scene, shared), applies
:func:`bevad.suites.worldtest.curate` and writes the kept tokens and the counts into the file.
``ego-mlp`` fits NAVSIM's ego-status MLP on expert episodes of the *training* maps (simulated,
not rendered), for the worldtest baseline. A changed world means a new version: the file name and
the leaderboard label change with it, so old results are never compared with new ones.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from bevad.suites.files import SuiteError, load_suite, write_suite
from bevad.suites.worldtest import CurationRule, curate

log = logging.getLogger(__name__)

WORLDBENCH_SEED = 20_000
WORLDTEST_SEED = 30_000
MLP_SEED = 40_000


def _sample(per_scenario: int, seed: int) -> list:
    from bevad.world.maps import EVAL_MAPS
    from bevad.world.routes import heldout_split
    from bevad.world.scenarios import scenario_names

    n = per_scenario * len(scenario_names())
    insts = heldout_split(n, seed=seed, maps=EVAL_MAPS)
    counts = Counter(i.scenario for i in insts)
    short = {s: counts.get(s, 0) for s in scenario_names() if counts.get(s, 0) < per_scenario}
    if short:
        raise SuiteError(f"scenarios with fewer than {per_scenario} routes on {EVAL_MAPS}: {short}")
    return insts


def _header(name: str, version: str, seed: int, per_scenario: int) -> dict:
    from bevad.world.maps import EVAL_MAPS

    return {
        "name": name,
        "version": version,
        "maps": list(EVAL_MAPS),
        "sampler": {"function": "bevad.world.routes.heldout_split", "seed": seed},
        "per_scenario": per_scenario,
    }


def build_worldbench(version: str, per_scenario: int = 3, seed: int = WORLDBENCH_SEED) -> Path:
    """Write ``worldbench-<version>.json`` (routes and their lengths)."""
    from bevad.world.maps import make_map
    from bevad.world.path import RoutePath

    routes = []
    for inst in _sample(per_scenario, seed):
        length = RoutePath(
            make_map(inst.map_id), inst.route_lanes, inst.start_s, inst.end_s, inst.change_at
        ).length
        routes.append({"instance": inst.to_dict(), "length_m": round(float(length), 1)})
    data = _header("worldbench", version, seed, per_scenario)
    data["criteria"] = {
        "max_ticks": None,
        "timeout": "300 s + route length / (0.1 * max speed limit on the route)",
        "blocked_time_s": 60.0,
    }
    data["routes"] = routes
    return write_suite(data)


def build_worldtest_episodes(
    version: str,
    per_scenario: int = 12,
    seed: int = WORLDTEST_SEED,
    height: int = 64,
    width: int = 128,
) -> Path:
    """Write ``worldtest-<version>.json`` with its episodes and no tokens yet."""
    data = _header("worldtest", version, seed, per_scenario)
    data.update(
        {
            "images": {"height": height, "width": width},
            "stride": 5,
            "curation": CurationRule().to_dict(),
            "counts": None,
            "episodes": [
                {"log": f"episode_{i:06d}", "instance": inst.to_dict(), "tokens": []}
                for i, inst in enumerate(_sample(per_scenario, seed))
            ],
        }
    )
    return write_suite(data)


def score_rows(scenes: list) -> tuple[dict, dict]:
    """Constant-velocity and expert-log rows by token, sharing one PDM-Closed reference per scene
    (set as ``scene.reference_poses``, so later scorings of these scenes reuse it)."""
    from navsim_adapter.baselines import ConstantVelocityPlanner, HumanPlanner
    from navsim_adapter.pdm_closed import plan_pdm_closed_batch
    from navsim_adapter.pdms import score_batch

    if scenes:
        for s, ref in zip(scenes, plan_pdm_closed_batch(scenes), strict=True):
            s.reference_poses, s.reference_interval = ref, 0.1
    out = []
    for planner in (ConstantVelocityPlanner(), HumanPlanner()):
        rows = score_batch(scenes, planner.plan_batch(scenes))
        out.append({r["token"]: r for r in rows})
    return out[0], out[1]


def _episode(job: tuple) -> tuple[list[dict], dict, dict]:
    """One episode's scenes (as dicts), constant-velocity rows and expert-log rows.

    ``job`` is ``(log name, instance dict, stride, log path or None)``: scenes from the collected
    log, or from simulating the instance (the same frames without images: collect runs the same
    world with the same seed; ``tests/suites`` checks they agree).
    """
    from bevad.navsim_scenes import _builtin_map_api, scenes_from_frames, scenes_from_log
    from bevad.world.scenarios import ScenarioInstance
    from bevad.world.sim import simulate_episode
    from navsim_adapter.scene_io import scene_to_dict

    name, inst, stride, path = job
    if path is not None:
        scenes = scenes_from_log(path, stride=stride)
    else:
        inst = ScenarioInstance.from_dict(inst)
        frames, info = simulate_episode(inst)
        scenes = scenes_from_frames(
            frames, info, _builtin_map_api(inst.map_id), name, stride=stride
        )
    cv, human = score_rows(scenes)
    return [scene_to_dict(s) for s in scenes], cv, human


def _run_cached(jobs: list[tuple], workers: int, cache: Path | None) -> list:
    """``_episode`` over ``jobs`` in a spawn process pool, each result kept in ``cache``."""
    import multiprocessing as mp
    import pickle
    from concurrent.futures import ProcessPoolExecutor, as_completed

    def path(job):
        return None if cache is None else Path(cache) / f"{job[0]}.pkl"

    results: dict[int, Any] = {}
    for k, job in enumerate(jobs):
        if path(job) is not None and path(job).is_file():
            results[k] = pickle.loads(path(job).read_bytes())  # our own cache, written below
    todo = [k for k in range(len(jobs)) if k not in results]
    log.info("%d episodes cached, %d to score", len(results), len(todo))

    def keep(k, res):
        results[k] = res
        if path(jobs[k]) is not None:
            path(jobs[k]).parent.mkdir(parents=True, exist_ok=True)
            path(jobs[k]).write_bytes(pickle.dumps(res))
        log.info("episode %s scored (%d of %d)", jobs[k][0], len(results), len(jobs))

    if workers > 1 and todo:
        with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as pool:
            futures = {pool.submit(_episode, jobs[k]): k for k in todo}
            for fut in as_completed(futures):
                keep(futures[fut], fut.result())
    else:
        for k in todo:
            keep(k, _episode(jobs[k]))
    return [results[k] for k in range(len(jobs))]


def curate_worldtest(
    version: str,
    logs: list[str] | None = None,
    workers: int = 1,
    scenes_out: Path | None = None,
    cache: Path | None = None,
    episodes: int | None = None,
    cached_rounds: bool = False,
) -> tuple[Path, dict]:
    """Score every scene of ``worldtest-<version>``, curate, write the tokens and counts.

    Args:
        version: the suite version (its file must list the episodes).
        logs: directories with the collected logs; None simulates the episodes instead.
        workers: processes (one episode per task).
        scenes_out: also save every curated scene (with its PDM-Closed reference, no images) as
            a ``.scenes.pkl`` file that ``bevad score --split worldtest`` accepts.
        cache: keep each scored episode here (``<log>.pkl``), so a stopped build resumes where
            it stopped (delete it after a world change).
        episodes: keep only the file's first ``episodes`` episodes (a whole number of rounds
            over the scenarios, so every scenario keeps the same count).
        cached_rounds: keep only the rounds (16 consecutive episodes, one per scenario) whose
            episodes are all in ``cache`` (a build stopped early; the rest is dropped from the
            file, never left half-scored).
    """
    from bevad.navsim_scenes import _builtin_map_api
    from navsim_adapter.scene_io import save_scenes, scene_from_dict

    suite = load_suite(f"worldtest-{version}")
    if episodes is not None:
        from bevad.world.scenarios import scenario_names

        rounds = len(scenario_names())
        if episodes < rounds or episodes % rounds or episodes > len(suite.entries):
            raise SuiteError(
                f"--episodes {episodes}: a multiple of {rounds} (one round over the scenarios) "
                f"up to {len(suite.entries)}"
            )
        suite.data["episodes"] = suite.entries[:episodes]
        suite.instances = suite.instances[:episodes]
        suite.data["per_scenario"] = episodes // rounds
    if cached_rounds:
        from bevad.world.scenarios import scenario_names

        if cache is None:
            raise SuiteError("cached_rounds needs the cache directory")
        n = len(scenario_names())
        keep = [
            k
            for r in range(0, len(suite.entries), n)
            if all((Path(cache) / f"{e['log']}.pkl").is_file() for e in suite.entries[r : r + n])
            for k in range(r, min(r + n, len(suite.entries)))
        ]
        suite.data["episodes"] = [suite.entries[k] for k in keep]
        suite.instances = [suite.instances[k] for k in keep]
        suite.data["per_scenario"] = len(keep) // n
    rule = CurationRule(**suite.data["curation"])
    found = {}
    if logs is not None:
        found = {p.stem: p for src in map(Path, logs) for p in sorted(src.rglob("*.mcap"))}
        missing = [e["log"] for e in suite.entries if e["log"] not in found]
        if missing:
            raise SuiteError(f"logs missing for {len(missing)} episodes, e.g. {missing[:3]}")
    jobs = [
        (e["log"], e["instance"], suite.data["stride"], found.get(e["log"])) for e in suite.entries
    ]
    results = _run_cached(jobs, workers, cache)
    maps = {m: _builtin_map_api(m) for m in {i.map_id for i in suite.instances}}
    per_episode, scenes, cv, human = [], [], {}, {}
    for dicts, c, h in results:
        mine = [scene_from_dict(d, maps) for d in dicts]
        per_episode.append([s.token for s in mine])
        scenes += mine
        cv.update(c)
        human.update(h)
    motion = {
        s.token: (
            float(np.linalg.norm(s.ego.velocity)),
            float(np.linalg.norm(s.human_future[-1, :2])),
        )
        for s in scenes
    }
    fate, counts = curate([s.token for s in scenes], cv, human, motion, rule)
    scenario_of = {}
    for e, tokens in zip(suite.entries, per_episode, strict=True):
        e["tokens"] = [t for t in tokens if fate[t] == "kept"]
        for t in tokens:
            scenario_of[t] = e["instance"]["scenario"]
    per_scenario: dict[str, dict[str, int]] = {}
    for t, reason in fate.items():
        row = per_scenario.setdefault(
            scenario_of[t], {"scenes": 0, **dict.fromkeys(fate.values(), 0)}
        )
        row["scenes"] += 1
        row[reason] = row.get(reason, 0) + 1
    counts["episodes"] = len(suite.entries)
    counts["episodes_with_scenes"] = sum(bool(t) for t in per_episode)
    counts["per_scenario"] = {k: per_scenario[k] for k in sorted(per_scenario)}
    suite.data["counts"] = counts
    if scenes_out is not None:
        save_scenes([s for s in scenes if fate[s.token] == "kept"], scenes_out)
    return write_suite(suite.data), counts


def fit_ego_mlp(out: Path, episodes: int = 96, seed: int = MLP_SEED, epochs: int = 50) -> dict:
    """Fit the ego-status MLP on expert episodes of the training maps (simulated, no images)."""
    import torch

    from bevad.navsim_scenes import _builtin_map_api, scenes_from_frames
    from bevad.world.maps import TRAIN_MAPS
    from bevad.world.routes import sample_instances
    from bevad.world.sim import simulate_episode
    from navsim_adapter.baselines import ego_status_features
    from navsim_adapter.ego_mlp import EgoStatusMLP

    torch.manual_seed(seed)
    feats, targets = [], []
    for k, inst in enumerate(sample_instances(episodes, seed=seed, maps=TRAIN_MAPS)):
        frames, info = simulate_episode(inst)
        scenes = scenes_from_frames(
            frames, info, _builtin_map_api(inst.map_id), f"train{k}", stride=2
        )
        feats += [ego_status_features(s.get_agent_input()) for s in scenes]
        targets += [s.human_future for s in scenes]
    model = EgoStatusMLP()
    losses = model.fit(np.stack(feats), np.stack(targets), epochs=epochs, lr=1e-3, seed=seed)
    model.save(out)
    return {"episodes": episodes, "scenes": len(feats), "final_l1": losses[-1], "weights": str(out)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m bevad.suites.build", description=__doc__.split("\n\n")[0]
    )
    sub = p.add_subparsers(dest="what", required=True)
    wb = sub.add_parser("worldbench", help="sample the worldbench routes")
    wb.add_argument("--version", required=True)
    wb.add_argument("--per-scenario", type=int, default=3)
    wb.add_argument("--seed", type=int, default=WORLDBENCH_SEED)
    we = sub.add_parser("worldtest-episodes", help="sample the worldtest episodes (no tokens)")
    we.add_argument("--version", required=True)
    we.add_argument("--per-scenario", type=int, default=12)
    we.add_argument("--seed", type=int, default=WORLDTEST_SEED)
    we.add_argument("--height", type=int, default=64)
    we.add_argument("--width", type=int, default=128)
    wc = sub.add_parser("worldtest-curate", help="score the collected logs and write the tokens")
    wc.add_argument("--version", required=True)
    wc.add_argument("--logs", nargs="+", help="collected logs (default: simulate the episodes)")
    wc.add_argument("--workers", type=int, default=1)
    wc.add_argument("--scenes-out", type=Path, help="save the curated scenes (.scenes.pkl)")
    wc.add_argument("--cache", type=Path, help="keep scored episodes here (resumable)")
    wc.add_argument("--episodes", type=int, help="keep only the first N episodes (whole rounds)")
    wc.add_argument(
        "--cached-rounds", action="store_true", help="keep only the rounds complete in --cache"
    )
    em = sub.add_parser("ego-mlp", help="fit the ego-status MLP on training-map episodes")
    em.add_argument("--out", type=Path, required=True)
    em.add_argument("--episodes", type=int, default=96)
    em.add_argument("--seed", type=int, default=MLP_SEED)
    em.add_argument("--epochs", type=int, default=50)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    t0 = time.perf_counter()
    if args.what == "worldbench":
        print(build_worldbench(args.version, args.per_scenario, args.seed))
    elif args.what == "worldtest-episodes":
        print(
            build_worldtest_episodes(
                args.version, args.per_scenario, args.seed, args.height, args.width
            )
        )
    elif args.what == "worldtest-curate":
        path, counts = curate_worldtest(
            args.version,
            args.logs,
            args.workers,
            args.scenes_out,
            args.cache,
            args.episodes,
            args.cached_rounds,
        )
        print(path)
        print({k: v for k, v in counts.items() if k != "per_scenario"})
        for name, row in counts["per_scenario"].items():
            print(f"  {name:28s} {row}")
    else:
        print(fit_ego_mlp(args.out, args.episodes, args.seed, args.epochs))
    print(f"{time.perf_counter() - t0:.0f} s", file=sys.stderr)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

"""EPDMS two-stage pseudo-simulation (NAVSIM v2, ``pdms.md`` 2.3): groups, weights, aggregation.

NAVSIM v2 scores a planner on an original scene (stage 1) and again on synthetic scenes that
start near where stage 1's plans end (stage 2). A :class:`TwoStageGroup` is one entry of
``navhard_two_stage``'s ``reactive_all_mapping``: the original scene at t0, the original scene
at t0 - 0.5 s, and pairs of synthetic scenes ``(now, prev)`` starting about 4 s later (``prev``
0.5 s before ``now``, for extended comfort). :func:`score_two_stage` scores every scene once
(EPDMS with reactive traffic in both stages, the human filter in stage 1 only) and aggregates:

- EC of each pair (original now/prev, synthetic now/prev) from the two simulated plans, given to
  both rows of the pair, and the score recomputed with it (``compute_final_scores``);
- stage-2 weights ``w = exp(-d^2 / (2 * 0.1))`` with ``d`` the distance between the **planned**
  stage-1 endpoint (the last plan pose, in the map frame) and each synthetic start (its rear
  axle), normalised to sum 1 (uniform if the sum is ~0 or NaN); the ``now`` set is weighted
  against the original's plan, the ``prev`` set against the previous original's plan
  (:func:`gaussian_weights`);
- per column: ``group = (S1(orig) * sum w S2(now) + S1(prev) * sum w S2(prev)) / 2``, EPDMS the
  mean over groups; ``stage_one`` / ``stage_two`` are the means of the stage-1 rows and of the
  weighted stage-2 sums (NAVSIM's ``extended_pdm_score_stage_one`` / ``_stage_two`` /
  ``_combined``).

Deviations: a group without a previous original scene (the first scene of a world log) scores
its ``now`` half only; a stage-2 row that is invalid (NaN) is left out of its weighted sum and the
other weights renormalised (NAVSIM's pandas sum would make the group NaN); a group with no valid
stage-2 row is invalid.

Reading NAVSIM's own files: :func:`read_two_stage_mapping` reads a ``train_test_split`` YAML
(``reactive_all_mapping``) and :func:`read_synthetic_scene` one of
``navhard_two_stage/synthetic_scene_pickles/<token>.pkl`` (``Scene.save_to_disk`` of NAVSIM v2:
``scene_metadata``, ``frames`` with ``ego_status`` / ``camera_dict`` / annotations) with the
restricted unpickler; scoring NAVSIM data also needs the metric cache (NAVSIM's, which has a
cache entry for every synthetic token).

Examples:
    >>> import numpy as np
    >>> w = gaussian_weights(np.array([0.0, 0.0]), np.array([[0.0, 0.0], [1.0, 0.0]]))
    >>> np.round(w, 5).tolist()  # exp(-1 / 0.2) = 0.00674 against 1, normalised
    [0.99331, 0.00669]
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from bevad.geometry import local_to_world_poses
from navsim_adapter.metrics.comfort import extended_comfort
from navsim_adapter.metrics.proposals import V2_METRICS, aggregate_v2
from navsim_adapter.pdms import ScorerConfig
from navsim_adapter.scene import AgentInput, Scene

__all__ = [
    "SIGMA_SQUARED",
    "SyntheticSceneFile",
    "TwoStageError",
    "TwoStageGroup",
    "TwoStageResult",
    "gaussian_weights",
    "groups_from_mapping",
    "read_synthetic_scene",
    "read_two_stage_mapping",
    "format_two_stage_summary",
    "score_two_stage",
    "score_two_stage_logs",
    "summarize",
    "write_two_stage_csv",
]

log = logging.getLogger(__name__)

#: NAVSIM's ``SceneAggregator.sigma_squared``.
SIGMA_SQUARED = 0.1


class TwoStageError(ValueError):
    """Unusable two-stage input (names the group, token or file)."""


@dataclass
class TwoStageGroup:
    """One ``reactive_all_mapping`` entry.

    Attributes:
        original: the stage-1 scene at t0 (its token names the group).
        previous: the stage-1 scene at t0 - 0.5 s (None: the first scene of a log).
        synthetic: ``(now, prev)`` synthetic scenes, ``now`` starting near the end of the
            original's 4 s horizon, ``prev`` 0.5 s before it from the same perturbed start.
    """

    original: Scene
    previous: Scene | None
    synthetic: list[tuple[Scene, Scene]] = field(default_factory=list)

    @property
    def token(self) -> str:
        return self.original.token

    def validate(self) -> TwoStageGroup:
        """Raise :class:`TwoStageError` for an empty stage 2 or a pair that is not 0.5 s apart."""
        if not self.synthetic:
            raise TwoStageError(f"two-stage group {self.token!r} has no synthetic scenes")
        for now, prev in self.synthetic:
            gap = now.timestamp_us - prev.timestamp_us
            if not 0 < gap < 550_000:
                raise TwoStageError(
                    f"two-stage group {self.token!r}: synthetic pair ({now.token!r}, "
                    f"{prev.token!r}) is {gap / 1e6:.3f} s apart, expected 0 < gap < 0.55 s"
                )
        if self.previous is not None:
            gap = self.original.timestamp_us - self.previous.timestamp_us
            if not 0 < gap < 550_000:
                raise TwoStageError(
                    f"two-stage group {self.token!r}: previous scene {self.previous.token!r} is "
                    f"{gap / 1e6:.3f} s earlier, expected 0 < gap < 0.55 s"
                )
        return self


@dataclass
class TwoStageResult:
    """What :func:`score_two_stage` returns.

    Attributes:
        rows: per-token rows of every scored scene (stage 1 then stage 2, each token once; EC
            and score of the pair the token was first used in), with ``stage`` 1 or 2 and,
            for stage 2, ``weight`` (its normalised weight in the first group using it).
        groups: one row per group: ``token`` and, per metric key, the combined value; also
            ``stage_one_<key>``, ``stage_two_<key>``, and ``valid``.
        summary: per metric key ``combined`` / ``stage_one`` / ``stage_two`` means over groups.
    """

    rows: list[dict]
    groups: list[dict]
    summary: dict[str, dict[str, float]]


def gaussian_weights(
    endpoint_xy: np.ndarray, start_xy: np.ndarray, sigma_squared: float = SIGMA_SQUARED
) -> np.ndarray:
    """NAVSIM's pseudo-closed-loop weights (``SceneAggregator.calculate_pseudo_closed_loop_weights``).

    Args:
        endpoint_xy: ``[2]`` the stage-1 plan's last pose in the map frame.
        start_xy: ``[K, 2]`` the synthetic scenes' start points (rear axle), map frame.
        sigma_squared: the kernel's sigma^2 (0.1).

    Returns:
        ``[K]`` weights ``exp(-d^2 / (2 sigma^2))`` normalised to sum 1; uniform when the sum is
        close to 0 (every start farther than ~3 m) or NaN.
    """
    start_xy = np.asarray(start_xy, dtype=np.float64).reshape(-1, 2)
    d2 = ((start_xy - np.asarray(endpoint_xy, dtype=np.float64)) ** 2).sum(-1)
    w = np.exp(-d2 / (2.0 * sigma_squared))
    total = w.sum()
    if len(w) == 0:
        return w
    if np.isclose(total, 0.0) or np.isnan(total):
        return np.full(len(w), 1.0 / len(w))
    return w / total


def _endpoint(scene: Scene, plan: np.ndarray) -> np.ndarray:
    return local_to_world_poses(np.asarray(plan, dtype=np.float64)[-1:], scene.ego.pose)[0, :2]


def _with_ec(row: dict, ec: float | None) -> dict:
    """The row with EC set and the score recomputed (NAVSIM's ``compute_final_scores``)."""
    out = dict(row)
    if not row["valid"]:
        return out
    out["ec"] = float("nan") if ec is None else float(ec)
    keys = [m.key for m in V2_METRICS]
    arr = {k: np.array([float(out[k])]) for k in keys if k in out}
    out["score"] = float(aggregate_v2(arr, None, with_ec=ec is not None)[0])
    return out


def _pair_ec(now: dict, prev: dict, gap_us: int) -> float | None:
    if not (now["valid"] and prev["valid"]) or "states" not in now or "states" not in prev:
        return None
    overlap = round(gap_us / 100_000)
    if overlap < 1:
        return None
    value = extended_comfort(now["states"][None], prev["states"][None], overlap=overlap)
    return float(value[0])


def score_two_stage(
    groups: Sequence[TwoStageGroup],
    *,
    planner=None,
    plans: Mapping[str, np.ndarray] | None = None,
    cfg: ScorerConfig | None = None,
    workers: int | None = None,
    chunk_size: int = 64,
    progress: bool = True,
    backend: str = "process",
) -> TwoStageResult:
    """Two-stage EPDMS of a planner (or ``{token: plan}``) on ``groups`` (module docstring).

    Args:
        groups: the groups; scenes shared between groups (same token) are scored once.
        planner: a planner (``plan_batch``); or give ``plans`` for every token.
        plans: precomputed plans by token (a submission).
        cfg: scorer settings; version must be v2, traffic is set to ``reactive``.
        workers: processes (:func:`navsim_adapter.runner.score_scenes`).
        chunk_size: scenes per task.
        progress: show progress bars.
        backend: ``process`` or ``ray``.

    Raises:
        TwoStageError: no groups, a group without synthetic scenes, a pair not 0.5 s apart, or
            one token given two different scenes.
    """
    from navsim_adapter.runner import score_scenes

    cfg = cfg or ScorerConfig(version="v2")
    if cfg.version != "v2":
        raise TwoStageError(f"two-stage scoring is EPDMS: use version='v2', got {cfg.version!r}")
    if not groups:
        raise TwoStageError("no two-stage groups to score")
    cfg1 = replace(cfg, traffic="reactive")
    cfg2 = replace(cfg1, human_penalty_filter=False)  # synthetic scenes have no human
    stage1: dict[str, Scene] = {}
    stage2: dict[str, Scene] = {}
    for g in groups:
        g.validate()
        for sc in (g.original, g.previous):
            if sc is not None:
                _add(stage1, sc)
        for now, prev in g.synthetic:
            _add(stage2, now)
            _add(stage2, prev)
    both = set(stage1) & set(stage2)
    if both:
        raise TwoStageError(f"tokens {sorted(both)[:3]} are both original and synthetic scenes")
    kw = dict(
        planner=planner,
        plans=plans,
        workers=workers,
        chunk_size=chunk_size,
        progress=progress,
        backend=backend,
        keep_states=True,
    )
    s1_scenes, s2_scenes = list(stage1.values()), list(stage2.values())
    rows1 = score_scenes(s1_scenes, cfg=cfg1, **kw)
    rows2 = score_scenes(s2_scenes, cfg=cfg2, **kw)
    by1 = {r["token"]: r for r in rows1}
    by2 = {r["token"]: r for r in rows2}
    keys = cfg.keys
    out_rows: dict[str, dict] = {}
    group_rows: list[dict] = []
    for g in groups:
        orig_row, prev_row = by1[g.original.token], None
        if g.previous is not None:
            prev_row = by1[g.previous.token]
            ec = _pair_ec(orig_row, prev_row, g.original.timestamp_us - g.previous.timestamp_us)
            orig_row, prev_row = _with_ec(orig_row, ec), _with_ec(prev_row, ec)
        halves = [(g.original, orig_row, [p[0] for p in g.synthetic])]
        if g.previous is not None:
            halves.append((g.previous, prev_row, [p[1] for p in g.synthetic]))
        # EC of each synthetic pair, for both of its rows.
        syn: dict[str, dict] = {}
        for now, prev in g.synthetic:
            ec = _pair_ec(by2[now.token], by2[prev.token], now.timestamp_us - prev.timestamp_us)
            syn[now.token] = _with_ec(by2[now.token], ec)
            syn[prev.token] = _with_ec(by2[prev.token], ec)
        grow: dict = {"token": g.token, "valid": True}
        s1_vals: list[dict] = []
        s2_vals: list[dict] = []
        combined: list[dict] = []
        for first, frow, second in halves:
            out_rows.setdefault(first.token, {**_public(frow), "stage": 1})
            s2 = _weighted_stage_two(first, frow, second, syn, keys)
            for sc in second:
                out_rows.setdefault(
                    sc.token, {**_public(syn[sc.token]), "stage": 2, "weight": s2["w"][sc.token]}
                )
            s1 = {k: float(frow[k]) for k in keys}
            s1_vals.append(s1)
            s2_vals.append(s2["values"])
            combined.append({k: s1[k] * s2["values"][k] for k in keys})
        for k in keys:
            grow[k] = float(np.mean([c[k] for c in combined]))
            grow[f"stage_one_{k}"] = float(np.mean([v[k] for v in s1_vals]))
            grow[f"stage_two_{k}"] = float(np.mean([v[k] for v in s2_vals]))
        grow["valid"] = bool(np.isfinite(grow["score"]))
        group_rows.append(grow)
    rows = [out_rows[t] for t in list(stage1) + list(stage2) if t in out_rows]
    return TwoStageResult(rows, group_rows, summarize(group_rows, keys))


def summarize(group_rows: Sequence[Mapping], keys: Sequence[str]) -> dict[str, dict[str, float]]:
    """Per metric key, the ``combined`` / ``stage_one`` / ``stage_two`` means over groups."""
    prefixes = (("combined", ""), ("stage_one", "stage_one_"), ("stage_two", "stage_two_"))
    return {
        k: {name: _nanmean([r[f"{prefix}{k}"] for r in group_rows]) for name, prefix in prefixes}
        for k in keys
    }


_LOG_STATE: dict = {}


def _score_log(path) -> tuple[TwoStageResult | None, str | None]:
    st = _LOG_STATE
    try:
        groups = st["reader"](path, **st["reader_kw"])
    except Exception as err:  # one unreadable log must not stop the others
        return None, f"{path}: {type(err).__name__}: {err}"
    if not groups:
        return None, None
    res = score_two_stage(
        groups, planner=st["planner"], plans=st["plans"], cfg=st["cfg"], workers=1, progress=False
    )
    return res, None


def score_two_stage_logs(
    paths: Sequence,
    reader,
    *,
    planner=None,
    plans: Mapping[str, np.ndarray] | None = None,
    cfg: ScorerConfig | None = None,
    workers: int = 1,
    reader_kw: Mapping | None = None,
    progress: bool = True,
) -> tuple[TwoStageResult, list[str]]:
    """Build and score the groups of each log in one task (nothing but rows crosses processes).

    Args:
        paths: the logs.
        reader: ``reader(path, **reader_kw) -> list[TwoStageGroup]`` (the
            ``bevad.two_stage_readers`` entry point for world logs).
        planner: a planner; or ``plans``.
        plans: ``{token: plan}`` for every scene (a submission).
        cfg: scorer settings (v2).
        workers: forked processes, one log per task.
        reader_kw: keyword arguments of ``reader`` (stride, cameras, tokens, ...).
        progress: a bar over the logs.

    Returns:
        ``(result over all logs, errors)``; a log that fails is an error line, not fatal.
    """
    import multiprocessing as mp

    from tqdm import tqdm

    cfg = cfg or ScorerConfig(version="v2")
    _LOG_STATE.update(
        reader=reader, reader_kw=dict(reader_kw or {}), planner=planner, plans=plans, cfg=cfg
    )
    results, errors = [], []
    bar = tqdm(total=len(paths), desc="two-stage", unit="log", disable=not progress)
    try:
        if workers > 1 and len(paths) > 1:
            with mp.get_context("fork").Pool(min(workers, len(paths))) as pool:
                for res, err in pool.imap(_score_log, list(paths)):
                    results.append(res)
                    errors += [err] if err else []
                    bar.update()
        else:
            for path in paths:
                res, err = _score_log(path)
                results.append(res)
                errors += [err] if err else []
                bar.update()
    finally:
        bar.close()
        _LOG_STATE.clear()
    rows = [r for res in results if res for r in res.rows]
    groups = [g for res in results if res for g in res.groups]
    if not groups:
        raise TwoStageError(
            f"no two-stage groups in {len(paths)} logs" + (f": {errors[:3]}" if errors else "")
        )
    return TwoStageResult(rows, groups, summarize(groups, cfg.keys)), errors


def write_two_stage_csv(result: TwoStageResult, path: str | Path, cfg: ScorerConfig) -> Path:
    """Per-token rows (``token, valid, stage, weight, <metrics>``), then the summary rows
    ``stage_one``, ``stage_two``, ``combined`` (NAVSIM's ``extended_pdm_score_*``); the
    per-group values go to ``<path>.groups.csv``."""
    import csv

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    keys = cfg.keys
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["token", "valid", "stage", "weight", *cfg.columns])
        for r in result.rows:
            w.writerow(
                [r["token"], r["valid"], r["stage"], _fmt(r.get("weight", 1.0))]
                + [_fmt(r[k]) for k in keys]
            )
        for name in ("stage_one", "stage_two", "combined"):
            valid = all(g["valid"] for g in result.groups)
            w.writerow([name, valid, "", ""] + [_fmt(result.summary[k][name]) for k in keys])
    with open(path.with_name(path.name + ".groups.csv"), "w", newline="") as f:
        w = csv.writer(f)
        cols = [f"{p}{k}" for p in ("", "stage_one_", "stage_two_") for k in keys]
        w.writerow(["token", "valid", *cols])
        for g in result.groups:
            w.writerow([g["token"], g["valid"]] + [_fmt(g[c]) for c in cols])
    return path


def format_two_stage_summary(result: TwoStageResult, cfg: ScorerConfig) -> str:
    """The three summary columns (in %) of every metric, with the group and scene counts."""
    valid = sum(bool(g["valid"]) for g in result.groups)
    stage2 = sum(r["stage"] == 2 for r in result.rows)
    width = max(len(c) for c in cfg.columns)
    lines = [
        f"EPDMS v2 two-stage: {valid} valid / {len(result.groups) - valid} invalid of "
        f"{len(result.groups)} groups ({len(result.rows) - stage2} stage-1, {stage2} stage-2 "
        "scenes, reactive traffic)",
        f"  {'':<{width}}  stage 1  stage 2  combined",
    ]
    for key, col in zip(cfg.keys, cfg.columns, strict=True):
        s = result.summary[key]
        lines.append(
            f"  {col:<{width}}  {100 * s['stage_one']:7.2f}  {100 * s['stage_two']:7.2f}  "
            f"{100 * s['combined']:8.2f}"
        )
    return "\n".join(lines)


def _fmt(value) -> str:
    value = float(value)
    return "nan" if math.isnan(value) else repr(value)


def _nanmean(values: Sequence[float]) -> float:
    arr = np.asarray(values, dtype=np.float64)
    return float(np.nanmean(arr)) if np.isfinite(arr).any() else float("nan")


def _public(row: dict) -> dict:
    return {k: v for k, v in row.items() if k not in ("plan", "states")}


def _add(into: dict[str, Scene], scene: Scene) -> None:
    have = into.get(scene.token)
    if have is not None and have is not scene:
        raise TwoStageError(f"token {scene.token!r} is given by two different scenes")
    into[scene.token] = scene


def _weighted_stage_two(
    first: Scene, frow: dict, second: Sequence[Scene], syn: Mapping[str, dict], keys
) -> dict:
    """The weighted stage-2 values against one stage-1 row (NaN if nothing is valid)."""
    valid = [sc for sc in second if syn[sc.token]["valid"]]
    w_all = {sc.token: float("nan") for sc in second}
    if not frow["valid"] or "plan" not in frow or not valid:
        return {"values": {k: float("nan") for k in keys}, "w": w_all}
    w = gaussian_weights(
        _endpoint(first, frow["plan"]), np.stack([sc.ego.pose[:2] for sc in valid])
    )
    w_all.update({sc.token: float(x) for sc, x in zip(valid, w, strict=True)})
    values = {}
    for k in keys:
        vals = np.array([float(syn[sc.token][k]) for sc in valid])
        ok = np.isfinite(vals)
        if k == "ec":  # EC may be undefined for a pair; average where it is
            values[k] = float((w[ok] * vals[ok]).sum() / w[ok].sum()) if ok.any() else math.nan
        else:
            values[k] = float((w * vals).sum())
    return {"values": values, "w": w_all}


# -- NAVSIM's own files ----------------------------------------------------------------------------
def read_two_stage_mapping(path: str | Path) -> list[tuple[str, str, list[tuple[str, str]]]]:
    """``reactive_all_mapping`` of a NAVSIM ``train_test_split`` YAML (e.g. navhard_two_stage).

    Returns:
        ``[(original token, previous token, [(synthetic now, synthetic prev), ...]), ...]``.

    Raises:
        TwoStageError: unreadable YAML, no ``reactive_all_mapping``, or an entry of another shape.
    """
    import yaml

    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as err:
        raise TwoStageError(f"{path}: cannot read the two-stage split YAML: {err}") from None
    mapping = data.get("reactive_all_mapping") if isinstance(data, dict) else None
    if not isinstance(mapping, list) or not mapping:
        raise TwoStageError(
            f"{path}: no 'reactive_all_mapping' list (a NAVSIM v2 *_two_stage.yaml split has one)"
        )
    out = []
    for n, entry in enumerate(mapping):
        ok = (
            isinstance(entry, list)
            and len(entry) == 3
            and all(isinstance(t, str) for t in entry[:2])
            and isinstance(entry[2], list)
            and all(
                isinstance(p, list) and len(p) == 2 and all(isinstance(t, str) for t in p)
                for p in entry[2]
            )
        )
        if not ok:
            raise TwoStageError(
                f"{path}: reactive_all_mapping[{n}] is {entry!r:.120}; expected [original, "
                "previous, [[synthetic_now, synthetic_prev], ...]] tokens"
            )
        out.append((entry[0], entry[1], [(a, b) for a, b in entry[2]]))
    return out


@dataclass
class SyntheticSceneFile:
    """What a NAVSIM v2 synthetic scene pickle gives a planner (``Scene.save_to_disk``).

    Attributes:
        token: the synthetic scene token (17 characters in NAVSIM).
        log_name, map_name: from ``scene_metadata``.
        original_token: ``corresponding_original_scene`` (the original at the same time).
        agent_input: ego history (poses relative to the current frame, velocities,
            accelerations, commands) of its ``num_history_frames`` frames.
        camera_paths: the current frame's ``camera_dict`` ``data_path`` per camera (relative to
            the synthetic ``sensor_blobs`` root); images are not loaded here.
        timestamp_us: the current frame's timestamp.
    """

    token: str
    log_name: str
    map_name: str
    original_token: str | None
    agent_input: AgentInput
    camera_paths: dict[str, str]
    timestamp_us: int


def read_synthetic_scene(path: str | Path) -> SyntheticSceneFile:
    """Read one ``synthetic_scene_pickles/<token>.pkl`` without NAVSIM or nuPlan installed.

    Only the plain parts are used (``scene_metadata``, ``frames``); the ``extended_*`` fields
    hold nuPlan objects, whose scoring counterpart is the metric cache, so a file whose extended
    fields need nuPlan classes is still read (they are refused by the restricted unpickler only if
    present as objects: then :class:`TwoStageError` says so).

    Raises:
        TwoStageError: unreadable file, missing keys, or ego statuses of the wrong shape.
    """
    from navsim_adapter.safe_pickle import UnsafePickleError, load

    path = Path(path)
    try:
        data = load(path)
    except UnsafePickleError as err:
        raise TwoStageError(
            f"{path}: holds objects outside numpy/builtins ({err}); NAVSIM's extended_* fields "
            "with nuPlan objects need the devkit (score with the metric cache instead)"
        ) from None
    except Exception as err:
        raise TwoStageError(f"{path}: not a synthetic scene pickle: {err}") from None
    try:
        meta, frames = data["scene_metadata"], data["frames"]
        n_hist = int(meta["num_history_frames"])
        token = str(meta["scene_token"])
        hist = frames[:n_hist]
        ego = [f["ego_status"] for f in hist]
        poses = np.stack([np.asarray(e["ego_pose"], np.float64) for e in ego])
        vel = np.stack([np.asarray(e["ego_velocity"], np.float64) for e in ego])
        acc = np.stack([np.asarray(e["ego_acceleration"], np.float64) for e in ego])
        cmd = np.stack([np.asarray(e["driving_command"], np.int64) for e in ego])
        in_global = bool(ego[-1].get("in_global_frame", False))
        cur = hist[-1]
    except (KeyError, TypeError, ValueError, IndexError) as err:
        raise TwoStageError(
            f"{path}: not NAVSIM v2's synthetic scene layout ({type(err).__name__}: {err}); "
            "expected scene_metadata (scene_token, num_history_frames, ...) and frames with "
            "ego_status (ego_pose, ego_velocity, ego_acceleration, driving_command)"
        ) from None
    if poses.shape != (n_hist, 3) or vel.shape != (n_hist, 2) or cmd.shape != (n_hist, 4):
        raise TwoStageError(
            f"{path}: ego_status shapes pose {poses.shape}, velocity {vel.shape}, command "
            f"{cmd.shape}; expected ({n_hist}, 3), ({n_hist}, 2), ({n_hist}, 4)"
        )
    if in_global:  # NAVSIM's AgentInput is relative to the current frame
        from bevad.geometry import world_to_local_poses

        poses = world_to_local_poses(poses, poses[-1])
    cams = {
        str(name): str(c["data_path"])
        for name, c in (cur.get("camera_dict") or {}).items()
        if isinstance(c, dict) and c.get("data_path")
    }
    return SyntheticSceneFile(
        token=token,
        log_name=str(meta.get("log_name", "")),
        map_name=str(meta.get("map_name", "")),
        original_token=meta.get("corresponding_original_scene"),
        agent_input=AgentInput(poses, vel, acc, cmd),
        camera_paths=cams,
        timestamp_us=int(cur["timestamp"]),
    )


def groups_from_mapping(
    mapping: Sequence[tuple[str, str, Sequence[tuple[str, str]]]],
    scenes: Mapping[str, Scene],
    synthetic_files: Mapping[str, SyntheticSceneFile] | None = None,
) -> tuple[list[TwoStageGroup], list[str]]:
    """Groups of a NAVSIM mapping over scenes by token (e.g. from its metric cache).

    A synthetic scene gets the agent input of its synthetic scene file when one is given.

    Returns:
        ``(groups, notes)``: groups whose original, previous and at least one synthetic pair are
        all in ``scenes``; a note for each group left out or pair dropped.
    """
    groups, notes = [], []
    memo: dict[str, Scene] = {}

    def syn(token: str) -> Scene:
        if token not in memo:
            memo[token] = _with_input(scenes[token], synthetic_files)
        return memo[token]

    for orig, prev, pairs in mapping:
        if orig not in scenes or prev not in scenes:
            notes.append(f"group {orig}: original {orig} or previous {prev} has no scene, skipped")
            continue
        kept = []
        for a, b in pairs:
            if a in scenes and b in scenes:
                kept.append((syn(a), syn(b)))
            else:
                notes.append(f"group {orig}: synthetic pair ({a}, {b}) has no scene, dropped")
        if not kept:
            notes.append(f"group {orig}: no synthetic pair left, skipped")
            continue
        groups.append(TwoStageGroup(scenes[orig], scenes[prev], kept))
    return groups, notes


def _with_input(scene: Scene, files: Mapping[str, SyntheticSceneFile] | None) -> Scene:
    f = (files or {}).get(scene.token)
    if f is None:
        return scene
    if scene.agent_input is not None and scene.agent_input.cameras is not None:
        f.agent_input.cameras = scene.agent_input.cameras
    return replace(scene, agent_input=f.agent_input, previous_token=None)

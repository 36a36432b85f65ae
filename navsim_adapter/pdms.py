"""PDMS v1.1 and EPDMS v2: per-proposal metrics, aggregation, and the batch scorer.

``score_batch(scenes, plans)`` is the whole per-sample pipeline of NAVSIM's ``pdm_score``
(``pdms.md`` 1.1): each plan (8 ego-frame poses at 0.5 s) and the scene's EP reference
(PDM-Closed, or ``scene.reference_poses``) are interpolated to 41 states, simulated together with
the LQR tracker + bicycle, scored, and aggregated. All proposals of all scenes of a batch are
simulated in one vectorised call, and their metrics are computed in vectorised calls over
chunks of scenes (:func:`batch_metrics`: tracks padded across scenes, one containment test for
all map points). A bad plan or scene gives an invalid row with its error; the other rows are
unaffected.

Examples:
    >>> import numpy as np
    >>> aggregate_v1({"nc": np.array([1.0]), "dac": np.array([1.0]), "ttc": np.array([0.0]),
    ...               "ep": np.array([0.5]), "comfort": np.array([1.0]), "ddc": np.array([1.0])})
    array([0.375])
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from bevad.geometry import local_to_world_poses
from navsim_adapter import pdm_closed
from navsim_adapter.metrics.comfort import (
    V2_WINDOWS,
    comfort_checks,
    extended_comfort,
    history_states,
    history_times_us,
)
from navsim_adapter.metrics.progress import (
    normalize_progress_v1,
    normalize_progress_v2,
)
from navsim_adapter.metrics.proposals import (
    _V1_KEYS,
    _V2_KEYS,
    V1_COLUMNS,
    V1_METRICS,
    V2_COLUMNS,
    V2_METRICS,
    aggregate_v1,
    aggregate_v2,
    batch_metrics,
    multiplier,
    proposal_metrics,
)
from navsim_adapter.scene import Observation, Scene, SceneError
from navsim_adapter.simulation import (
    LQRConfig,
    StateIndex,
    initial_state_array,
    interpolate_poses,
    simulate,
)

__all__ = [
    "V1_COLUMNS",
    "V1_METRICS",
    "V2_COLUMNS",
    "V2_METRICS",
    "PlanError",
    "ScorerConfig",
    "aggregate_v1",
    "aggregate_v2",
    "average_row",
    "batch_metrics",
    "check_plan",
    "proposal_metrics",
    "score_batch",
]

log = logging.getLogger(__name__)

#: scenes whose metrics are computed in one vectorised call, at most, and the most scenes x
#: tracks (the padded track arrays and TTC's [proposals, steps, 4, tracks] tests grow with it).
_METRIC_CHUNK = 64
_METRIC_CHUNK_TRACKS = 2048

#: bounds of a plausible plan in the ego frame (4 s at 8 poses; far beyond any real vehicle).
MAX_PLAN_REACH_M = 10_000.0
MAX_PLAN_HEADING_RAD = 100.0


class PlanError(ValueError):
    """A plan that cannot be scored (wrong shape, NaN, unknown token)."""


@dataclass(frozen=True)
class ScorerConfig:
    """Scoring parameters (NAVSIM defaults; ``pdms.md`` 1.2, 2.1).

    Attributes:
        version: ``"v1.1"`` (PDMS, navtest leaderboard) or ``"v2"`` (one-stage EPDMS).
        navsim_exact: reproduce the official code's quirks (LQR banded matrix, pinv).
        progress_distance_threshold: EP normalisation threshold, m.
        weights_v1: (EP, TTC, C, DDC) weights, the weighted rows of ``V1_METRICS`` in order;
            the denominator is their sum.
        weights_v2: (EP, TTC, LK, HC, EC) weights, the weighted rows of ``V2_METRICS``.
        map_radius: half-size of the square map window around the ego centre.
        human_penalty_filter: v2 false-positive filter (agent column set to 1 where human is 0).
        human_filter_recompute: recompute the score after filtering (devkit ``359c7f7``, 2025-09);
            False reproduces the earlier behaviour where only the displayed columns changed.
        traffic: v2 traffic policy: ``"log_replay"`` (v2's default, one-stage) or ``"reactive"``
            (IDM vehicles around each simulated proposal, :mod:`navsim_adapter.traffic`; what
            NAVSIM's two-stage script uses in both stages).
    """

    version: str = "v1.1"
    navsim_exact: bool = True
    progress_distance_threshold: float = 5.0
    weights_v1: tuple[float, ...] = tuple(m.weight for m in V1_METRICS if m.weight is not None)
    weights_v2: tuple[float, ...] = tuple(m.weight for m in V2_METRICS if m.weight is not None)
    map_radius: float = 100.0
    human_penalty_filter: bool = True
    human_filter_recompute: bool = True
    traffic: str = "log_replay"
    lqr: LQRConfig = field(default_factory=LQRConfig)

    def __post_init__(self) -> None:
        if self.version not in ("v1.1", "v2"):
            raise ValueError(f"ScorerConfig.version={self.version!r}; use 'v1.1' or 'v2'")
        if self.traffic not in ("log_replay", "reactive"):
            raise ValueError(
                f"ScorerConfig.traffic={self.traffic!r}; use 'log_replay' or 'reactive'"
            )
        if self.traffic == "reactive" and self.version != "v2":
            raise ValueError("ScorerConfig.traffic='reactive' is an EPDMS (version='v2') policy")
        if self.lqr.navsim_exact != self.navsim_exact:
            object.__setattr__(self, "lqr", replace(self.lqr, navsim_exact=self.navsim_exact))

    @property
    def columns(self) -> tuple[str, ...]:
        return V1_COLUMNS if self.version == "v1.1" else V2_COLUMNS

    @property
    def keys(self) -> tuple[str, ...]:
        return _V1_KEYS if self.version == "v1.1" else _V2_KEYS


def check_plan(token: str, poses, num_poses: int = 8) -> np.ndarray:
    """``[8, 3]`` float64 plan or :class:`PlanError` naming the token and the problem."""
    try:
        arr = np.asarray(poses, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise PlanError(f"plan for token {token!r} is not numeric: {err}") from None
    if arr.shape != (num_poses, 3):
        raise PlanError(
            f"plan for token {token!r} has shape {arr.shape}; expected ({num_poses}, 3) poses "
            "(x, y, heading) at 0.5 s in the ego frame"
        )
    if not np.all(np.isfinite(arr)):
        raise PlanError(f"plan for token {token!r} contains NaN/inf")
    reach, turn = float(np.abs(arr[:, :2]).max()), float(np.abs(arr[:, 2]).max())
    if reach > MAX_PLAN_REACH_M or turn > MAX_PLAN_HEADING_RAD:
        # Finite but meaningless (e.g. poses x 1e30): the geometry would overflow, not score.
        raise PlanError(
            f"plan for token {token!r} reaches {reach:.3g} m / heading {turn:.3g} rad from the "
            f"ego; a 4 s plan stays within {MAX_PLAN_REACH_M:.0f} m and {MAX_PLAN_HEADING_RAD:.0f} rad"
        )
    return arr


def _nan_row(cfg: ScorerConfig, token: str, error: str) -> dict:
    row = {"token": token, "valid": False, "error": error}
    row.update({k: float("nan") for k in cfg.keys})
    return row


# -- the batch scorer ----------------------------------------------------------------------------
def reference_poses(
    scenes: Sequence[Scene], cfg: ScorerConfig, references: Mapping[str, object] | None = None
) -> list[tuple[np.ndarray, float]]:
    """EP references as (ego-frame poses, interval): explicit ones first, else PDM-Closed.

    Order of precedence: ``references[token]`` (``[M, 3]`` poses at 0.1 s, e.g. from a metric
    cache), ``scene.reference_poses``, then PDM-Closed planned for all remaining scenes at once.
    """
    out: list[tuple[np.ndarray, float] | None] = []
    todo: list[int] = []
    for i, scene in enumerate(scenes):
        if references is not None and scene.token in references:
            out.append((np.asarray(references[scene.token], dtype=np.float64), 0.1))
        elif scene.reference_poses is not None:
            out.append(
                (
                    np.asarray(scene.reference_poses, dtype=np.float64),
                    float(scene.reference_interval),
                )
            )
        else:
            out.append(None)
            todo.append(i)
    if todo:
        try:
            planned = pdm_closed.plan_pdm_closed_batch([scenes[i] for i in todo], lqr=cfg.lqr)
        except Exception:  # find the culprit scene by scene; the others still get a reference
            planned = []
            for i in todo:
                try:
                    planned.append(pdm_closed.plan_pdm_closed_batch([scenes[i]], lqr=cfg.lqr)[0])
                except Exception as err:
                    planned.append(
                        SceneError(
                            f"scene {scenes[i].token!r}: PDM-Closed reference failed: {err!r}"
                        )
                    )
        for i, poses in zip(todo, planned, strict=True):
            out[i] = poses if isinstance(poses, SceneError) else (poses, 0.1)
    return out  # type: ignore[return-value]


def _simulate_rows(
    scenes: Sequence[Scene],
    poses: Sequence[np.ndarray],
    intervals: Sequence[float],
    cfg: ScorerConfig,
    starts: Sequence[np.ndarray | None] | None = None,
) -> np.ndarray:
    """Interpolate + simulate one proposal per scene, grouped by pose interval.

    ``starts[i]``: the row's own ego-frame pose at t = 0 (a cached reference's first state);
    None puts the ego pose first. The simulation always starts from the ego state.
    """
    out = np.zeros((len(scenes), 41, StateIndex.SIZE))
    origin = np.stack([s.ego.pose for s in scenes]) if scenes else np.zeros((0, 3))
    init = initial_state_array(
        origin,
        np.stack([s.ego.velocity for s in scenes]) if scenes else np.zeros((0, 2)),
        np.stack([s.ego.acceleration for s in scenes]) if scenes else np.zeros((0, 2)),
    )
    first = origin.copy()
    for i, start in enumerate(starts or ()):
        if start is not None:
            first[i] = local_to_world_poses(np.asarray(start, dtype=np.float64)[None], origin[i])[0]
    groups: dict[tuple[float, int], list[int]] = {}
    for i, (p, dt) in enumerate(zip(poses, intervals, strict=True)):
        groups.setdefault((dt, len(p)), []).append(i)
    for (dt, _), idx in groups.items():
        ref = interpolate_poses(
            np.stack([poses[i] for i in idx]), origin[idx], interval=dt, first_pose=first[idx]
        )
        out[idx] = simulate(ref, init[idx], cfg.lqr)
    return out


def score_batch(
    scenes: Sequence[Scene],
    plans: Mapping[str, object] | Sequence[object],
    cfg: ScorerConfig | None = None,
    references: Mapping[str, object] | None = None,
    *,
    keep_states: bool = False,
) -> list[dict]:
    """Score plans on scenes; one row per scene (NAVSIM's per-token result).

    Args:
        scenes: the scoring scenes.
        plans: ``{token: [8, 3] poses}`` or a sequence aligned with ``scenes``.
        cfg: scorer configuration.
        references: optional explicit EP references ``{token: [M, 3] ego-frame poses at 0.1 s}``
            (a metric cache); PDM-Closed is planned for the scenes without one.
        keep_states: valid rows also carry ``"plan"`` (the ``[8, 3]`` plan) and ``"states"``
            (the agent's ``[41, 11]`` simulated states), which two-stage scoring needs for its
            weights and its extended comfort (``navsim_adapter.two_stage``).

    Returns:
        Rows ``{"token", "valid", "error", <metric keys of cfg.keys>}``; invalid rows carry NaN
        metrics and the error message.
    """
    cfg = cfg or ScorerConfig()
    if not isinstance(plans, Mapping):
        if len(plans) != len(scenes):
            raise PlanError(f"got {len(plans)} plans for {len(scenes)} scenes; pass one per scene")
        plans = {s.token: p for s, p in zip(scenes, plans, strict=True)}
    rows: dict[int, dict] = {}
    ok: list[int] = []
    agent_poses: list[np.ndarray] = []
    for i, scene in enumerate(scenes):
        try:
            scene.validate()
            if scene.token not in plans:
                raise PlanError(f"no plan for token {scene.token!r}")
            agent_poses.append(check_plan(scene.token, plans[scene.token]))
            ok.append(i)
        except (SceneError, PlanError) as err:
            log.warning("%s", err)
            rows[i] = _nan_row(cfg, scene.token, str(err))
    refs_all = reference_poses([scenes[i] for i in ok], cfg, references)
    for i, ref in zip(list(ok), refs_all, strict=True):
        if isinstance(ref, SceneError):
            log.warning("%s", ref)
            rows[i] = _nan_row(cfg, scenes[i].token, str(ref))
    keep = [k for k, ref in enumerate(refs_all) if not isinstance(ref, SceneError)]
    ok = [ok[k] for k in keep]
    agent_poses = [agent_poses[k] for k in keep]
    ref_poses = [refs_all[k] for k in keep]
    good = [scenes[i] for i in ok]
    v2 = cfg.version == "v2"
    # A scene's own reference starts at its own first state where it has one (pdms.md 1.1).
    ref_starts = [
        s.reference_start
        if s.reference_poses is not None and (references is None or s.token not in references)
        else None
        for s in good
    ]
    # Rows: references, agents, and (v2 filter) the logged human future.
    all_scenes = good + good + (good if v2 else [])
    all_poses = (
        [r[0] for r in ref_poses] + agent_poses + ([s.human_future for s in good] if v2 else [])
    )
    all_dt = [r[1] for r in ref_poses] + [0.5] * len(good) + ([0.5] * len(good) if v2 else [])
    all_starts = ref_starts + [None] * (len(all_scenes) - len(good))
    states = _simulate_rows(all_scenes, all_poses, all_dt, cfg, all_starts)
    n = len(good)
    ref_states, agent_states = states[:n], states[n : 2 * n]
    human_states = states[2 * n :] if v2 else None
    if not v2:
        comfort = comfort_checks(agent_states).all(-1).astype(np.float64)
    else:
        hc = _history_comfort(good, agent_states)
        ec = _extended_comfort(good, agent_states)

    def _score_chunk(part: list[int]) -> list[dict]:
        chunk = [good[k] for k in part]
        if not v2:
            return _score_v1(chunk, ref_states[part], agent_states[part], comfort[part], cfg)
        return _score_v2(
            chunk,
            ref_states[part],
            agent_states[part],
            human_states[part],  # type: ignore[index]
            hc[part],
            [ec[k] for k in part],
            cfg,
        )

    for part in _metric_chunks(good):
        try:
            scored = _score_chunk(part)
        except (SceneError, PlanError, ValueError):  # find the culprit; the others still score
            scored = []
            for k in part:
                try:
                    scored += _score_chunk([k])
                except (SceneError, PlanError, ValueError) as err:
                    log.warning("scene %r: %s", good[k].token, err)
                    scored.append(_nan_row(cfg, good[k].token, f"scene {good[k].token!r}: {err}"))
        for k, row in zip(part, scored, strict=True):
            if keep_states and row["valid"]:
                row["plan"], row["states"] = agent_poses[k], agent_states[k]
            rows[ok[k]] = row
    return [rows[i] for i in range(len(scenes))]


def _metric_chunks(scenes: Sequence[Scene]) -> list[list[int]]:
    """Consecutive scene indices, at most ``_METRIC_CHUNK`` and ``_METRIC_CHUNK_TRACKS``."""
    chunks: list[list[int]] = []
    widest = 0
    for k, scene in enumerate(scenes):
        tracks = len(scene.observation)
        if chunks and (
            len(chunks[-1]) < _METRIC_CHUNK
            and (len(chunks[-1]) + 1) * max(widest, tracks, 1) <= _METRIC_CHUNK_TRACKS
        ):
            chunks[-1].append(k)
            widest = max(widest, tracks)
        else:
            chunks.append([k])
            widest = tracks
    return chunks


def _extended_comfort(scenes: Sequence[Scene], agent_states: np.ndarray) -> list[float | None]:
    """EC per scene against its previous frame's plan (None where there is no such frame)."""
    token_row = {s.token: k for k, s in enumerate(scenes)}
    out: list[float | None] = []
    for k, scene in enumerate(scenes):
        prev = _previous_row(scene, scenes, token_row)
        if prev is None:
            out.append(None)
            continue
        overlap = round((scene.timestamp_us - scenes[prev].timestamp_us) / 100_000)
        value = extended_comfort(
            agent_states[k : k + 1], agent_states[prev : prev + 1], overlap=overlap
        )
        out.append(float(value[0]))
    return out


def _previous_row(scene: Scene, good: Sequence[Scene], token_row: Mapping[str, int]) -> int | None:
    """Row of the scene EC compares with: ``previous_token``, if scored and 0 < gap < 0.55 s.

    NAVSIM's one-stage script pairs a frame with the previous scored frame of its log only
    when they are under 0.55 s apart (``infer_start_adjacent_mapping``, the aggregator's
    assert); a farther previous frame drops EC and its weight.
    """
    prev = token_row.get(scene.previous_token) if scene.previous_token else None
    if prev is None:
        return None
    gap = scene.timestamp_us - good[prev].timestamp_us
    if not 0 < gap < 550_000 or round(gap / 100_000) < 1:
        return None
    return prev


def _scoring_observation(
    scene: Scene, cfg: ScorerConfig, ego_states: np.ndarray | None = None
) -> Observation:
    """v1.1: the 51-step GT observation. v2: 41 steps, without the tracks touching the ego at t = 0.

    v2's default traffic policy (log replay) drops every track whose box intersects the
    initial ego box from all frames, for the agent and for the human filter (``pdms.md`` 2.3).
    With ``cfg.traffic == "reactive"`` the vehicles then react to ``ego_states`` (the simulated
    proposal the observation is for).
    """
    if cfg.version == "v1.1":
        return scene.observation
    obs = scene.observation.truncated(41).without_initial_overlap(scene.ego.pose)
    if cfg.traffic == "reactive" and ego_states is not None:
        from navsim_adapter.traffic import reactive_observation

        obs = reactive_observation(obs, ego_states)
    return obs


def _chunk_metrics(
    scenes: Sequence[Scene],
    proposals: Sequence[np.ndarray],
    cfg: ScorerConfig,
    ego: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """Metrics of ``proposals`` (each ``[S, T, 11]``, row s of scene s), each ``[S, len]``.

    ``ego``: ``[S, T, 11]`` the states reactive traffic reacts to (all proposals of a scene are
    scored in the traffic of that one trajectory, as NAVSIM simulates it once per scene).
    """
    per_scene = np.stack(proposals, axis=1)  # [S, K, T, 11]
    s, k = per_scene.shape[:2]
    m = batch_metrics(
        scenes,
        per_scene.reshape(s * k, *per_scene.shape[2:]),
        np.repeat(np.arange(s), k),
        [
            _scoring_observation(scene, cfg, None if ego is None else ego[j])
            for j, scene in enumerate(scenes)
        ],
        version=cfg.version,
        map_radius=cfg.map_radius,
    )
    return {key: value.reshape(s, k) for key, value in m.items()}


def _score_v1(scenes, ref, agent, comfort, cfg: ScorerConfig) -> list[dict]:
    m = _chunk_metrics(scenes, [ref, agent], cfg)
    # The reference's comfort never enters the score.
    m["comfort"] = np.stack([np.full(len(scenes), np.nan), comfort], axis=1)
    m["ep"] = normalize_progress_v1(
        m["raw_progress"], multiplier(m, V1_METRICS), cfg.progress_distance_threshold
    )
    m["score"] = aggregate_v1(m, cfg.weights_v1)
    out = []
    for j, scene in enumerate(scenes):
        row = {"token": scene.token, "valid": True, "error": ""}
        row.update({k: float(m[k][j, 1]) for k in _V1_KEYS})
        out.append(row)
    return out


def _history_comfort(scenes: Sequence[Scene], agent_states: np.ndarray) -> np.ndarray:
    """HC per scene: the logged past samples + the 41 simulated states, v2 windows.

    The past is sampled at 0.1 s over the real frame times (14 samples for frames exactly
    0.5 s apart), so scenes are grouped by their sample times. Treated as uniform 0.1 s
    although the last past sample -> t = 0 gap is 0.2 s (a quirk of the official code).
    """
    out = np.ones(len(scenes))
    groups: dict[tuple[int, ...], list[int]] = {}
    for k, s in enumerate(scenes):
        if s.human_past is not None:
            key = tuple(history_times_us(_past_times(s)).tolist())
            groups.setdefault(key, []).append(k)
    for idx in groups.values():
        past = history_states(
            np.stack([scenes[k].human_past for k in idx]),
            np.stack([scenes[k].human_past_dynamics for k in idx]),
            _past_times(scenes[idx[0]]),
        )
        full = np.concatenate([past, agent_states[idx]], axis=1)
        out[idx] = comfort_checks(full, V2_WINDOWS, at_center=True).all(-1).astype(np.float64)
    return out


def _past_times(scene: Scene) -> np.ndarray | None:
    """The past frames' times relative to the current frame (the last one), or None."""
    t = scene.human_past_times_us
    return None if t is None else t - t[-1]


def _score_v2(scenes, ref, agent, human, hc, ec, cfg: ScorerConfig) -> list[dict]:
    # The sub-metrics of the simulated proposals (the comfort terms come per scene, below).
    keys = tuple(x.key for x in V2_METRICS if x.compute is not None or x.key == "ep")

    def scored(proposals: list[np.ndarray], ego: np.ndarray) -> dict[str, np.ndarray]:
        m = _chunk_metrics(scenes, proposals, cfg, ego)
        mult = multiplier(m, V2_METRICS)
        m["ep"] = normalize_progress_v2(m["raw_progress"], mult, cfg.progress_distance_threshold)
        return m

    m = scored([ref, agent], agent)  # the agent's EP is normalised against the reference
    # The human is scored alone (its EP against its own progress) and without a past (HC 1).
    h = scored([human], human) if cfg.human_penalty_filter else None
    out = []
    for j, scene in enumerate(scenes):
        agent_vals = {k: float(m[k][j, 1]) for k in keys}
        agent_vals["hc"] = float(hc[j])
        agent_vals["ec"] = float("nan") if ec[j] is None else ec[j]
        if h is not None:
            human_vals = {k: float(h[k][j, 0]) for k in keys}
            human_vals["hc"] = 1.0
            shown = {k: (1.0 if human_vals.get(k) == 0.0 else v) for k, v in agent_vals.items()}
            used = shown if cfg.human_filter_recompute else agent_vals
        else:
            shown = used = agent_vals
        arr = {k: np.array([v]) for k, v in used.items()}
        score = float(aggregate_v2(arr, cfg.weights_v2, with_ec=ec[j] is not None)[0])
        row = {"token": scene.token, "valid": True, "error": ""}
        row.update(shown)
        row["score"] = score
        out.append(row)
    return out


def average_row(rows: Sequence[Mapping], keys: Sequence[str]) -> dict:
    """NAVSIM's ``average`` row: NaN-skipping mean of each metric; valid = all rows valid."""
    out: dict = {"token": "average", "valid": bool(all(r["valid"] for r in rows)), "error": ""}
    for k in keys:
        vals = np.array([r[k] for r in rows], dtype=np.float64)
        out[k] = float(np.nanmean(vals)) if np.isfinite(vals).any() else float("nan")
    return out

"""``worldtest``: the open-loop test set of the built-in world, curated like NAVSIM's navtest.

The episodes are route-scenario instances on the held-out map (``bevad.world.maps.EVAL_MAPS``),
every scenario with several seeds, run to their end by the expert and logged at the suite's image
size (``bevad collect --split worldtest``). Scenes start every 0.5 s (stride 5 at 10 Hz). A scene
is kept unless (:func:`curate`, in this order):

1. ``expert_failed``: the expert's own log (the ``human`` planner) has NC < 1 or DAC < 1 - the
   world and the scorer disagree there, so the scene cannot be scored fairly (NAVSIM drops scenes
   with label errors the same way);
2. ``standing_still``: the ego stands (speed < ``still_speed``) and its logged 4 s future moves
   less than ``still_distance``: nothing to decide (a stopping decision made earlier is kept);
3. ``trivial``: a constant-velocity plan already scores PDMS >= ``cv_threshold`` (navtest's rule:
   scenes where driving straight on at the current speed is good enough say nothing about a
   planner).

The kept tokens ship in the suite file. :func:`log_paths` checks that a directory holds this
split's logs (same seeds, same scenarios) and :func:`select_scenes` keeps exactly the listed
tokens, so ``bevad score --scenes DIR --split worldtest`` scores the curated set or fails loudly.

Examples:
    >>> rule = CurationRule()
    >>> curate_one({"score": 0.9, "nc": 1, "dac": 1}, {"score": 1, "nc": 1, "dac": 1}, 5.0, 20.0, rule)
    'trivial'
    >>> curate_one({"score": 0.4, "nc": 1, "dac": 1}, {"score": 1, "nc": 0, "dac": 1}, 5.0, 20.0, rule)
    'expert_failed'
    >>> curate_one({"score": 0.4, "nc": 1, "dac": 1}, {"score": 1, "nc": 1, "dac": 1}, 5.0, 20.0, rule)
    'kept'
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

from bevad.suites.files import Suite, SuiteError, is_suite, load_suite

__all__ = [
    "CurationRule",
    "curate",
    "curate_one",
    "log_paths",
    "select_scenes",
    "split_tokens",
]

REASONS = ("kept", "expert_failed", "standing_still", "trivial")


@dataclass(frozen=True)
class CurationRule:
    """Thresholds of the worldtest curation (module docstring).

    Args:
        cv_threshold: a scene where constant velocity scores PDMS >= this is trivial (navtest 0.8).
        still_speed: the ego "stands" below this speed, m/s.
        still_distance: ... and its logged 4 s future moves less than this, m.
    """

    cv_threshold: float = 0.8
    still_speed: float = 0.3
    still_distance: float = 1.0

    def to_dict(self) -> dict[str, float]:
        return asdict(self)


def curate_one(
    cv: Mapping[str, float],
    human: Mapping[str, float],
    speed: float,
    future_distance: float,
    rule: CurationRule,
) -> str:
    """The fate of one scene: ``"kept"`` or the reason it is dropped (see the module docstring).

    Args:
        cv: the constant-velocity planner's score row (``score``).
        human: the expert log's score row (``nc``, ``dac``).
        speed: ego speed at the scene, m/s.
        future_distance: distance of the last logged future pose from the ego, m.
        rule: the thresholds.

    Raises:
        SuiteError: if a row is invalid (NaN) or lacks a metric.
    """
    try:
        nc, dac, cv_score = float(human["nc"]), float(human["dac"]), float(cv["score"])
    except KeyError as err:
        raise SuiteError(
            f"curation needs the human row's nc/dac and the cv row's score: {err}"
        ) from None
    if cv_score != cv_score or nc != nc or dac != dac:
        raise SuiteError("curation got an invalid (NaN) score row; score every scene first")
    if nc < 1.0 or dac < 1.0:
        return "expert_failed"
    if speed < rule.still_speed and future_distance < rule.still_distance:
        return "standing_still"
    if cv_score >= rule.cv_threshold:
        return "trivial"
    return "kept"


def curate(
    tokens: Sequence[str],
    cv_rows: Mapping[str, Mapping[str, float]],
    human_rows: Mapping[str, Mapping[str, float]],
    motion: Mapping[str, tuple[float, float]],
    rule: CurationRule | None = None,
) -> tuple[dict[str, str], dict[str, int]]:
    """Apply :func:`curate_one` to every token.

    Args:
        tokens: the candidate scenes, in order.
        cv_rows: constant-velocity score rows by token.
        human_rows: expert-log score rows by token.
        motion: ``token -> (ego speed, logged future distance)``.
        rule: thresholds (default :class:`CurationRule`).

    Returns:
        ``({token: reason}, counts per reason)`` (``counts["scenes"]`` is the total).

    Raises:
        SuiteError: if a token has no row in one of the mappings.
    """
    rule = rule or CurationRule()
    missing = [t for t in tokens if t not in cv_rows or t not in human_rows or t not in motion]
    if missing:
        raise SuiteError(f"{len(missing)} scenes lack a score row or motion, e.g. {missing[:3]}")
    fate = {t: curate_one(cv_rows[t], human_rows[t], *motion[t], rule) for t in tokens}
    counts = Counter(fate.values())
    return fate, {"scenes": len(tokens), **{r: counts.get(r, 0) for r in REASONS}}


def split_tokens(suite: Suite | str = "worldtest") -> list[str]:
    """Every curated token of a worldtest version, in episode order."""
    suite = load_suite(suite) if isinstance(suite, str) else suite
    return [t for e in suite.entries for t in e["tokens"]]


def log_paths(sources: Iterable[str | Path], suite: Suite | str = "worldtest") -> list[Path]:
    """The logs of ``suite`` under ``sources`` (directories or files), checked against the split.

    Every episode that contributes tokens must be there as ``<log>.mcap`` with the seed and the
    scenario the suite lists (a log from another collection run is refused, not silently scored).

    Raises:
        SuiteError: if a log is missing or belongs to another run.
    """
    from bevad.logs.reader import LogError, LogReader

    suite = load_suite(suite) if isinstance(suite, str) else suite
    found: dict[str, Path] = {}
    for src in map(Path, sources):
        files = sorted(src.rglob("*.mcap")) if src.is_dir() else [src]
        for f in files:
            found.setdefault(f.stem, f)
    out, problems = [], []
    for e in suite.entries:
        if not e["tokens"]:
            continue
        path = found.get(e["log"])
        if path is None:
            problems.append(f"{e['log']}.mcap missing")
            continue
        try:
            info = LogReader(path, decode_images=False).info
        except LogError as err:
            problems.append(f"{path}: unreadable ({err})")
            continue
        want = e["instance"]
        if int(info.seed) != int(want["seed"]) or info.scenario != want["scenario"]:
            problems.append(
                f"{path} is {info.scenario} seed {info.seed}, the split lists {want['scenario']} "
                f"seed {want['seed']}"
            )
            continue
        out.append(path)
    if problems:
        raise SuiteError(
            f"{suite.full_name}: {len(problems)} of its logs are not in {list(map(str, sources))} "
            f"as collected by `bevad collect --split {suite.full_name}`: " + "; ".join(problems[:5])
        )
    return out


def select_scenes(scenes: Sequence, suite: Suite | str = "worldtest") -> list:
    """Exactly the curated scenes of ``suite``, in the suite's order.

    Raises:
        SuiteError: if a listed token is not among ``scenes`` (logs cut short, another stride).
    """
    suite = load_suite(suite) if isinstance(suite, str) else suite
    by_token = {s.token: s for s in scenes}
    tokens = split_tokens(suite)
    missing = [t for t in tokens if t not in by_token]
    if missing:
        raise SuiteError(
            f"{suite.full_name}: {len(missing)} of its {len(tokens)} tokens are not in the scenes, "
            f"e.g. {missing[:3]} (logs cut by --max-frames, or scenes not at --stride "
            f"{suite.data['stride']}?)"
        )
    return [by_token[t] for t in tokens]


def resolve_split(split: str | None, sources, *, stride: int, metric_cache=None):
    """``bevad score --split``: a shipped worldtest version checks and narrows ``--scenes``.

    The ``bevad.scene_splits`` entry point (navsim_adapter never imports the suites itself).

    Args:
        split: the ``--split`` value (None or a name that is not a shipped suite: not ours).
        sources: the ``--scenes`` paths (world logs, or saved ``*.scenes.pkl`` files).
        stride: the ``--stride`` the scenes are cut at (must be the suite's).
        metric_cache: the ``--metric-cache`` directory, if any (refused: worldtest scores logs).

    Returns:
        None if ``split`` is not a shipped suite, else ``(full name, sources, select)``: the
        split's logs under ``sources`` and :func:`select_scenes` for this suite.
    """
    if not is_suite(split):
        return None
    suite = load_suite(split)
    if suite.name != "worldtest":
        raise ValueError(
            f"--split {split} is the closed-loop benchmark: bevad drive --routes worldbench"
        )
    if metric_cache or not sources:
        raise ValueError(f"--split {split} scores world logs: give --scenes DIR, no cache")
    if stride != suite.data["stride"]:
        raise ValueError(
            f"{suite.full_name} has scenes every {suite.data['stride']} frames, "
            f"got --stride {stride}"
        )

    def select(scenes):
        return select_scenes(scenes, suite)

    select.tokens = split_tokens(suite)  # the curated tokens (two-stage builds only their groups)

    if all(str(src).endswith(".scenes.pkl") for src in sources):
        return suite.full_name, sources, select  # saved scenes (no logs); tokens still checked
    return suite.full_name, log_paths(sources, suite), select

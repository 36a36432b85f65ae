"""The shipped suite files (``bevad/suites/data/<name>-<version>.json``): find, read, write.

A suite file is plain JSON: ``name``, ``version``, how it was built (maps, sampler seed and size),
and its ``episodes`` (worldtest: the route-scenario instance and the curated tokens of each
episode) or ``routes`` (worldbench). ``worldtest`` alone means the newest version shipped;
``worldtest-v2`` names one version exactly.

Examples:
    >>> suite_names()
    ['worldbench', 'worldtest']
    >>> s = load_suite("worldbench")
    >>> s.full_name.startswith("worldbench-v"), len(s.instances) >= 48
    (True, True)
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bevad.world.scenarios import ScenarioInstance

__all__ = ["DATA_DIR", "Suite", "SuiteError", "load_suite", "suite_names", "suite_path"]

DATA_DIR = Path(__file__).parent / "data"
SUITES = ("worldbench", "worldtest")
_NAME = re.compile(r"^(worldtest|worldbench)(?:-(v\d+))?$")


class SuiteError(ValueError):
    """An unknown suite name or version, or a suite file that does not parse."""


@dataclass
class Suite:
    """One version of a suite, as read from its file.

    Attributes:
        name: ``worldtest`` or ``worldbench``.
        version: ``v1``, ``v2``, ...
        data: the whole file.
        instances: the episodes' (routes') route-scenario instances, in order.
    """

    name: str
    version: str
    data: dict[str, Any]
    instances: list[ScenarioInstance] = field(default_factory=list)

    @property
    def full_name(self) -> str:
        """``<name>-<version>``: the leaderboard split label."""
        return f"{self.name}-{self.version}"

    @property
    def entries(self) -> list[dict[str, Any]]:
        """The per-episode (worldtest) or per-route (worldbench) records of the file."""
        return self.data["episodes" if self.name == "worldtest" else "routes"]


def suite_names() -> list[str]:
    """Every suite shipped with the package (without versions)."""
    return sorted(SUITES)


def _versions(name: str) -> list[str]:
    found = [p.stem[len(name) + 1 :] for p in DATA_DIR.glob(f"{name}-v*.json")]
    return sorted(found, key=lambda v: int(v[1:]))


def parse_name(spec: str) -> tuple[str, str | None]:
    """``"worldtest"`` -> ``("worldtest", None)``; ``"worldtest-v2"`` -> ``("worldtest", "v2")``.

    Raises:
        SuiteError: if ``spec`` names no suite.
    """
    m = _NAME.match(str(spec))
    if m is None:
        raise SuiteError(
            f"unknown suite {spec!r}; shipped suites: "
            + ", ".join(f"{n} ({', '.join(_versions(n)) or 'no file'})" for n in SUITES)
        )
    return m.group(1), m.group(2)


def is_suite(spec: str | None) -> bool:
    """Whether ``spec`` names a shipped suite (``worldtest``, ``worldbench-v2``, ...)."""
    return spec is not None and _NAME.match(str(spec)) is not None


def suite_path(name: str, version: str) -> Path:
    """Where ``<name>-<version>.json`` lives in the package."""
    return DATA_DIR / f"{name}-{version}.json"


def load_suite(spec: str) -> Suite:
    """Read a shipped suite: ``worldtest`` (newest version) or ``worldtest-v2``.

    Raises:
        SuiteError: for an unknown name or version, or a malformed file.
    """
    name, version = parse_name(spec)
    versions = _versions(name)
    if not versions:
        raise SuiteError(
            f"no {name} file in {DATA_DIR}; build it with python -m bevad.suites.build"
        )
    version = version or versions[-1]
    if version not in versions:
        raise SuiteError(f"{name} has no version {version!r}; shipped: {versions}")
    path = suite_path(name, version)
    try:
        data = json.loads(path.read_text())
        records = data["episodes" if name == "worldtest" else "routes"]
        instances = [ScenarioInstance.from_dict(r["instance"]) for r in records]
    except (json.JSONDecodeError, KeyError, TypeError) as err:
        raise SuiteError(f"{path}: not a {name} suite file ({type(err).__name__}: {err})") from err
    if data.get("name") != name or data.get("version") != version:
        raise SuiteError(
            f"{path}: says it is {data.get('name')}-{data.get('version')}, not {name}-{version}"
        )
    return Suite(name, version, data, instances)


def write_suite(data: dict[str, Any]) -> Path:
    """Write a suite file (used by :mod:`bevad.suites.build`); stable formatting for diffs."""
    path = suite_path(data["name"], data["version"])
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=1, sort_keys=False) + "\n")
    return path

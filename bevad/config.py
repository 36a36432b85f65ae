"""Structured configs: dataclass schemas, YAML files, dotted overrides.

Every job has a dataclass schema. :func:`load_config` merges, in order, the schema defaults, an
optional YAML file and ``key.sub=value`` overrides from the command line (OmegaConf does the merge
and the type conversion, so we do not maintain a parser). An unknown key or a value of the wrong
type raises :class:`ConfigError` naming the key and listing the valid ones. :func:`save_config`
writes the resolved config next to a run's outputs.

Extension points are registries by name (``planner.kind``, ``planner.representation``, presets),
not import paths in the config, so a config names only data.

Examples:
    >>> from dataclasses import dataclass
    >>> @dataclass
    ... class Job:
    ...     steps: int = 10
    ...     name: str = "run"
    >>> load_config(Job, overrides=["steps=3"]).steps
    3
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, TypeVar

from omegaconf import DictConfig, ListConfig, OmegaConf
from omegaconf.errors import ConfigAttributeError, ConfigKeyError, OmegaConfBaseException

__all__ = [
    "ConfigError",
    "config_to_dict",
    "load_config",
    "load_yaml",
    "save_config",
]

T = TypeVar("T")


class ConfigError(ValueError):
    """A config has an unknown key, a value of the wrong type, or a bad component."""


def _valid_keys(node: Any) -> list[str]:
    if isinstance(node, DictConfig):
        return sorted(str(k) for k in node.keys())
    return []


def _explain(err: OmegaConfBaseException, source: str) -> ConfigError:
    key = err.full_key or err.key or "?"
    if isinstance(err, (ConfigKeyError, ConfigAttributeError)):
        valid = _valid_keys(err.parent_node)
        hint = f"; valid keys here: {', '.join(valid)}" if valid else ""
        return ConfigError(f"unknown config key '{key}' (from {source}){hint}")
    msg = str(err).split("\n")[0]
    return ConfigError(f"bad value for config key '{key}' (from {source}): {msg}")


def load_yaml(path: str | Path) -> DictConfig:
    """Read a YAML file into a ``DictConfig``, with a clear error for a missing or bad file."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file not found: {path}")
    try:
        node = OmegaConf.load(path)
    except Exception as err:  # yaml errors come in several types
        raise ConfigError(f"cannot parse config file {path}: {err}") from err
    if not isinstance(node, DictConfig):
        raise ConfigError(f"config file {path} must hold a mapping at the top level")
    return node


def load_config(
    schema: type[T],
    path: str | Path | None = None,
    overrides: Sequence[str] = (),
    *,
    base: Mapping | None = None,
) -> T:
    """Build a ``schema`` instance from defaults, a YAML file and dotted overrides.

    Args:
        schema: a dataclass type describing every valid key.
        path: optional YAML file; keys at the top level that the schema lacks are an error.
        overrides: ``key.sub=value`` strings, applied last.

    Keyword Args:
        base: an optional mapping merged before the YAML file (e.g. a preset).

    Returns:
        An instance of ``schema`` (a real dataclass, ``__post_init__`` checks included).

    Raises:
        ConfigError: on an unknown key, a wrong type, a malformed override or a bad file.
    """
    merged = OmegaConf.structured(schema)
    layers: list[tuple[str, Any]] = []
    if base is not None:
        layers.append(("preset", OmegaConf.create(dict(base))))
    if path is not None:
        layers.append((str(path), load_yaml(path)))
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override '{item}' must look like key.sub=value")
        layers.append((f"override '{item}'", OmegaConf.from_dotlist([item])))
    for source, layer in layers:
        try:
            merged = OmegaConf.merge(merged, layer)
        except OmegaConfBaseException as err:
            raise _explain(err, source) from None
    try:
        obj = OmegaConf.to_object(merged)
    except OmegaConfBaseException as err:
        raise _explain(err, "the merged config") from None
    except (TypeError, ValueError) as err:  # from __post_init__ checks
        raise ConfigError(str(err)) from err
    return obj


def config_to_dict(cfg: Any) -> dict:
    """A dataclass (or OmegaConf node) as plain nested dicts and lists."""
    if dataclasses.is_dataclass(cfg):
        return OmegaConf.to_container(OmegaConf.structured(cfg), resolve=True)
    if isinstance(cfg, (DictConfig, ListConfig)):
        return OmegaConf.to_container(cfg, resolve=True)
    return dict(cfg)


def save_config(cfg: Any, directory: str | Path, name: str = "config.yaml") -> Path:
    """Write the resolved ``cfg`` as YAML into ``directory`` (created if needed)."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    out = directory / name
    tmp = out.with_suffix(out.suffix + ".tmp")
    tmp.write_text(OmegaConf.to_yaml(OmegaConf.create(config_to_dict(cfg))))
    tmp.replace(out)
    return out

"""``bevad train`` and ``bevad validate``.

    bevad train --list
    bevad train bevad_m --print-config                 # every key with its value
    bevad train bevad_m tiny=true data.dataset=runs/demo/data steps=200
    bevad train bevad_m --dry-run tiny=true            # options and key=value in any order
    bevad train bevad_m --resume output_dir=runs/bevad_m
    bevad validate recipes/configs/tokenizer_p4_masked.yaml

A run goes to ``output_dir`` (default ``runs/<config>``, ``runs/tiny/<config>`` with
``tiny=true``); a directory that already holds a run is refused unless ``--resume`` continues it
or ``--overwrite`` replaces it.

Distributed: ``torchrun --nproc_per_node 2 -m recipes.train_il CONFIG key=value ...``.
"""

from __future__ import annotations

import argparse

from bevad.config import ConfigError
from recipes.config import (
    config_warnings,
    list_configs,
    load_train_config,
    resolve_config_path,
    to_yaml,
)


def _train(args: argparse.Namespace) -> int:
    if args.list:
        rows = list_configs()
        width = max(len(name) for name, _ in rows)
        for name, description in rows:
            print(f"{name.ljust(width)}  {description}")
        return 0
    path, overrides = _split(args.words)
    if path is None and not overrides and not args.print_config:
        raise ConfigError("give a config (a path or a shipped name; see bevad train --list)")
    if args.resume and args.overwrite:
        raise ConfigError(
            "--resume continues the run in output_dir, --overwrite replaces it: pick one"
        )
    cfg = load_train_config(path, overrides)
    if args.print_config:
        print(to_yaml(cfg), end="")
        return 0
    from recipes.run_dir import check_run_dir

    # Before anything is built: a refused directory costs nothing and changes nothing.
    check_run_dir(cfg.output_dir, resume=args.resume, overwrite=args.overwrite)
    if args.dry_run:
        from bevad.policy import make_policy

        for warning in config_warnings(cfg):
            print(f"warning: {warning}")
        policy = make_policy(cfg.policy)
        n = sum(p.numel() for p in policy.parameters())
        print(
            f"{cfg.policy.name}: {n / 1e6:.2f}M parameters; stages: {', '.join(policy.module.keys())}"
        )
        print(f"output_dir: {cfg.output_dir}")
        return 0
    from recipes.run_dir import run_summary
    from recipes.train_il import recipe_main

    last = recipe_main(cfg, resume=args.resume, overwrite=args.overwrite)
    print(run_summary(cfg, last, config=path, overrides=overrides))
    return 0


def _split(words: list[str]) -> tuple[str | None, list[str]]:
    """The config (the one word without ``=``; none: the defaults) and the overrides."""
    configs = [w for w in words if "=" not in w]
    if len(configs) > 1:
        raise ConfigError(
            f"one config at a time, got {', '.join(configs)}; overrides look like key.sub=value"
        )
    return (configs[0] if configs else None), [w for w in words if "=" in w]


def _validate(args: argparse.Namespace) -> int:
    problems = []
    for config in args.configs:
        try:
            path = resolve_config_path(config)
            cfg = load_train_config(path, args.overrides)
            from bevad.policy import make_policy

            make_policy(cfg.policy)
        except (ConfigError, ValueError) as err:
            problems.append(f"{config}: {err}")
        else:
            for warning in config_warnings(cfg):
                print(f"{config}: warning: {warning}")
            print(f"{config}: ok")
    if problems:
        raise ConfigError(f"{len(problems)} config(s) failed:\n" + "\n".join(problems))
    return 0


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "train",
        help="imitation learning with a recipe config",
        description="Train a policy by imitation. Options and key=value overrides may come in "
        "any order.",
        epilog="Every key with its default: bevad train CONFIG --print-config (add overrides to "
        "see their effect). Shipped configs: bevad train --list.",
    )
    p.add_argument(
        "words",
        nargs="*",
        metavar="CONFIG|key=value",
        help="a YAML config or the name of a shipped one, then dotted overrides (steps=100 "
        "tiny=true)",
    )
    p.add_argument("--list", action="store_true", help="list the shipped configs")
    p.add_argument(
        "--print-config", action="store_true", help="print the resolved config (every key) and stop"
    )
    p.add_argument(
        "--resume", action="store_true", help="continue from output_dir's last checkpoint"
    )
    p.add_argument("--overwrite", action="store_true", help="replace the run already in output_dir")
    p.add_argument(
        "--dry-run",
        action="store_true",
        help="check the config and output_dir, build the policy, stop",
    )
    p.set_defaults(func=_train, free_words="words")
    v = subparsers.add_parser("validate", help="check configs: every bad key and value")
    v.add_argument("configs", nargs="+", help="YAML configs or shipped names")
    v.add_argument("--override", dest="overrides", action="append", default=[], help="key=value")
    v.set_defaults(func=_validate)

"""``bevad train`` and ``bevad validate``.

    bevad train --list
    bevad train bevad_m tiny=true data.dataset=runs/demo/data steps=200
    bevad train recipes/configs/bevad_m.yaml --resume output_dir=runs/bevad_m
    bevad validate recipes/configs/tokenizer_p4.yaml

Distributed: ``torchrun --nproc_per_node 2 -m recipes.train_il CONFIG key=value ...``.
"""

from __future__ import annotations

import argparse

from bevad.config import ConfigError
from recipes.config import list_configs, load_train_config, resolve_config_path


def _train(args: argparse.Namespace) -> int:
    if args.list:
        rows = list_configs()
        width = max(len(name) for name, _ in rows)
        for name, description in rows:
            print(f"{name.ljust(width)}  {description}")
        return 0
    if args.config is None:
        raise ConfigError("give a config (a path or a shipped name; see bevad train --list)")
    path, overrides = _split(args.config, args.overrides)
    cfg = load_train_config(path, overrides)
    if args.dry_run:
        from bevad.policy import make_policy

        policy = make_policy(cfg.policy)
        n = sum(p.numel() for p in policy.parameters())
        print(
            f"{cfg.policy.name}: {n / 1e6:.2f}M parameters; stages: {', '.join(policy.module.keys())}"
        )
        return 0
    from recipes.train_il import recipe_main

    last = recipe_main(cfg, resume=args.resume)
    for k, v in sorted(last.items()):
        print(f"{k:28s} {v:.4f}")
    return 0


def _split(config: str, overrides: list[str]) -> tuple[str | None, list[str]]:
    # `bevad train steps=3` (no file) is allowed: the defaults plus overrides.
    if "=" in config:
        return None, [config, *overrides]
    return config, list(overrides)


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
            print(f"{config}: ok")
    if problems:
        raise ConfigError(f"{len(problems)} config(s) failed:\n" + "\n".join(problems))
    return 0


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("train", help="imitation learning with a recipe config")
    p.add_argument("config", nargs="?", help="a YAML config or the name of a shipped one")
    p.add_argument("overrides", nargs="*", help="dotted overrides, e.g. steps=100 tiny=true")
    p.add_argument("--list", action="store_true", help="list the shipped configs")
    p.add_argument(
        "--resume", action="store_true", help="continue from output_dir's last checkpoint"
    )
    p.add_argument("--dry-run", action="store_true", help="load the config, build the policy, stop")
    p.set_defaults(func=_train)
    v = subparsers.add_parser("validate", help="check configs: every bad key, value and component")
    v.add_argument("configs", nargs="+", help="YAML configs or shipped names")
    v.add_argument("--override", dest="overrides", action="append", default=[], help="key=value")
    v.set_defaults(func=_validate)

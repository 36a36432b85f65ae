"""The ``bevad`` command: one subcommand per job of the flow.

    bevad collect --out logs/ --episodes 8        # world -> MCAP logs
    bevad convert logs/*.mcap --out data/          # logs -> memmapped dataset
    bevad cache-bev --checkpoint RUN --dataset data/  # frozen BEV features for planner-only runs
    bevad train recipes/configs/bevad_s.yaml       # imitation learning
    bevad score ...                                 # open-loop PDMS
    bevad drive ...                                 # closed loop in the world
    bevad demo                                      # all of it, small, on one CPU
    bevad study tiny --budget-hours 2               # PDMS / DS against steps and data size

Each subcommand lives with the code it runs. ``SUBCOMMANDS`` maps its name to the module that
defines ``add_parser(subparsers)`` and to the one-line help ``bevad --help`` shows. Only the
module of the subcommand being run is imported (the others get a placeholder parser with that
help), so ``bevad --help`` and ``--version`` never import torch. A new subcommand is one line
here plus ``add_parser`` in its module; ``tests/test_cli.py`` checks that both helps agree.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence

import bevad

#: subcommand -> (module with ``add_parser(subparsers)``, help line), in the order of the flow.
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "contract": ("bevad.contract_cli", "print every tensordict key, dtype and shape"),
    "collect": (
        "bevad.world.collect",
        "run scenarios with the expert and write one MCAP log per episode",
    ),
    "convert": (
        "bevad.data.convert",
        "convert MCAP logs into a memmapped training dataset (appends; refuses duplicates)",
    ),
    "cache-bev": (
        "bevad.data.bev_cache",
        "cache a frozen perception's BEV features in a dataset (planner-only training)",
    ),
    "train": ("recipes.cli", "imitation learning with a recipe config"),
    "validate": ("recipes.cli", "check configs: every bad key and value"),
    "demo": ("bevad.demo", "run the whole flow small, on one CPU machine"),
    "study": ("bevad.study", "PDMS and DS of planners against steps and data size"),
    "drive": (
        "bevad.closed_loop.cli",
        "closed-loop driving in the world (DS, SR, IR_s, IR_d, abilities), or score CARLA results",
    ),
    "score": ("navsim_adapter.cli", "open-loop PDMS v1.1 / EPDMS of a planner or a submission"),
    "leaderboard": ("navsim_adapter.cli", "keep and render a local PDMS leaderboard (SQLite)"),
    "compile-metric-cache": (
        "navsim_adapter.cli",
        "decode an official metric cache once into a compiled store that score reads",
    ),
}

#: options of ``bevad`` itself, none of which takes a value (so the command is the first word).
_TOP_LEVEL_OPTIONS = ("-h", "--help", "--version", "-v", "--verbose")


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The ``bevad`` parser with ``command``'s real sub-parser; every other one is a placeholder.

    Args:
        command: the subcommand to import and register fully (None: none, for ``bevad --help``).
    """
    parser = argparse.ArgumentParser(
        prog="bevad",
        description="Learn, score and drive end-to-end planners (BevAD) on a built-in world.",
    )
    parser.add_argument("--version", action="version", version=f"bevad {bevad.__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    if command in SUBCOMMANDS:
        module_name = SUBCOMMANDS[command][0]
        importlib.import_module(module_name).add_parser(subparsers)
        if command not in subparsers.choices:
            raise RuntimeError(f"{module_name}.add_parser did not register '{command}'")
    for name, (_, help_line) in SUBCOMMANDS.items():
        if name not in subparsers.choices:
            subparsers.add_parser(name, help=help_line)
    return parser


def _command(argv: Sequence[str]) -> str | None:
    """The subcommand named in ``argv``: its first word that is not an option of ``bevad``."""
    for arg in argv:
        if arg not in _TOP_LEVEL_OPTIONS:
            return arg
    return None


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser(_command(argv))
    args, extra = parser.parse_known_args(argv)
    # A subcommand whose free words may follow its options (`bevad train CFG --dry-run k=v`)
    # names the list they join with ``set_defaults(free_words=DEST)``; argparse alone stops
    # collecting positionals at the first option.
    dest = getattr(args, "free_words", None)
    unknown = [w for w in extra if dest is None or w.startswith("-")]
    if unknown:
        parser.error(f"unrecognized arguments: {' '.join(unknown)}")
    if extra:
        setattr(args, dest, [*getattr(args, dest), *extra])
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        datefmt="%H:%M:%S",
    )
    if args.command is None:
        parser.print_help()
        return 0
    try:
        return int(args.func(args) or 0)
    except (ValueError, FileNotFoundError, FileExistsError) as err:
        # Library errors already name the key/file and the fix; a traceback adds nothing.
        logging.getLogger("bevad").debug("error", exc_info=True)
        print(f"bevad {args.command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

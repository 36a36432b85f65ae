"""The ``bevad`` command: one subcommand per job of the flow.

    bevad collect --out logs/ --episodes 8        # world -> MCAP logs
    bevad convert logs/*.mcap --out data/          # logs -> memmapped dataset
    bevad train recipes/configs/bevad_s.yaml       # imitation learning
    bevad score ...                                 # open-loop PDMS
    bevad drive ...                                 # closed loop in the world
    bevad demo                                      # all of it, small, on one CPU

Each subcommand lives with the code it runs: ``SUBCOMMANDS`` maps its name to a module that
defines ``add_parser(subparsers)``; the parser sets ``func`` which receives the parsed args. The
modules are imported lazily so ``bevad --help`` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence

import bevad

#: subcommand name -> module with ``add_parser(subparsers)``, in the order of the flow.
SUBCOMMANDS: dict[str, str] = {
    "contract": "bevad.contract_cli",
    "collect": "bevad.world.collect",
    "convert": "bevad.data.convert",
    "train": "recipes.cli",
    "demo": "bevad.demo",
    "drive": "bevad.closed_loop.cli",
    "score": "navsim_adapter.cli",
    "leaderboard": "navsim_adapter.cli",
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="bevad",
        description="Learn, score and drive end-to-end planners (BevAD) on a built-in world.",
    )
    parser.add_argument("--version", action="version", version=f"bevad {bevad.__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, module_name in SUBCOMMANDS.items():
        module = importlib.import_module(module_name)
        module.add_parser(subparsers)
        if name not in subparsers.choices:
            raise RuntimeError(f"{module_name}.add_parser did not register '{name}'")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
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

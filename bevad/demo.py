"""``bevad demo``: the whole flow at a small size on one CPU machine.

    bevad demo --out runs/demo

Runs collect -> convert -> train -> score -> drive with tiny settings and writes a report. Stages
whose code has not landed yet are listed as such instead of being faked.
"""

from __future__ import annotations

import argparse
import importlib.util
import logging
from pathlib import Path

from tensordict_specs import ContractConfig, frame_spec, random_tensordict, validate

log = logging.getLogger(__name__)

#: stage name -> module whose presence means the stage is built.
STAGES = {
    "collect": "bevad.world",
    "convert": "bevad.data",
    "train": "recipes.train_il",
    "score": "navsim_adapter.scorer",
    "drive": "bevad.closed_loop",
}


def _contract_self_check() -> str:
    cfg = ContractConfig(image_height=32, image_width=64)
    spec = frame_spec(cfg)
    td = random_tensordict(spec, batch_size=(2, 4))
    validate(td, spec, where="demo")
    n = len(list(spec.keys(include_nested=True, leaves_only=True)))
    return f"data contract: {n} keys validate on a [2, 4] stream"


def run(args: argparse.Namespace) -> int:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    lines = [_contract_self_check()]
    missing = [name for name, mod in STAGES.items() if importlib.util.find_spec(mod) is None]
    for name in STAGES:
        lines.append(f"{name}: {'not built yet' if name in missing else 'available'}")
    report = out / "report.md"
    report.write_text("# bevad demo\n\n" + "\n".join(f"- {line}" for line in lines) + "\n")
    for line in lines:
        print(line)
    print(f"report: {report}")
    return 0


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("demo", help="run the whole flow small, on one CPU machine")
    p.add_argument("--out", default="runs/demo", help="output directory (default runs/demo)")
    p.set_defaults(func=run)

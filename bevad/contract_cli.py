"""``bevad contract``: print the data contract (every key, dtype and shape) for a rig config.

bevad contract --cameras 6 --height 128 --width 256
"""

from __future__ import annotations

import argparse

from tensordict_specs import ContractConfig, action_spec, frame_spec, model_output_spec, plan_spec
from tensordict_specs.keys import key_name


def contract_table(cfg: ContractConfig) -> list[tuple[str, str, str, str]]:
    """Rows ``(group, key, dtype, per-frame shape)`` for every leaf of the contract."""
    rows = []
    groups = [
        ("frame", frame_spec(cfg)),
        ("model", model_output_spec(cfg)),
        ("plan", plan_spec(cfg)),
        ("action", action_spec(cfg)),
    ]
    for group, spec in groups:
        for key, leaf in spec.items(include_nested=True, leaves_only=True):
            dtype = str(leaf.dtype).replace("torch.", "")
            rows.append((group, key_name(key), dtype, str(list(leaf.shape))))
    return rows


def run(args: argparse.Namespace) -> int:
    cfg = ContractConfig(num_cameras=args.cameras, image_height=args.height, image_width=args.width)
    rows = contract_table(cfg)
    widths = [max(len(r[i]) for r in rows) for i in range(4)]
    for row in rows:
        print("  ".join(cell.ljust(w) for cell, w in zip(row, widths, strict=True)))
    return 0


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("contract", help="print every tensordict key, dtype and shape")
    p.add_argument("--cameras", type=int, default=6, help="number of cameras (default 6)")
    p.add_argument("--height", type=int, default=128, help="image height in pixels")
    p.add_argument("--width", type=int, default=256, help="image width in pixels")
    p.set_defaults(func=run)

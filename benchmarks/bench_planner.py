"""Planner inference latency (diffusion S = 2, 5, 10 and the point estimator) and the peak memory
of one training step, for a policy preset.

Run::

    OMP_NUM_THREADS=2 .venv/bin/python benchmarks/bench_planner.py --preset paper --batch 1
    OMP_NUM_THREADS=2 .venv/bin/python benchmarks/bench_planner.py --preset tiny --batch 4

Latency: the planner stage alone (``policy.planner_only()``) on fixed random scene tokens (the
tokenizer's mask, so 345 of 625 tokens are live for ``paper``) and BEV, in eval mode under
``DETERMINISTIC`` interaction; the variants run interleaved, round-robin, and each reports the
median over ``--repeats`` rounds, so load on a shared machine hits them alike. The diffusion
sampler projects the scene (cross-attention keys / values, BEV values) once per call; the
"no scene cache" row recomputes them at every step. Memory: each
training step (forward, loss, backward) runs in a fresh subprocess; on CPU it reports the peak
resident set size (``VmHWM``) minus the resident size just before the step, on CUDA
``torch.cuda.max_memory_allocated`` minus the allocation before the step.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time

import torch
from tensordict import TensorDict
from tensordict.nn import InteractionType, set_interaction_type

from bevad.modules.configuration_bevad import PRESETS
from bevad.modules.losses import BevADLoss
from bevad.policy import make_policy
from tensordict_specs import keys as K


def _scene_batch(cfg, batch: int, device: str, with_targets: bool = False) -> TensorDict:
    g = torch.Generator().manual_seed(0)
    if cfg.tokenizer is not None:
        from bevad.modules.tokenizer import SceneTokenizer

        mask = SceneTokenizer(cfg.tokenizer).token_mask
    else:
        mask = torch.zeros(625, dtype=torch.bool)
    n, d = mask.numel(), cfg.scene.token_dim
    sc = cfg.scene
    td = TensorDict(
        {
            K.SCENE_TOKENS: torch.randn(batch, n, d, generator=g),
            K.SCENE_MASK: mask.expand(batch, n).clone(),
            K.SCENE_POSITIONS: torch.randn(batch, n, d, generator=g) * 0.1,
            K.BEV_FEATURES: torch.randn(
                batch, sc.bev_channels, sc.bev_height, sc.bev_width, generator=g
            ),
            K.OBS_COMMAND: torch.eye(cfg.planner.num_commands)[torch.zeros(batch).long()].bool(),
            K.OBS_EGO_SPEED: torch.full((batch, 1), 5.0),
        },
        [batch],
    )
    if with_targets:
        s = torch.arange(1, 31).float()
        td[K.TARGET_PATH] = torch.stack([s, 0.01 * s**2], -1).expand(batch, 30, 2).clone()
        td[K.TARGET_DISTANCE] = (torch.arange(1, 16) * 1.0).expand(batch, 15).clone()
    return td.to(device)


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def latency(preset: str, batch: int, repeats: int, steps: list[int], device: str) -> list[dict]:
    """Median latency (ms) per planner variant, measured round-robin."""
    variants = {}
    for kind in ("diffusion", "point"):
        torch.manual_seed(0)
        policy = make_policy(preset, [f"planner.kind={kind}"])
        variants[kind] = policy.planner_only().to(device).eval()
    cfg = variants["diffusion"].config
    td = _scene_batch(cfg, batch, device)
    runs = [(f"diffusion S={s}", "diffusion", s) for s in steps]
    runs += [(f"diffusion S={max(steps)}, no scene cache", "nocache", max(steps))]
    runs += [("point estimator", "point", None)]
    variants["nocache"] = variants["diffusion"]
    times: dict[str, list[float]] = {name: [] for name, _, _ in runs}
    with torch.no_grad(), set_interaction_type(InteractionType.DETERMINISTIC):
        for rnd in range(repeats + 1):  # round 0 warms up
            for name, kind, s in runs:
                module = variants[kind]
                if s is not None:
                    module.planner.num_inference_steps = s
                    module.planner.planner.cache_scene = kind != "nocache"
                _sync(device)
                t0 = time.perf_counter()
                module(td.clone())
                _sync(device)
                if rnd:
                    times[name].append((time.perf_counter() - t0) * 1e3)
    base = statistics.median(times["point estimator"])
    return [
        {
            "planner": name,
            "median_ms": round(statistics.median(times[name]), 2),
            "vs_point": round(statistics.median(times[name]) / base, 2),
        }
        for name, _, _ in runs
    ]


def _rss_kib(field: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field):
                return int(line.split()[1])
    return -1


def train_step_memory(preset: str, kind: str, batch: int, device: str, planner_only: bool) -> dict:
    """One forward + loss + backward; runs in this (fresh) process."""
    torch.manual_seed(0)
    policy = make_policy(preset, [f"planner.kind={kind}"]).to(device).train()
    loss_fn = policy.loss_module()
    if planner_only:
        policy = policy.planner_only()
        loss_fn = BevADLoss(policy.planner.planner.representation, policy.config.loss, None)
        td = _scene_batch(policy.config, batch, device, with_targets=True)
    else:
        from tensordict_specs import (
            ContractConfig,
            merge,
            observation_spec,
            random_tensordict,
            target_spec,
        )

        p = policy.config.perception
        contract = ContractConfig(
            num_cameras=p.num_cameras, image_height=p.image_height, image_width=p.image_width
        )
        td = random_tensordict(merge(observation_spec(contract), target_spec(contract)), (batch,))
        td[K.TARGET_BOXES][..., 3:6] = td[K.TARGET_BOXES][..., 3:6].abs() + 0.5
        td = td.to(device)
    if device.startswith("cuda"):
        torch.cuda.reset_peak_memory_stats()
        before = torch.cuda.memory_allocated()
    else:
        before = _rss_kib("VmRSS") * 1024
    t0 = time.perf_counter()
    losses = loss_fn(policy(td))
    loss_fn.total(losses).backward()
    _sync(device)
    seconds = time.perf_counter() - t0
    if device.startswith("cuda"):
        peak = torch.cuda.max_memory_allocated() - before
    else:
        peak = _rss_kib("VmHWM") * 1024 - before
    n_params = sum(p.numel() for p in policy.parameters())
    return {
        "peak_mib": round(peak / 2**20, 1),
        "step_s": round(seconds, 2),
        "params_m": round(n_params / 1e6, 2),
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--preset", default="paper", choices=sorted(PRESETS))
    parser.add_argument("--batch", type=int, default=1, help="latency batch size")
    parser.add_argument("--train-batch", type=int, default=4, help="training-step batch size")
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--steps", type=int, nargs="+", default=[2, 5, 10])
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--skip-full", action="store_true", help="skip the full-policy step")
    parser.add_argument("--skip-memory", action="store_true", help="latency only")
    parser.add_argument(
        "--_memory", nargs=3, metavar=("KIND", "SCOPE", "BATCH"), help=argparse.SUPPRESS
    )
    args = parser.parse_args(argv)
    if args._memory:
        kind, scope, batch = args._memory
        out = train_step_memory(args.preset, kind, int(batch), args.device, scope == "planner")
        print(json.dumps(out))
        return
    print(f"# preset={args.preset} device={args.device} threads={torch.get_num_threads()}")
    print(f"\n## planner latency, batch {args.batch}, median of {args.repeats} rounds\n")
    print("| planner | median ms | x point estimator |\n|---|---|---|")
    for row in latency(args.preset, args.batch, args.repeats, args.steps, args.device):
        print(f"| {row['planner']} | {row['median_ms']} | {row['vs_point']} |")
    if args.skip_memory:
        return
    print(f"\n## one training step (forward + loss + backward), batch {args.train_batch}\n")
    print("| scope | planner | params (M) | step s | peak memory MiB |\n|---|---|---|---|---|")
    scopes = ["planner"] + ([] if args.skip_full else ["full"])
    for scope in scopes:
        for kind in ("diffusion", "point"):
            cmd = [sys.executable, __file__, "--preset", args.preset, "--device", args.device,
                   "--_memory", kind, scope, str(args.train_batch)]  # fmt: skip
            res = json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout)
            print(f"| {scope} | {kind} | {res['params_m']} | {res['step_s']} | {res['peak_mib']} |")


if __name__ == "__main__":
    main()

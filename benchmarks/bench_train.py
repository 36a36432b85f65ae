"""Training throughput of the imitation-learning recipe: samples/s and the data vs compute share.

Run::

    OMP_NUM_THREADS=2 .venv/bin/python benchmarks/bench_train.py            # tiny + paper
    OMP_NUM_THREADS=2 .venv/bin/python benchmarks/bench_train.py --only tiny --steps 10
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_train.py --only tiny --threads 1 --cached
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_train.py --only tiny --threads 1 --profile 5
    .venv/bin/python benchmarks/bench_train.py --only paper --device cuda  # bf16, batch 16

Two measurements, both through :class:`recipes.train_il.ILRecipe` (its replay buffer, its
``train_step``: forward, loss, backward, clipping, schedule-free AdamW step):

* ``tiny``: the ``bevad_m`` config with ``tiny=true`` (at the recipe's default CPU batch,
  ``--tiny-batch 2 --tiny-snippet 4``: ``bevad_m.yaml``'s own 16 x 20 takes minutes a step here) on a synthetic dataset at the tiny image
  size (6 cameras x 128 x 256, made here with ``collect(source=SyntheticSource)`` +
  ``convert_logs``), ``--steps`` optimizer steps after ``--warmup`` unmeasured ones.
* ``tiny_cached`` (``--cached``, side by side with ``tiny`` in the same run): the same config
  as a planner-only stage-2 run (``freeze_bev=true``) from a frozen-BEV feature cache
  (``bevad cache-bev``, ``--draws`` draws) built from the ``tiny`` run's own perception on the
  same dataset: the tokenizer and planner train, perception and detection do not run. The
  cache build time is reported too (once per perception checkpoint, not per run).
* ``--profile N``: cProfile over N end-to-end ``tiny`` steps, the functions with the most own
  time (to see what is not model compute).
* ``paper``: the full ``bevad_m`` config (6 x 448 x 800 images, 100 x 100 x 256 BEV, 8 x 512
  head): one step at batch 1 on CPU; on CUDA the paper's batch 16, bf16 autocast, a few steps.

Per step, ``data`` is ``buffer.sample()`` (decoding, snippet assembly, camera augmentation) and
``compute`` is ``train_step`` (including the host-to-device copy), with ``torch.cuda.synchronize``
around it on CUDA. Both wall time and process CPU time (``time.process_time``, all threads) are
reported: on a shared, loaded machine wall time depends on the neighbours, CPU time much less.
A sample is one frame (``samples/s = B * n / step time``), as in the recipe's own log.
"""

from __future__ import annotations

import argparse
import json
import logging
import platform
import statistics
import tempfile
import time
from pathlib import Path

import torch

from bevad.data.convert import convert_logs
from bevad.data.frames import ConvertConfig
from bevad.world.collect import CollectConfig, collect
from bevad.world.testing import SyntheticSource
from recipes.config import load_train_config
from recipes.train_il import ILRecipe


def make_dataset(root: Path, height: int, width: int, episodes: int, frames: int) -> Path:
    """A converted dataset of synthetic episodes at ``height x width`` (what the policy reads)."""
    collect(
        CollectConfig(
            out=root / "logs", episodes=episodes, width=width, height=height, progress=False
        ),
        source=SyntheticSource(num_frames=frames),
    )
    convert_logs(
        [root / "logs"],
        root / "data",
        ConvertConfig(image_height=height, image_width=width),
        progress=False,
    )
    return root / "data"


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def measure(cfg, steps: int, warmup: int, *, keep: bool = False) -> dict:
    """Time ``warmup + steps`` recipe steps; report the last ``steps``.

    ``keep`` returns the recipe too (under ``"_recipe"``), not cleaned up.
    """
    recipe = ILRecipe(cfg)
    recipe.setup()
    device = recipe.device
    rows = []
    for i in range(warmup + steps):
        _sync(device)
        w0, c0 = time.perf_counter(), time.process_time()
        batch = recipe.buffer.sample()
        w1, c1 = time.perf_counter(), time.process_time()
        scalars = recipe.train_step(batch)
        _sync(device)
        w2, c2 = time.perf_counter(), time.process_time()
        if i >= warmup:
            rows.append((w1 - w0, w2 - w1, c1 - c0, c2 - c1, scalars["train/loss"]))
    frames = cfg.data.batch_size * cfg.data.snippet_length
    data_w = sum(r[0] for r in rows)
    comp_w = sum(r[1] for r in rows)
    data_c = sum(r[2] for r in rows)
    comp_c = sum(r[3] for r in rows)
    step_w = [r[0] + r[1] for r in rows]
    out = {
        "device": _device_name(device),
        "precision": str(recipe.autocast_dtype or "fp32").replace("torch.", ""),
        "batch": cfg.data.batch_size,
        "snippet_length": cfg.data.snippet_length,
        "image": f"{cfg.policy.perception.num_cameras}x{cfg.policy.perception.image_height}x"
        f"{cfg.policy.perception.image_width}",
        "params_M": round(sum(p.numel() for p in recipe.policy.parameters()) / 1e6, 2),
        "steps": steps,
        "step_wall_s_median": statistics.median(step_w),
        "samples_per_s_wall": frames * steps / (data_w + comp_w),
        "samples_per_s_cpu": frames * steps / max(data_c + comp_c, 1e-9),
        "data_share_wall": data_w / (data_w + comp_w),
        "data_share_cpu": data_c / max(data_c + comp_c, 1e-9),
        "data_wall_s": data_w / steps,
        "compute_wall_s": comp_w / steps,
        "data_cpu_s": data_c / steps,
        "compute_cpu_s": comp_c / steps,
        "cpu_over_wall": (data_c + comp_c) / (data_w + comp_w),
        "final_loss": rows[-1][4],
    }
    if device.type == "cuda":
        out["max_memory_GiB"] = torch.cuda.max_memory_allocated(device) / 2**30
    if keep:
        out["_recipe"] = recipe
    else:
        recipe.cleanup()
    return out


def measure_cached(
    overrides: list[str], recipe, data: Path, run_dir: Path, steps: int, warmup: int, draws: int
):
    """Build a BEV cache from ``recipe``'s perception, then time the planner-only run from it."""
    from bevad.data.bev_cache import build_bev_cache
    from bevad.policy import BevADPolicy

    # From the saved checkpoint, as `bevad cache-bev` does: it holds the schedule-free evaluation
    # weights, which differ from the live training weights (the cache check would refuse those).
    ckpt = recipe.save_checkpoint()
    t0 = time.perf_counter()
    build_bev_cache(
        BevADPolicy.from_pretrained(ckpt), data, draws=draws, checkpoint=str(ckpt),
        overwrite=True, progress=False,
    )  # fmt: skip
    build_s = time.perf_counter() - t0
    cached = load_train_config(
        "bevad_m",
        [*overrides, "freeze_bev=true", f"init_from={ckpt}", "data.bev_cache=default",
         f"output_dir={run_dir}"],
    )  # fmt: skip
    out = measure(cached, steps, warmup)
    out["cache_build_s"] = build_s
    out["cache_frames_per_s"] = len(recipe.buffer.dataset) * draws / build_s
    return out


def profile_steps(cfg, steps: int, top: int = 25) -> str:
    """cProfile of ``steps`` end-to-end steps (after one warm-up): the top functions by own time."""
    import cProfile
    import io
    import pstats

    recipe = ILRecipe(cfg)
    recipe.setup()
    recipe.train_step(recipe.buffer.sample())
    prof = cProfile.Profile()
    prof.enable()
    for _ in range(steps):
        recipe.train_step(recipe.buffer.sample())
    prof.disable()
    recipe.cleanup()
    buf = io.StringIO()
    pstats.Stats(prof, stream=buf).sort_stats("tottime").print_stats(top)
    return buf.getvalue()


def _device_name(device: torch.device) -> str:
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    return f"cpu ({platform.processor() or platform.machine()}, {torch.get_num_threads()} threads)"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--only", choices=("tiny", "paper"), help="run one of the two measurements")
    p.add_argument("--device", default="auto", help="auto, cpu or cuda")
    p.add_argument("--steps", type=int, default=8, help="measured tiny steps")
    p.add_argument("--tiny-batch", type=int, default=2, help="tiny snippets per step")
    p.add_argument("--tiny-snippet", type=int, default=4, help="frames per tiny snippet")
    p.add_argument("--warmup", type=int, default=2, help="unmeasured tiny steps")
    p.add_argument("--paper-steps", type=int, default=None, help="default: 1 on CPU, 5 on CUDA")
    p.add_argument("--paper-batch", type=int, default=None, help="default: 1 on CPU, 16 on CUDA")
    p.add_argument("--paper-snippet", type=int, default=2, help="frames per paper snippet")
    p.add_argument("--json", type=Path, help="also write the results here")
    p.add_argument("--cached", action="store_true", help="also time the planner-only cached run")
    p.add_argument("--draws", type=int, default=2, help="augmentation draws of the cache (2)")
    p.add_argument("--profile", type=int, default=0, help="cProfile N end-to-end tiny steps")
    p.add_argument(
        "--threads", type=int, nargs="+", default=[0],
        help="torch threads to compare side by side on the tiny run (0: torch's default)",
    )  # fmt: skip
    args = p.parse_args()
    logging.basicConfig(level=logging.WARNING)
    cuda = args.device == "cuda" or (args.device == "auto" and torch.cuda.is_available())
    device = "cuda" if cuda else "cpu"
    common = ["progress=false", "val_every=0", "logger=none", f"device={device}"]
    results = {}
    with tempfile.TemporaryDirectory(prefix="bench_train_") as tmp:
        tmp = Path(tmp)
        if args.only in (None, "tiny"):
            data = make_dataset(tmp / "tiny", 128, 256, episodes=4, frames=30)
            overrides = [
                "tiny=true", "num_threads=0", f"data.dataset={data}",
                f"data.batch_size={args.tiny_batch}", f"data.snippet_length={args.tiny_snippet}",
                "data.val_fraction=0", *common,
            ]  # fmt: skip
            cfg = load_train_config("bevad_m", [*overrides, f"output_dir={tmp / 'run_tiny'}"])
            default_threads = torch.get_num_threads()
            for threads in args.threads:
                torch.set_num_threads(threads or default_threads)
                name = "tiny" if threads == 0 else f"tiny_{threads}_threads"
                results[name] = measure(cfg, args.steps, args.warmup, keep=args.cached)
                if args.cached:
                    recipe = results[name].pop("_recipe")
                    cached = measure_cached(
                        overrides, recipe, data, tmp / f"run_{name}_cached", args.steps * 4,
                        args.warmup, args.draws,
                    )  # fmt: skip
                    recipe.cleanup()
                    cached["speedup_vs_end_to_end"] = (
                        cached["samples_per_s_wall"] / results[name]["samples_per_s_wall"]
                    )
                    results[f"{name}_cached"] = cached
                print(f"{name}:", json.dumps(results, indent=1))
                if args.profile:
                    print(profile_steps(cfg, args.profile))
            torch.set_num_threads(default_threads)
        if args.only in (None, "paper"):
            batch = args.paper_batch or (16 if cuda else 1)
            steps = args.paper_steps or (5 if cuda else 1)
            frames = max(args.paper_snippet + 2, 6)
            data = make_dataset(tmp / "paper", 448, 800, episodes=max(batch, 1), frames=frames)
            cfg = load_train_config(
                "bevad_m",
                [f"data.dataset={data}", f"output_dir={tmp / 'run_paper'}",
                 f"data.batch_size={batch}", f"data.snippet_length={args.paper_snippet}",
                 "data.val_fraction=0", *common],
            )  # fmt: skip
            # One unmeasured step on CUDA (kernel selection, allocator warm-up); none on CPU,
            # where the brief is one forward/backward.
            results["paper"] = measure(cfg, steps, 1 if cuda else 0)
            print("paper:", json.dumps(results["paper"], indent=1))
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()

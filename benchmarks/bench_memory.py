"""Training throughput: streaming BEV memory vs UniAD-style recurrent BEVs (paper supplement).

Both modes use the same tiny perception stack (``PerceptionConfig.tiny``: ResNet image backbone,
2-layer 64-wide 32 x 32 BEV encoder) plus the tiny scene tokenizer, the same loss on every
supervised frame (a stand-in for the planner loss: the mean square of the scene tokens) and one
optimizer step per batch:

* ``streaming``: ``[B, T]`` snippets, every frame supervised, the previous BEV from the memory
  (one BEV pass per trained sample);
* ``recurrent``: UniAD samples, ``[B, k + 1]`` windows whose k = 4 past BEVs are recomputed
  without gradient before the supervised last frame (``StreamingBEV.forward_window``; k + 1 BEV
  passes and k + 1 image sets per trained sample).

Two regimes: ``end-to-end`` (the whole perception stack is trained) and ``frozen`` (perception
under ``torch.no_grad``, only the tokenizer trains, like the paper's second stage with a frozen
BEV backbone). The modes alternate (A B A B ...) so that the noise of a shared machine hits both.

Run::

    OMP_NUM_THREADS=2 python benchmarks/bench_memory.py --batch 2 --snippet 5 --iters 3 --image 64x128
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import torch
from tqdm import tqdm

from bevad.modules import (
    MemoryConfig,
    PerceptionConfig,
    SceneTokenizer,
    SceneTokenizerConfig,
    SceneTokenizerModule,
    StreamingBEV,
)
from tensordict_specs import ContractConfig, observation_spec, random_tensordict


def build(mode: str, history: int, image_size: tuple[int, int], device: torch.device):
    torch.manual_seed(0)
    cfg = PerceptionConfig.tiny(image_height=image_size[0], image_width=image_size[1])
    cfg.memory = MemoryConfig(mode=mode, history=history)
    cfg.keep_image_features = False
    perception = StreamingBEV.from_config(cfg).to(device)
    tokenizer = SceneTokenizerModule(SceneTokenizer(SceneTokenizerConfig.tiny())).to(device)
    return perception, tokenizer


def snippet(batch: int, length: int, image_size: tuple[int, int], device: torch.device):
    spec = observation_spec(ContractConfig(image_height=image_size[0], image_width=image_size[1]))
    return random_tensordict(spec, (batch, length)).to(device)


def train_step(perception, tokenizer, optimizer, td, frozen: bool) -> float:
    td = td.clone(False)
    run = perception.forward_window if perception.mode == "recurrent" else perception
    if frozen:
        with torch.no_grad():
            td = run(td)
    else:
        td = run(td)
    loss = tokenizer(td)["scene", "tokens"].square().mean()
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()
    return loss.detach().item()


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--batch", type=int, default=2, help="streams per snippet (B)")
    parser.add_argument("--snippet", type=int, default=5, help="frames per streaming snippet (T)")
    parser.add_argument("--history", type=int, default=4, help="k of the recurrent mode")
    parser.add_argument("--iters", type=int, default=3, help="timed snippets per mode and regime")
    parser.add_argument("--image", default="128x256", help="image H x W")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--regimes", default="end-to-end,frozen")
    parser.add_argument("--json", default=None, help="write the results to this file")
    args = parser.parse_args(argv)
    h, w = (int(v) for v in args.image.lower().split("x"))
    device = torch.device(args.device)
    data = {
        "streaming": snippet(args.batch, args.snippet, (h, w), device),
        "recurrent": snippet(args.batch, args.history + 1, (h, w), device),
    }
    samples = {"streaming": args.batch * args.snippet, "recurrent": args.batch}
    results = {}
    for regime in args.regimes.split(","):
        frozen = regime == "frozen"
        setups = {}
        for mode in ("streaming", "recurrent"):
            perception, tokenizer = build(mode, args.history, (h, w), device)
            params = list(tokenizer.parameters()) + (
                [] if frozen else list(perception.parameters())
            )
            setups[mode] = (perception, tokenizer, torch.optim.AdamW(params, lr=1e-4))
            train_step(*setups[mode], data[mode], frozen)  # warm-up
        times = {mode: [] for mode in setups}
        for _ in tqdm(range(args.iters), desc=regime, leave=False):
            for mode, setup in setups.items():
                if device.type == "cuda":
                    torch.cuda.synchronize()
                start = time.perf_counter()
                train_step(*setup, data[mode], frozen)
                if device.type == "cuda":
                    torch.cuda.synchronize()
                times[mode].append(time.perf_counter() - start)
        rate = {mode: samples[mode] / statistics.median(t) for mode, t in times.items()}
        results[regime] = {
            "streaming_samples_per_s": rate["streaming"],
            "recurrent_samples_per_s": rate["recurrent"],
            "speedup": rate["streaming"] / rate["recurrent"],
        }
    print(f"B={args.batch} T={args.snippet} k={args.history} image={h}x{w} device={device}")
    print(f"| regime | streaming samples/s | recurrent (k={args.history}) samples/s | speed-up |")
    print("|---|---|---|---|")
    for regime, r in results.items():
        print(
            f"| {regime} | {r['streaming_samples_per_s']:.2f} | {r['recurrent_samples_per_s']:.2f} "
            f"| {r['speedup']:.2f}x |"
        )
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"args": vars(args), "results": results}, f, indent=2)
    return results


if __name__ == "__main__":
    main()

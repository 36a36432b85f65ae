"""Probe a frozen BEV for lane geometry: decode the road and the lane centrelines from cached BEV
features, on training frames and on frames of held-out maps.

Issue 13 asks whether a BEV supervised by boxes (and the planning loss) alone carries the lane
geometry the planner needs. This answers it with probes on the features of a BEV cache
(``bevad cache-bev``, draw 0): for every frame the map's drivable area and its driving-lane
centrelines (a 1 m wide band; :class:`bevad.world.bev_raster.MapRaster`) are cut out in the ego
frame over the BEV grid's extent, at
``--scale`` times the grid's resolution, and three probes are fitted on the training frames:

* ``prior``: a learned logit per pixel and no features (what the road's usual place ahead of the
  ego alone explains);
* ``linear``: one 1x1 convolution of the features, bilinearly upsampled, plus the prior;
* ``conv``: two 3x3 convolutions on the grid, then as ``linear``.

Each is scored by IoU (probability > 0.5) on the held-out dataset's frames, over the whole grid
and over the band the planner reads (0-32 m ahead, within 8 m left or right), and by the error
of the lane centre the planner has to follow: in the raster row 10 m (and 20 m) ahead, the
centreline pixel nearest the ego's straight line (within 3 m left or right) against the most
likely centreline pixel of the probe in that window (``lane_y_err_10m``, metres; the prior's
is the error of assuming the lane runs straight ahead, as ``replay_lateral.py``'s "straight")::

    bevad cache-bev --checkpoint CKPT --dataset runs/ho12/data --draws 1 --name NAME
    python benchmarks/probe_bev_lanes.py --train runs/p24/data --test runs/ho12/data --cache NAME

Both caches must come from the same perception. Prints one JSON object: per probe and
target, IoU on the training and the held-out frames, and the fraction of positive pixels.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from bevad.data.bev_cache import BEVCache, resolve_cache_path
from bevad.data.dataset import BevADDataset
from bevad.modules.bev_encoder import BEVGrid
from bevad.world.bev_raster import LAYERS, MapRaster
from bevad.world.maps import make_map
from tensordict_specs import keys as K

TARGETS = LAYERS


def rasterise(dataset: BevADDataset, grid: BEVGrid, scale: int) -> torch.Tensor:
    """``[N, 2, H*scale, W*scale]`` targets of every frame of ``dataset``."""
    ego2world = dataset.frames.get(K.OBS_EGO2WORLD).numpy()
    out = np.zeros((len(ego2world), 2, grid.height * scale, grid.width * scale), bool)
    rasters: dict[str, MapRaster] = {}
    for ep in dataset.episodes:
        if ep.map_id not in rasters:
            rasters[ep.map_id] = MapRaster(make_map(ep.map_id))
        for row in range(ep.start, ep.start + ep.length):
            out[row] = rasters[ep.map_id].view(ego2world[row], grid, scale)
    return torch.from_numpy(out)


class Probe(nn.Module):
    def __init__(self, kind: str, channels: int, size: tuple[int, int], scale: int):
        super().__init__()
        self.kind, self.scale = kind, scale
        self.prior = nn.Parameter(torch.zeros(len(TARGETS), *size))
        if kind == "conv":
            self.body = nn.Sequential(
                nn.Conv2d(channels, channels, 3, padding=1), nn.ReLU(),
                nn.Conv2d(channels, channels, 3, padding=1), nn.ReLU(),
            )  # fmt: skip
        if kind != "prior":
            self.head = nn.Conv2d(channels, len(TARGETS), 1)

    def forward(self, feats: torch.Tensor) -> torch.Tensor:
        if self.kind == "prior":
            return self.prior.expand(feats.shape[0], -1, -1, -1)
        x = self.head(self.body(feats) if self.kind == "conv" else feats)
        if self.scale > 1:  # after the 1x1 head: both are linear per pixel, so they commute
            x = F.interpolate(x, scale_factor=self.scale, mode="bilinear", align_corners=False)
        return x + self.prior


def _iou(probe: Probe, feats, targets, region: torch.Tensor, batch: int = 256) -> list[float]:
    inter = torch.zeros(len(TARGETS))
    union = torch.zeros(len(TARGETS))
    with torch.no_grad():
        for i in range(0, len(feats), batch):
            pred = probe(feats[i : i + batch].float()) > 0
            tgt = targets[i : i + batch]
            inter += (pred & tgt & region).sum((0, 2, 3)).float()
            union += ((pred | tgt) & region).sum((0, 2, 3)).float()
    return (inter / union.clamp_min(1)).tolist()


def _lane_y_error(probe, feats, targets, y: torch.Tensor, row: int, batch: int = 256) -> float:
    """Mean |y| error (m) of the probe's centreline in raster ``row`` against the target's nearest
    centreline to y = 0, over the frames that have one within 3 m."""
    window = y.abs() <= 3.0
    errors = []
    with torch.no_grad():
        for i in range(0, len(feats), batch):
            tgt = targets[i : i + batch, 1, row][:, window]  # [B, w] bool
            has = tgt.any(-1)
            if not has.any():
                continue
            yw = y[window]
            target_y = torch.where(tgt, yw.abs(), torch.inf).argmin(-1)
            logits = probe(feats[i : i + batch].float())[:, 1, row][:, window]
            pred_y = logits.argmax(-1)
            errors.append((yw[pred_y] - yw[target_y]).abs()[has])
    return float(torch.cat(errors).mean()) if errors else float("nan")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--train", required=True, help="dataset whose frames fit the probes")
    p.add_argument("--test", required=True, help="dataset of held-out frames (other maps)")
    p.add_argument("--cache", required=True, help="BEV cache name (in both datasets)")
    p.add_argument("--scale", type=int, default=2, help="target pixels per BEV cell side")
    p.add_argument("--steps", type=int, default=1500, help="optimiser steps per probe")
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--probes", default="prior,linear,conv")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    torch.manual_seed(args.seed)

    data, feats, targets = {}, {}, {}
    for split, root in (("train", args.train), ("test", args.test)):
        ds = BevADDataset(root)
        cache = BEVCache(resolve_cache_path(root, args.cache))
        cache.check(dataset=ds)
        data[split] = (ds, cache)
    sha = {s: c.info["perception_sha256"] for s, (_, c) in data.items()}
    if len(set(sha.values())) != 1:
        raise SystemExit(f"the two caches come from different perceptions: {sha}")
    bev = data["train"][1].info["perception_config"]["bev"]
    grid = BEVGrid(
        bev["bev_height"], bev["bev_width"], tuple(bev["x_range"]), tuple(bev["y_range"])
    )
    t0 = time.perf_counter()
    for split, (ds, cache) in data.items():
        feats[split] = cache.draws.get(K.BEV_FEATURES)[0].as_subclass(torch.Tensor).clone()
        targets[split] = rasterise(ds, grid, args.scale)
    raster_s = time.perf_counter() - t0
    h, w = targets["train"].shape[-2:]
    # sanity: the ego stands on the road in (almost) every logged frame
    centre = targets["train"][:, 0, h // 2 - 1 : h // 2 + 1, w // 2 - 1 : w // 2 + 1].float().mean()
    dx, dy = grid.cell_size[0] / args.scale, grid.cell_size[1] / args.scale
    x = grid.x_range[1] - (torch.arange(h) + 0.5) * dx
    y = grid.y_range[1] - (torch.arange(w) + 0.5) * dy
    ahead = ((x >= 0) & (x <= 32))[:, None] & (y.abs() <= 8)[None, :]
    regions = {"grid": torch.ones(h, w, dtype=torch.bool), "ahead": ahead}
    n_fit = len(feats["train"])
    fit_rows = torch.randperm(n_fit)[: min(n_fit, 2000)]  # training frames the IoU is read on
    result = {
        "train_frames": n_fit, "test_frames": len(feats["test"]), "scale": args.scale,
        "pixel_m": [dx, dy], "ego_on_road": float(centre), "raster_s": raster_s,
        "positive_fraction": {
            s: dict(zip(TARGETS, targets[s].float().mean((0, 2, 3)).tolist(), strict=True))
            for s in targets
        },
        "probes": {},
    }  # fmt: skip
    channels = feats["train"].shape[1]
    for kind in args.probes.split(","):
        probe = Probe(kind, channels, (h, w), args.scale)
        opt = torch.optim.Adam(probe.parameters(), lr=3e-3 if kind == "conv" else 1e-2)
        pos = targets["train"].float().mean((0, 2, 3)).clamp(1e-3, 1 - 1e-3)
        weight = ((1 - pos) / pos).sqrt()[None, :, None, None]  # balance the thin centrelines
        t0 = time.perf_counter()
        for _ in range(args.steps):
            rows = torch.randint(0, n_fit, (args.batch_size,))
            logits = probe(feats["train"][rows].float())
            loss = F.binary_cross_entropy_with_logits(
                logits, targets["train"][rows].float(), pos_weight=weight
            )
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        entry = {"fit_s": time.perf_counter() - t0, "loss": loss.item()}
        for name, region in regions.items():
            tr = _iou(probe, feats["train"][fit_rows], targets["train"][fit_rows], region)
            te = _iou(probe, feats["test"], targets["test"], region)
            for t, a, b in zip(TARGETS, tr, te, strict=True):
                entry[f"{t}_iou_{name}"] = {"train": round(a, 4), "test": round(b, 4)}
        for metres in (10, 20):
            row = int((x - metres).abs().argmin())
            tr = _lane_y_error(probe, feats["train"][fit_rows], targets["train"][fit_rows], y, row)
            te = _lane_y_error(probe, feats["test"], targets["test"], y, row)
            entry[f"lane_y_err_{metres}m"] = {"train": round(tr, 3), "test": round(te, 3)}
        result["probes"][kind] = entry
        print(json.dumps({kind: entry}), flush=True)
    print(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

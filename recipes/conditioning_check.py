"""Does the planner learn to follow its conditioning? A planner-only check on synthetic scenes.

The plan is a known function of the conditioning alone: drive at the ego speed ``v`` (distance
``v t``) along a path that bends left, right or not at all with the command. The scene tokens are
noise. A planner that reads its conditioning fits this quickly; one that plans the mean does not.
It isolates the planning head (no images, no BEV) so it runs in a minute on a CPU::

    python -m recipes.conditioning_check [steps=300] [seeds=0,1] [lr=2e-4] [kind=point]

and prints, per ``head.zero_init`` (the paper's adaLN-Zero vs the reference's init), the
held-out mean absolute error of the distance at 3 s and of the lateral offset at 20 m, and the correlation of the
planned 3 s distance with the ego speed (``docs/study.md``, section 3).
"""

from __future__ import annotations

import sys

import torch
from tensordict import TensorDict

from bevad.policy import make_policy
from bevad.train import build_optimizer, optimizer_mode
from tensordict_specs import keys as K

__all__ = ["synthetic_batch", "run"]

#: lateral curvature (1/m) per CARLA command index (left, right, straight, lane follow, ...)
CURVATURE = (0.02, -0.02, 0.0, 0.0, 0.01, -0.01)


def synthetic_batch(batch: int, generator: torch.Generator, n_tok: int = 9, d: int = 128):
    """Noise tokens; targets ``distance = v t`` and ``y = k(command) x^2 / 2`` (1 m spacing)."""
    v = torch.rand(batch, 1, generator=generator) * 10.0
    cmd = torch.randint(0, 6, (batch,), generator=generator)
    k = torch.tensor(CURVATURE)[cmd]
    s = torch.arange(1.0, 31.0)
    # a circle of curvature k, sampled every metre of arc
    ang = s[None] * k[:, None]
    safe = torch.where(k.abs() > 0, k, torch.ones_like(k))[:, None]
    x = torch.where(k[:, None].abs() > 0, ang.sin() / safe, s[None].expand(batch, -1))
    y = torch.where(k[:, None].abs() > 0, (1 - ang.cos()) / safe, torch.zeros(batch, 30))
    t = torch.arange(1, 16) * 0.2
    return TensorDict(
        {
            K.SCENE_TOKENS: torch.randn(batch, n_tok, d, generator=generator),
            K.SCENE_MASK: torch.zeros(batch, n_tok, dtype=torch.bool),
            K.SCENE_POSITIONS: torch.zeros(batch, n_tok, d),
            K.OBS_COMMAND: torch.eye(6, dtype=torch.bool)[cmd],
            K.OBS_EGO_SPEED: v,
            K.TARGET_PATH: torch.stack([x, y], -1),
            K.TARGET_DISTANCE: v * t[None],
        },
        [batch],
    )


def run(zero_init: bool, steps: int = 300, seed: int = 0, lr: float = 2e-4, kind: str = "point"):
    """Train a planner-only tiny policy; returns held-out metrics."""
    torch.manual_seed(seed)
    policy = make_policy(
        "tiny",
        [
            "perception=null",
            "tokenizer=null",
            "detection.enabled=false",
            f"planner.kind={kind}",
            "head.bev_attention=false",
            f"head.zero_init={str(zero_init).lower()}",
        ],
    ).train()
    loss_fn = policy.loss_module()
    opt = build_optimizer(policy, lr=lr, weight_decay=0.01)
    gen = torch.Generator().manual_seed(1000 + seed)
    for _ in range(steps):
        losses = loss_fn(policy(synthetic_batch(16, gen)))
        loss = loss_fn.total(losses)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), 35.0)
        opt.step()
    policy.eval()
    test = synthetic_batch(256, torch.Generator().manual_seed(99))
    with torch.no_grad(), optimizer_mode(opt, "eval"):
        out = policy(test.clone())
    d_plan, d_true = out[K.PLAN_DISTANCE][:, -1], test[K.TARGET_DISTANCE][:, -1]
    y_plan, y_true = out[K.PLAN_PATH][:, 19, 1], test[K.TARGET_PATH][:, 19, 1]
    corr = torch.corrcoef(torch.stack([d_plan, test[K.OBS_EGO_SPEED][:, 0]]))[0, 1]
    return {
        "l1_distance_3s": float((d_plan - d_true).abs().mean()),
        "l1_lateral_20m": float((y_plan - y_true).abs().mean()),
        "corr_distance_speed": float(corr),
        "final_train_loss": float(loss.detach()),
    }


def main(argv: list[str] | None = None) -> int:
    args = dict(a.split("=", 1) for a in (sys.argv[1:] if argv is None else argv))
    steps, lr = int(args.get("steps", 300)), float(args.get("lr", 2e-4))
    seeds = [int(s) for s in args.get("seeds", "0").split(",")]
    kind = args.get("kind", "point")
    print(
        "| head.zero_init | seed | L1 distance @3 s (m) | L1 lateral @20 m (m) | corr(d3s, v) | train loss |"
    )
    print("|---|---|---|---|---|---|")
    for seed in seeds:
        for zero_init in (True, False):
            r = run(zero_init, steps, seed, lr, kind)
            print(
                f"| {zero_init} | {seed} | {r['l1_distance_3s']:.2f} | {r['l1_lateral_20m']:.2f} "
                f"| {r['corr_distance_speed']:.2f} | {r['final_train_loss']:.2f} |"
            )
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

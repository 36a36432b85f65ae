"""Which loss term drives which stage: per-term gradient norms of a policy on one batch.

The training loss is a sum of named terms (planning x100 on normalised targets, detection x1,
the deformable layer's metric aux path x1). Their *values* say little about who trains the shared
perception: what matters is each term's gradient on each stage. This backpropagates every term
alone on the same forward pass and reports the L2 norm of its gradient per stage (``perception``,
``detection``, ``tokenizer``, ``planner``) and over all parameters (what ``clip_grad_norm_``
sees)::

    python -m recipes.loss_balance recipes/configs/bevad_m.yaml tiny=true data.dataset=DIR \\
        [init_from=RUN] [batches=4]

(``docs/study.md`` lists what it measured.)
"""

from __future__ import annotations

import sys
from collections import defaultdict

import torch

__all__ = ["grad_norms_by_term"]


def grad_norms_by_term(policy, loss_module, batch) -> dict[str, dict[str, float]]:
    """``{term: {stage: grad L2 norm, ..., "all": norm}, "value": loss value}`` on ``batch``.

    Every ``loss_*`` term is backpropagated alone through one shared forward (retain_graph);
    parameters without a gradient from a term count as 0.
    """
    params = {name: p for name, p in policy.named_parameters() if p.requires_grad}
    stage_of = {name: name.split(".")[1] if name.startswith("module.") else name for name in params}
    out = policy(batch)
    losses = loss_module(out)
    terms = [k for k in losses.keys() if str(k).startswith("loss_")]
    result: dict[str, dict[str, float]] = {}
    for i, term in enumerate(terms):
        grads = torch.autograd.grad(
            losses[term],
            list(params.values()),
            retain_graph=i < len(terms) - 1,
            allow_unused=True,
        )
        sq: dict[str, float] = defaultdict(float)
        for name, g in zip(params, grads, strict=True):
            if g is not None:
                sq[stage_of[name]] += float(g.pow(2).sum())
        row = {stage: v**0.5 for stage, v in sorted(sq.items())}
        row["all"] = sum(sq.values()) ** 0.5
        row["value"] = float(losses[term].detach())
        result[str(term)] = row
    return result


def main(argv: list[str] | None = None) -> int:
    from recipes.config import load_train_config
    from recipes.train_il import ILRecipe

    argv = list(sys.argv[1:] if argv is None else argv)
    batches = 4
    for a in list(argv):
        if a.startswith("batches="):
            batches = int(a.split("=", 1)[1])
            argv.remove(a)
    path = argv[0] if argv and "=" not in argv[0] else None
    cfg = load_train_config(path, [a for a in argv if a is not path] + ["val_every=0"])
    recipe = ILRecipe(cfg)
    recipe._setup_data()
    recipe._setup_policy()
    recipe._setup_loss()
    sums: dict[str, dict[str, float]] = defaultdict(lambda: defaultdict(float))
    for _ in range(batches):
        rows = grad_norms_by_term(recipe.policy, recipe.loss_module, recipe.buffer.sample())
        for term, row in rows.items():
            for k, v in row.items():
                sums[term][k] += v / batches
    stages = sorted({k for row in sums.values() for k in row} - {"all", "value"})
    cols = ["value", *stages, "all"]
    print("| term | " + " | ".join(cols) + " |")
    print("|---|" + "---|" * len(cols))
    for term, row in sums.items():
        print(f"| {term} | " + " | ".join(f"{row.get(c, 0.0):.3g}" for c in cols) + " |")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

"""Per-term gradient norms: each term reaches exactly the stages its graph touches."""

import pytest
import torch

from bevad.policy import make_policy
from recipes.loss_balance import grad_norms_by_term
from tests.test_policy import SMALL, _frames


@pytest.mark.slow
def test_each_term_reaches_the_stages_of_its_graph():
    torch.manual_seed(0)
    policy = make_policy("tiny", SMALL).train()
    loss_fn = policy.loss_module()
    # adaLN-Zero: at init every planning block is the identity (zero gates and modulation), so
    # no planning gradient reaches the scene tokens; a few steps open the chain
    rows = grad_norms_by_term(policy, loss_fn, _frames((2, 2)))
    assert rows["loss_path"]["planner"] > 0 and rows["loss_path"]["perception"] == 0.0
    opt = torch.optim.Adam(policy.parameters(), lr=1e-3)
    for step in range(3):
        opt.zero_grad()
        loss_fn.total(loss_fn(policy(_frames((2, 2), seed=1 + step)))).backward()
        opt.step()
    rows = grad_norms_by_term(policy, loss_fn, _frames((2, 2)))
    assert {"loss_path", "loss_speed", "loss_path_aux", "loss_det_cls"} <= set(rows)
    # planning terms train the planner and, through the BEV, the perception stack
    for term in ("loss_path", "loss_speed"):
        assert rows[term]["planner"] > 0 and rows[term]["perception"] > 0
        assert rows[term].get("detection", 0.0) == 0.0
    # detection terms never touch the planner
    assert rows["loss_det_cls"]["detection"] > 0 and rows["loss_det_cls"]["perception"] > 0
    assert rows["loss_det_cls"].get("planner", 0.0) == 0.0
    # the aux path decodes a *detached* query: it trains only its own decoder in the planner
    aux = rows["loss_path_aux"]
    assert aux["planner"] > 0 and aux.get("perception", 0.0) == 0.0
    assert aux.get("tokenizer", 0.0) == 0.0
    # "all" is the norm over every stage, what clip_grad_norm_ sees
    for row in rows.values():
        parts = [v for k, v in row.items() if k not in ("all", "value")]
        assert abs(row["all"] - sum(v * v for v in parts) ** 0.5) < 1e-4 * max(row["all"], 1.0)

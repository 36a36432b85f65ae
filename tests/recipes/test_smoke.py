"""The fast tier's end-to-end smoke test: one tiny pass of the demo's open-loop path.

A world episode -> MCAP log -> dataset -> two training steps -> checkpoint -> BevAD planner ->
PDMS, through the same APIs as ``bevad convert / train / score``, small enough (about 3 s of
CPU) for the default ``pytest`` run. The full demo (expert collection, closed loop, report) is
``tests/test_demo.py``, in the slow tier.
"""

import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from conftest import MICRO


def test_a_world_log_trains_a_tiny_policy_whose_checkpoint_scores_open_loop(tmp_path):
    from bevad.data.convert import convert_logs
    from bevad.data.frames import ConvertConfig
    from bevad.logs.writer import write_episode
    from bevad.navsim_planner import load_checkpoint_planner
    from bevad.navsim_scenes import scenes_from_log
    from bevad.world.testing import world_episode
    from navsim_adapter.baselines import HumanPlanner
    from navsim_adapter.pdms import score_batch
    from recipes.config import load_train_config
    from recipes.train_il import recipe_main

    # 6.6 s on a built-in map: enough logged future for one scoring scene
    info, frames, road_map = world_episode("town02", num_frames=66, image_size=(64, 32))
    log = write_episode(tmp_path / "logs" / "ep.mcap", info, frames, road_map.to_dict())
    report = convert_logs(
        [log], tmp_path / "data", ConvertConfig(image_height=32, image_width=64), progress=False
    )
    assert (len(report.converted), report.frames) == (1, 66)

    data = [f"data.dataset={tmp_path / 'data'}", f"output_dir={tmp_path / 'train'}"]
    last = recipe_main(
        load_train_config(None, [*MICRO, *data, "steps=2", "val_every=0", "save_every=2"])
    )
    assert math.isfinite(last["train/loss"])

    planner = load_checkpoint_planner(tmp_path / "train")
    scenes = scenes_from_log(log, cameras=True)
    assert len(scenes) == 1
    plans = planner.plan_batch(scenes)
    assert plans[0].shape == (8, 3) and np.isfinite(plans[0]).all()
    assert 0.0 <= score_batch(scenes, plans)[0]["score"] <= 1.0
    # the logged drive itself scores well, so the scenes and the scorer are sound
    assert score_batch(scenes, HumanPlanner().plan_batch(scenes))[0]["score"] > 0.8

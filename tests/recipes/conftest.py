"""A small converted dataset (synthetic episodes through the real logs and converter) and a
policy small enough that a training step takes well under a second on a CPU."""

import pytest

#: Overrides shrinking the tiny preset further for tests (32x64 images, 16x16 BEV, 4x4 tokens).
MICRO = [
    "tiny=true",
    "policy.perception.image_height=32",
    "policy.perception.image_width=64",
    "policy.perception.bev.bev_height=16",
    "policy.perception.bev.bev_width=16",
    "policy.perception.bev.num_layers=1",
    "policy.scene.bev_height=16",
    "policy.scene.bev_width=16",
    "policy.tokenizer.bev_height=16",
    "policy.tokenizer.bev_width=16",
    "policy.tokenizer.ahead=8",
    "policy.tokenizer.behind=6",
    "policy.tokenizer.side=6",
    "policy.head.num_layers=1",
    "policy.detection.num_queries=8",
    "policy.detection.num_layers=1",
    "policy.planner.num_inference_steps=2",
    "data.batch_size=2",
    "data.snippet_length=3",
    "progress=false",
]


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    from bevad.data.convert import convert_logs
    from bevad.data.frames import ConvertConfig
    from bevad.world.collect import CollectConfig, collect
    from bevad.world.testing import SyntheticSource

    root = tmp_path_factory.mktemp("recipe_data")
    collect(
        CollectConfig(out=root / "logs", episodes=6, width=64, height=32, progress=False),
        source=SyntheticSource(num_frames=40),
    )
    convert_logs(
        [root / "logs"],
        root / "data",
        ConvertConfig(image_height=32, image_width=64),
        progress=False,
    )
    return root / "data"

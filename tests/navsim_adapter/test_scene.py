import numpy as np
import pytest

from navsim_adapter.scene import SceneError
from navsim_adapter.testing import agent, straight_scene


def test_valid_scene_and_first_seen_quantities():
    s = straight_scene(5.0, [agent("car", x=10.0, vx=2.0, first_step=3)]).validate()
    obs = s.observation
    assert obs.first_index().tolist() == [3]
    np.testing.assert_allclose(obs.first_speed(), [2.0])
    assert s.get_future_trajectory().shape == (8, 3)
    assert s.get_agent_input().current_velocity.tolist() == [5.0, 0.0]


@pytest.mark.parametrize(
    ("field", "value", "match"),
    [
        ("human_future", np.zeros((7, 3)), r"human_future has shape \(7, 3\), expected \(8, 3\)"),
        ("command", np.zeros(6), r"command has shape"),
        ("centerline", np.zeros((1, 2)), "centerline"),
    ],
)
def test_bad_fields_are_named(field, value, match):
    s = straight_scene()
    setattr(s, field, value)
    with pytest.raises(SceneError, match=match):
        s.validate()


def test_unknown_class_and_short_observation():
    s = straight_scene(agents=[agent("car", x=5.0)])
    s.observation.types[0] = "tank"
    with pytest.raises(SceneError, match="unknown classes"):
        s.validate()
    s = straight_scene()
    s.observation = s.observation.truncated(20)
    with pytest.raises(SceneError, match="20 steps, expected >= 41"):
        s.validate()

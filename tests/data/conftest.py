import pytest

from bevad.data.convert import convert_logs
from bevad.data.frames import ConvertConfig
from tests.data import factory

CFG = ConvertConfig(image_height=8, image_width=16)
#: episode lengths of the shared small dataset (scenarios alternate a/b)
LENGTHS = (30, 25, 40, 12, 33, 28)


@pytest.fixture(scope="session")
def small_dataset(tmp_path_factory):
    """A converted dataset of 6 hand-made episodes (2 cameras, 8x16 images)."""
    d = tmp_path_factory.mktemp("small_dataset")
    logs = [
        factory.write_fake_log(d / f"ep{i}.log", n, seed=i, scenario="ab"[i % 2])
        for i, n in enumerate(LENGTHS)
    ]
    report = convert_logs(
        [str(p) for p in logs], d / "ds", CFG, read=factory.read_fake_log, progress=False
    )
    assert report.ok
    return d / "ds"

import json

import pytest
import torch
from tensordict import TensorDict

from bevad.data.convert import convert_logs
from bevad.data.dataset import AlreadyConvertedError, BevADDataset, DatasetError
from bevad.data.frames import ConvertConfig, episode_to_tensordict
from tensordict_specs import keys as K
from tests.data import factory

CFG = ConvertConfig(image_height=8, image_width=16)


def _convert(paths, out, **kw):
    return convert_logs(
        [str(p) for p in paths], out, CFG, read=factory.read_fake_log, progress=False, **kw
    )


def test_append_grows_in_place_and_refuses_twice(tmp_path):
    logs = [factory.write_fake_log(tmp_path / f"ep{i}.log", 10 + i, seed=i) for i in range(3)]
    out = tmp_path / "ds"
    r1 = _convert(logs[:2], out)
    assert r1.ok and [e.episode for e in r1.converted] == [0, 1]
    first_images = BevADDataset(out).frames[K.OBS_IMAGES][:10].clone()
    r2 = _convert(logs[1:], out)  # ep1 again (refused) and ep2 (appended)
    assert [p for p, _ in r2.refused] == [str(logs[1])]
    assert "already converted as episode 1" in r2.refused[0][1]
    assert [e.episode for e in r2.converted] == [2]
    ds = BevADDataset(out)
    assert len(ds) == 10 + 11 + 12
    frames = TensorDict.load_memmap(out / "frames")  # the plain tensordict API reads it
    assert frames.batch_size == (33,)
    assert frames[K.EPISODE].tolist() == [0] * 10 + [1] * 11 + [2] * 12
    assert torch.equal(frames[K.OBS_IMAGES][:10], first_images)
    info, fr = factory.read_fake_log(logs[2])
    expected = episode_to_tensordict(info, fr, CFG)
    assert torch.equal(ds.episode(2)[K.OBS_IMAGES], expected[K.OBS_IMAGES])
    assert torch.equal(ds.episode(2)[K.TARGET_PATH], expected[K.TARGET_PATH])
    manifest = json.loads((out / "manifest.json").read_text())
    assert [e["sha256"] for e in manifest["episodes"]] == [e.sha256 for e in ds.episodes]
    assert manifest["config"]["image_width"] == 16 and manifest["software_version"]
    validate_spec = ds.spec()
    from tensordict_specs import validate

    validate(ds.frames[:5], validate_spec)


def test_duplicate_in_one_call_and_corrupt_log_are_skipped(tmp_path):
    good = factory.write_fake_log(tmp_path / "good.log", 8)
    copy = tmp_path / "copy.log"
    copy.write_bytes(good.read_bytes())
    bad = tmp_path / "bad.log"
    bad.write_bytes(b"this is not a log")
    other = factory.write_fake_log(tmp_path / "other.log", 9, seed=1)
    report = _convert([good, bad, copy, other], tmp_path / "ds")
    assert [e.source for e in report.converted] == [str(good), str(other)]
    assert report.failed[0][0] == str(bad) and "UnpicklingError" in report.failed[0][1]
    assert report.refused == [(str(copy), f"same content as {good} in this call")]
    assert not report.ok and "failed  " in report.summary()
    assert len(BevADDataset(tmp_path / "ds")) == 17


def test_direct_append_refusal_and_config_mismatch(tmp_path):
    info, frames = factory.episode(6)
    rows = episode_to_tensordict(info, frames, CFG)
    ds = BevADDataset.create(tmp_path / "ds", CFG)
    ds.append(rows, info, source="a", sha256="ab" * 32)
    with pytest.raises(AlreadyConvertedError, match="already converted .* as episode 0"):
        ds.append(rows, info, source="b", sha256="ab" * 32)
    with pytest.raises(DatasetError, match="image_width: dataset 16 vs requested 32"):
        BevADDataset.create(
            tmp_path / "ds", ConvertConfig(image_height=8, image_width=32), exist_ok=True
        )
    with pytest.raises(DatasetError, match="not a bevad dataset"):
        BevADDataset(tmp_path / "nothing")


def test_interrupted_append_is_truncated(tmp_path):
    info, frames = factory.episode(6)
    rows = episode_to_tensordict(info, frames, CFG)
    ds = BevADDataset.create(tmp_path / "ds", CFG)
    ds.append(rows, info, source="a", sha256="a" * 64)
    # Simulate a crash after the frames grew but before the manifest was written.
    from bevad.data.dataset import _grow_memmap

    _grow_memmap(
        tmp_path / "ds" / "frames", TensorDict.load_memmap(tmp_path / "ds" / "frames"), rows
    )
    ds = BevADDataset(tmp_path / "ds")
    assert len(ds) == 6 and ds.frames.batch_size == (6,)
    ds.append(rows, info, source="b", sha256="b" * 64)
    assert TensorDict.load_memmap(tmp_path / "ds" / "frames").batch_size == (12,)
    assert ds.frames[K.EPISODE].tolist() == [0] * 6 + [1] * 6


@pytest.mark.slow
def test_process_pool_matches_serial(tmp_path, monkeypatch):
    # spawned workers import the fake reader from tests/: put the checkout on their path
    import pathlib

    monkeypatch.syspath_prepend(str(pathlib.Path(__file__).resolve().parents[2]))
    logs = [factory.write_fake_log(tmp_path / f"ep{i}.log", 8, seed=i) for i in range(3)]
    bad = tmp_path / "bad.log"
    bad.write_bytes(b"garbage")
    assert _convert(logs, tmp_path / "a").ok
    pooled = _convert([*logs, bad], tmp_path / "b", workers=2, start_method="spawn")
    assert len(pooled.converted) == 3 and len(pooled.failed) == 1
    a, b = BevADDataset(tmp_path / "a"), BevADDataset(tmp_path / "b")
    order = {e.sha256: e.episode for e in b.episodes}
    for e in a.episodes:
        assert torch.equal(
            a.episode(e.episode)[K.OBS_IMAGES], b.episode(order[e.sha256])[K.OBS_IMAGES]
        )
    assert not (tmp_path / "b" / ".staging").exists()

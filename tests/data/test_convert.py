"""``bevad convert`` end to end over real MCAP logs written by bevad.logs."""

import numpy as np
import pytest
import torch

from bevad.cli import main
from bevad.data.dataset import BevADDataset
from bevad.logs.writer import write_episode
from bevad.world.testing import synthetic_episode
from tensordict_specs import keys as K
from tensordict_specs import validate


@pytest.fixture(scope="module")
def mcap_logs(tmp_path_factory):
    d = tmp_path_factory.mktemp("logs")
    paths = []
    for seed in (0, 1):
        info, frames = synthetic_episode(num_frames=12, width=64, height=32, seed=seed)
        paths.append(write_episode(d / f"ep{seed}.mcap", info, frames, {}))
    return d, paths


def test_cli_converts_appends_refuses_and_skips_corrupt(mcap_logs, tmp_path, capsys):
    d, (a, b) = mcap_logs
    out = tmp_path / "ds"
    assert (
        main(["convert", str(a), "--out", str(out), "--height", "16", "--width", "32", "--quiet"])
        == 0
    )
    bad = tmp_path / "broken.mcap"
    bad.write_bytes(a.read_bytes()[: a.stat().st_size // 2])  # truncated log
    code = main(
        [
            "convert",
            str(a),
            str(bad),
            str(b),
            "--out",
            str(out),
            "--height",
            "16",
            "--width",
            "32",
            "--quiet",
        ]
    )
    err = capsys.readouterr().err
    assert code == 1
    assert f"refused {a}: already converted as episode 0" in err
    assert f"failed  {bad}: LogTruncatedError" in err
    ds = BevADDataset(out)
    assert [e.source for e in ds.episodes] == [str(a), str(b)]
    assert (
        ds.episodes[0].scenario == "SyntheticStraight" and ds.episodes[0].parameters["gap"] == 18.0
    )
    frames = ds.frames
    validate(frames, ds.spec())
    assert frames[K.OBS_IMAGES].shape == (24, 6, 3, 16, 32)
    # 64x32 -> 32x16 halves fx, fy; OpenCV pixel centres: cx = (31.5 + 0.5) / 2 - 0.5 = 15.5
    from bevad.logs.reader import LogReader

    cam0 = LogReader(a).cameras[0]
    half = cam0.intrinsics * [[0.5], [0.5], [1]]
    half[:2, 2] = (cam0.intrinsics[:2, 2] + 0.5) * 0.5 - 0.5
    np.testing.assert_allclose(frames[K.OBS_INTRINSICS][0, 0].numpy(), half, rtol=1e-6)
    assert half[0, 2] == 15.5 and half[1, 2] == 7.5
    # synthetic ego drives straight at 5 m/s: the first trajectory pose is 1 m ahead
    torch.testing.assert_close(
        frames[K.TARGET_TRAJECTORY][0, 0], torch.tensor([1.0, 0.0, 0.0]), atol=1e-4, rtol=0
    )
    assert frames[K.TARGET_BOX_MASK][0].any()


def test_cli_config_mismatch_is_a_clear_error(mcap_logs, tmp_path, capsys):
    _, (a, _) = mcap_logs
    out = tmp_path / "ds"
    assert (
        main(["convert", str(a), "--out", str(out), "--height", "16", "--width", "32", "--quiet"])
        == 0
    )
    assert main(["convert", str(a), "--out", str(out), "--quiet"]) == 2
    assert "image_height: dataset 16 vs requested 128" in capsys.readouterr().err
    assert main(["convert", str(tmp_path / "nope.mcap"), "--out", str(out)]) == 2


def test_mcap_image_mode_samples_equal_decoded_mode(mcap_logs, tmp_path):
    from bevad.data import make_replay_buffer

    _, (a, b) = mcap_logs
    for mode in ("decoded", "mcap"):
        args = [
            "convert",
            str(a),
            str(b),
            "--out",
            str(tmp_path / mode),
            "--height",
            "16",
            "--width",
            "32",
        ]
        assert main([*args, "--images", mode, "--quiet"]) == 0
    lazy_ds = BevADDataset(tmp_path / "mcap")
    assert lazy_ds.frames.get(K.OBS_IMAGES, None) is None  # only a few KB per frame on disk
    dense = make_replay_buffer(tmp_path / "decoded", batch_size=3, snippet_length=4, seed=5)
    lazy = make_replay_buffer(tmp_path / "mcap", batch_size=3, snippet_length=4, seed=5)
    for _ in range(2):
        x, y = dense.sample(), lazy.sample()
        validate(y, lazy.spec())
        assert torch.equal(x[K.FRAME], y[K.FRAME]) and torch.equal(x[K.EPISODE], y[K.EPISODE])
        assert torch.equal(x[K.OBS_IMAGES], y[K.OBS_IMAGES])
        assert torch.equal(x[K.TARGET_PATH], y[K.TARGET_PATH])


def test_cli_out_that_is_a_file_is_refused_untouched(mcap_logs, tmp_path, capsys):
    _, (a, _) = mcap_logs
    target = tmp_path / "notes.txt"
    target.write_text("keep me")
    for out in (target, target / "data"):
        assert main(["convert", str(a), "--out", str(out), "--quiet"]) == 2
        err = capsys.readouterr().err
        assert f"--out {out}" in err and "a file" in err and "Traceback" not in err
    assert target.read_text() == "keep me"

"""Compiled metric caches: scores identical to the pickles, automatic use, refusal of damage."""

import math
import os

import numpy as np
import pytest

from navsim_adapter.compiled_cache import (
    CompiledCacheError,
    compile_metric_cache,
    open_compiled,
    scenes_for_scoring,
)
from navsim_adapter.metric_cache import load_metric_cache_scenes
from navsim_adapter.pdm_closed import plan_pdm_closed
from navsim_adapter.pdms import ScorerConfig, score_batch
from navsim_adapter.testing import agent, straight_scene
from tests.navsim_adapter import devkit_standins as dk
from tests.navsim_adapter.test_metric_cache import _plans, _red_light_scene

STANDINS = ("tests.navsim_adapter.devkit_standins",)


def _scenes():
    a = straight_scene(
        10.0,
        [
            agent("car", x=28.0, vx=6.0, token="lead"),
            agent("traffic_cone", x=45.0, y=3.5, length=0.5, width=0.5, token="cone"),
            agent("pedestrian", x=35.0, y=-3.0, vy=1.2, length=0.6, width=0.6, first_step=8),
            agent("car", x=-15.0, y=3.5, vx=12.0, token="overtaker", last_step=30),
        ],
        token="tok_a",
        timestamp_us=10_000_000,
    )
    b = straight_scene(8.0, [agent("car", x=5.0, token="touching")], token="tok_b")
    b.timestamp_us = 10_500_000  # 0.5 s after tok_a in the same log: EC pairs them
    return [a, b, _red_light_scene()]


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("cache")
    for s in _scenes():
        cache = dk.metric_cache_from_scene(s, plan_pdm_closed(s), version="v2", root=root)
        dk.write_cache(cache, root, s.log_name, s.token)
    compile_metric_cache(root, extra_modules=STANDINS, progress=False)
    return root


def _rows_equal(a: dict, b: dict) -> bool:
    same = lambda x, y: x == y or (isinstance(x, float) and math.isnan(x) and math.isnan(y))  # noqa: E731
    return a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)


@pytest.mark.parametrize("version", ["v1.1", "v2"])
def test_compiled_scenes_score_exactly_like_the_pickles(cache_dir, version):
    source, errors = load_metric_cache_scenes(cache_dir, extra_modules=STANDINS, progress=False)
    store = open_compiled(cache_dir)
    assert errors == {} and store is not None and store.tokens == list(source)
    compiled = store.scenes()
    cfg = ScorerConfig(version=version)
    for name in ("human", "cv", "fast", "swerve", "offroad", "stop"):
        plans = {t: _plans(s)[name] for t, s in source.items()}
        want = score_batch(list(source.values()), plans, cfg)
        got = score_batch(list(compiled.values()), plans, cfg)
        assert all(_rows_equal(w, g) for w, g in zip(want, got, strict=True)), name
    for t, s in source.items():  # every field the scorer reads comes back bit for bit
        c = compiled[t]
        for field in ("reference_poses", "reference_start", "human_future", "centerline"):
            np.testing.assert_array_equal(getattr(c, field), getattr(s, field))
        for field in ("xy", "heading", "velocity", "present", "size"):
            np.testing.assert_array_equal(
                getattr(c.observation, field), getattr(s.observation, field)
            )
        assert c.observation.tokens == s.observation.tokens and c.previous_token == s.previous_token
        assert [r[:2] for r in c.map_api._rows] == [r[:2] for r in s.map_api._rows]
        np.testing.assert_array_equal(c.traffic_light_red, s.traffic_light_red)


def test_scoring_reads_the_compiled_store_when_it_is_up_to_date(cache_dir, monkeypatch):
    import navsim_adapter.metric_cache as mc

    def no_pickles(*args, **kwargs):
        raise AssertionError("the pickles were read although the store is up to date")

    monkeypatch.setattr(mc, "load_metric_cache_scenes", no_pickles)
    scenes, notes = scenes_for_scoring(cache_dir, progress=False)
    assert [s.token for s in scenes] == open_compiled(cache_dir).tokens
    assert not any("compiled" in n for n in notes)


def test_a_damaged_store_is_refused_by_name_and_the_source_used(tmp_path, cache_dir):
    import shutil

    root = tmp_path / "cache"
    shutil.copytree(cache_dir, root)
    for p in root.rglob("metric_cache.pkl"):  # copytree keeps mtimes, so the store is current
        assert p.stat().st_mtime_ns == (cache_dir / p.relative_to(root)).stat().st_mtime_ns
    assert open_compiled(root) is not None
    column = root / "compiled" / "track_xy.npy"
    data = bytearray(column.read_bytes())
    data[-1] ^= 0xFF  # one flipped bit pattern in the last coordinate
    column.write_bytes(bytes(data))
    with pytest.raises(CompiledCacheError, match="track_xy.npy is damaged"):
        open_compiled(root)
    scenes, notes = scenes_for_scoring(root, extra_modules=STANDINS, progress=False)
    assert any("compiled cache not used" in n and "track_xy.npy" in n for n in notes)
    source, _ = load_metric_cache_scenes(root, extra_modules=STANDINS, progress=False)
    np.testing.assert_array_equal(scenes[0].observation.xy, source[scenes[0].token].observation.xy)
    (root / "compiled" / "manifest.json").unlink()
    with pytest.raises(CompiledCacheError, match="manifest.json is missing"):
        open_compiled(root)


def test_a_stale_store_is_refused(tmp_path, cache_dir):
    import shutil

    root = tmp_path / "cache"
    shutil.copytree(cache_dir, root)
    pkl = next(root.rglob("metric_cache.pkl"))
    st = pkl.stat()
    os.utime(pkl, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000_000))  # rewritten since
    with pytest.raises(CompiledCacheError, match="out of date"):
        open_compiled(root)
    scenes, notes = scenes_for_scoring(root, extra_modules=STANDINS, progress=False)
    assert len(scenes) == 3 and any("out of date" in n for n in notes)


def test_cli_compiles(tmp_path, cache_dir, capsys):
    import shutil

    from bevad.cli import main

    root = tmp_path / "cache"
    shutil.copytree(cache_dir, root)
    shutil.rmtree(root / "compiled")
    assert open_compiled(root) is None
    argv = ["compile-metric-cache", str(root), "--cache-module", STANDINS[0], "--no-progress"]
    assert main(argv) == 0
    assert "compiled 3 tokens" in capsys.readouterr().out
    assert open_compiled(root).tokens == open_compiled(cache_dir).tokens


def test_the_compile_streams_and_keeps_no_decoded_scene(tmp_path, cache_dir, monkeypatch):
    # Each decoded scene must be released once its columns are written: when scene k is
    # handed over, at most the one before it is still alive (the loop variable; decoding
    # chunks are 1 token here), so memory does not grow with the cache as it did when every
    # scene was held until the columns were written. The streamed store equals the fixture's.
    import gc
    import shutil
    import weakref

    import navsim_adapter.compiled_cache as cc

    root = tmp_path / "cache"
    shutil.copytree(cache_dir, root)
    real = cc.iter_metric_cache_scenes
    seen: list[weakref.ref] = []
    alive_at_handover: list[int] = []

    def watched(*args, **kwargs):
        for token, scene in real(*args, **kwargs):
            gc.collect()
            alive_at_handover.append(sum(r() is not None for r in seen))
            seen.append(weakref.ref(scene))
            yield token, scene
            del scene

    monkeypatch.setattr(cc, "iter_metric_cache_scenes", watched)
    compile_metric_cache(root, extra_modules=STANDINS, progress=False)
    assert len(seen) == 3 and max(alive_at_handover) <= 1
    streamed, before = open_compiled(root), open_compiled(cache_dir)
    assert streamed.tokens == before.tokens
    for name in before._a:
        np.testing.assert_array_equal(streamed._a[name], before._a[name], err_msg=name)
    assert streamed._m == before._m  # strings, routes and previous-token links

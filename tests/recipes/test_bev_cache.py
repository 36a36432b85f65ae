"""The frozen-BEV feature cache (bevad/data/bev_cache.py) and the recipe training from it."""

import shutil
import sys
from pathlib import Path

import pytest
import torch

from bevad.config import ConfigError
from bevad.data.augmentation import AugmentationConfig, apply_bev_transform
from bevad.data.bev_cache import BEVCache, BEVCacheError, _lanes, build_bev_cache
from bevad.policy import BevADPolicy, make_policy
from recipes.config import load_train_config
from recipes.train_il import ILRecipe
from tensordict_specs import keys as K

sys.path.insert(0, str(Path(__file__).parent))
from conftest import MICRO

SNIPPET = 5


def _cfg(dataset, out, *extra):
    return load_train_config(
        None,
        [*MICRO, f"data.dataset={dataset}", f"output_dir={out}", "val_every=0", "stage=planning",
         "freeze_bev=true", f"data.snippet_length={SNIPPET}", *extra],
    )  # fmt: skip


def _save_policy(directory: Path, seed: int) -> Path:
    """A 'stage 1' checkpoint directory (pretrained_model/ inside, as the recipe writes it)."""
    from bevad.train import save_checkpoint

    torch.manual_seed(seed)
    cfg = _cfg("unused", directory)
    policy = make_policy(cfg.policy)
    save_checkpoint(directory, 0, policy, {}, model_config=policy.config.to_dict())
    return directory


@pytest.fixture(scope="module")
def cached(tiny_dataset, tmp_path_factory):
    """A copy of the tiny dataset with a 3-draw cache built from a saved policy's perception."""
    root = tmp_path_factory.mktemp("bev_cache")
    data = root / "data"
    shutil.copytree(tiny_dataset, data)
    ckpt = _save_policy(root / "stage1", seed=0)
    from bevad.cli import main

    assert main(["cache-bev", "--checkpoint", str(ckpt), "--dataset", str(data), "--draws", "3",
                 "--quiet"]) == 0  # fmt: skip
    return data, ckpt


def test_cache_holds_stream_order_features_of_each_draw(cached):
    data, ckpt = cached
    cache = BEVCache(data / "bev_cache" / "default")
    assert cache.info["checkpoint"] == str(ckpt) and cache.num_draws == 3
    from bevad.data.dataset import BevADDataset

    ds = BevADDataset(data)
    ep = ds.episodes[1]
    rows = ds.frames[ep.start : ep.start + ep.length]
    draws = cache.draws[:, ep.start : ep.start + ep.length]
    aug = draws.get(K.AUG_BEV_FROM_EGO)
    assert torch.equal(aug[0], torch.eye(4).expand_as(aug[0]))  # draw 0: not augmented
    assert torch.equal(draws.get(K.OBS_EGO_SPEED)[0], rows.get(K.OBS_EGO_SPEED))
    for k in (1, 2):  # one BEV frame per episode and draw, per-frame speed noise within 0.2 m/s
        assert (aug[k] == aug[k, :1]).all() and not torch.allclose(aug[k, 0], torch.eye(4))
        noise = draws.get(K.OBS_EGO_SPEED)[k] - rows.get(K.OBS_EGO_SPEED)
        assert noise.abs().max() <= 0.2 + 1e-6 and noise.std() > 0
    assert not torch.allclose(aug[1, 0], aug[2, 0])
    # Frame by frame, one call per frame with the memory carried along the episode (closed-loop
    # style, a path independent of the chunked build) gives the cached features of every frame.
    perception = BevADPolicy.from_pretrained(ckpt).module["perception"].eval()
    for k in (0, 2):
        perception.reset()
        for t in range(ep.length):
            frame = rows[t : t + 1].clone()
            frame.set(K.IS_INIT, torch.tensor([[t == 0]]))
            if k:
                frame = apply_bev_transform(frame, aug[k, t : t + 1])
                frame.set(K.OBS_EGO_SPEED, draws.get(K.OBS_EGO_SPEED)[k, t : t + 1])
                frame.set(K.OBS_EGO_VELOCITY, draws.get(K.OBS_EGO_VELOCITY)[k, t : t + 1])
            with torch.no_grad():
                feats = perception(frame).get(K.BEV_FEATURES)[0]
            torch.testing.assert_close(feats, draws.get(K.BEV_FEATURES)[k, t], rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("draws", [(0, 0), (1, 2)], ids=["plain", "augmented"])
def test_cached_and_uncached_planner_give_the_same_loss(cached, tmp_path, draws):
    data, ckpt = cached
    init = [f"init_from={ckpt}", f"data.augment={'true' if draws[0] else 'false'}"]
    plain = ILRecipe(_cfg(data, tmp_path / "plain", *init))
    plain.setup()
    fast = ILRecipe(_cfg(data, tmp_path / "fast", *init, "data.bev_cache=default"))
    fast.setup()
    assert list(fast.model.module.keys()) == ["tokenizer", "planner"]
    assert list(plain.model.module.keys()) == ["perception", "detection", "tokenizer", "planner"]
    # Same snippets: episodes 0 and 2 from their first frame (where an end-to-end snippet's
    # memory starts too); same draw: the cache's.
    starts = [e.start for e in plain.buffer.dataset.episodes]
    index = torch.tensor([[starts[0] + i for i in range(SNIPPET)],
                          [starts[2] + i for i in range(SNIPPET)]])  # fmt: skip
    uncached = plain.buffer.storage.get(index)
    assert K.OBS_IMAGES in uncached.keys(True)
    cache = fast.buffer.bev_cache.draws
    if draws[0]:

        def pick(key):
            return torch.stack([cache.get(key)[d, i] for d, i in zip(draws, index, strict=True)])

        uncached = apply_bev_transform(uncached, pick(K.AUG_BEV_FROM_EGO))
        uncached.set(K.OBS_EGO_SPEED, pick(K.OBS_EGO_SPEED))
        uncached.set(K.OBS_EGO_VELOCITY, pick(K.OBS_EGO_VELOCITY))
    batch = fast.buffer.storage.get(index)
    assert K.OBS_IMAGES not in batch.keys(True)
    batch = fast.buffer.transform[0].apply(batch, torch.tensor(draws))
    losses = {}
    for name, recipe, td in (("plain", plain, uncached), ("fast", fast, batch)):
        torch.manual_seed(0)  # the diffusion planner's noise and timesteps
        out = recipe.loss_module(recipe.model(td))
        losses[name] = {k: float(v.detach()) for k, v in out.items() if str(k).startswith("loss_")}
        losses[name]["stage"] = float(recipe._stage_loss(out).detach())
    planning = {k: v for k, v in losses["plain"].items() if not k.startswith("loss_det")}
    assert set(losses["fast"]) == set(planning) and "loss_path" in planning
    for key, value in planning.items():
        assert losses["fast"][key] == pytest.approx(value, rel=1e-5, abs=1e-6), key
    # ... and a step trains the planner from the cache.
    scalars = fast.train_step(fast.buffer.sample())
    assert torch.isfinite(torch.tensor(scalars["train/loss"]))


@pytest.mark.slow
def test_stale_or_mismatched_cache_is_refused_by_name(cached, tmp_path):
    data, ckpt = cached
    name = str(data / "bev_cache" / "default")
    other = _save_policy(tmp_path / "other", seed=1)
    wrong = ILRecipe(_cfg(data, tmp_path / "w", f"init_from={other}", "data.bev_cache=default"))
    with pytest.raises(BEVCacheError, match=rf"BEV cache {name} was built with another perception"):
        wrong.setup()
    with pytest.raises(BEVCacheError, match=r"no BEV cache at .*bev_cache/nope"):
        ILRecipe(_cfg(data, tmp_path / "n", f"init_from={ckpt}", "data.bev_cache=nope")).setup()
    ranges = ILRecipe(
        _cfg(data, tmp_path / "r", f"init_from={ckpt}", "data.bev_cache=default",
             "data.augmentation.max_yaw_deg=10")
    )  # fmt: skip
    with pytest.raises(BEVCacheError, match=rf"BEV cache {name} drew its augmentation with"):
        ranges.setup()
    with pytest.raises(ConfigError, match=r"data.bev_cache='default' .* set freeze_bev=true"):
        _cfg(data, tmp_path, "data.bev_cache=default", "freeze_bev=false")
    # The dataset grows after the cache was built: stale.
    grown = tmp_path / "grown"
    shutil.copytree(data, grown)
    from bevad.data.convert import convert_logs
    from bevad.data.dataset import BevADDataset
    from bevad.world.collect import CollectConfig, collect
    from bevad.world.testing import SyntheticSource

    collect(
        CollectConfig(out=tmp_path / "logs", episodes=1, seed=77, width=64, height=32,
                      progress=False),
        source=SyntheticSource(num_frames=12),
    )  # fmt: skip
    convert_logs([tmp_path / "logs"], grown, BevADDataset(grown).config, progress=False)
    stale = ILRecipe(_cfg(grown, tmp_path / "s", f"init_from={ckpt}", "data.bev_cache=default"))
    with pytest.raises(BEVCacheError, match=rf"BEV cache {grown}/bev_cache/default is stale"):
        stale.setup()
    with pytest.raises(BEVCacheError, match=r"exists; pass --overwrite"):
        build_bev_cache(BevADPolicy.from_pretrained(ckpt), data, progress=False)


def test_augmenting_from_a_two_draw_cache_warns(cached, caplog):
    """At 2 draws augmented training sees one fixed transform per episode and never the plain
    frame (docs/study.md, section 9): said once, when the sampler is built; 3 draws say nothing."""
    from bevad.data.bev_cache import CachedBEVDraws
    from bevad.data.dataset import BevADDataset

    data, _ = cached
    cache, dataset = BEVCache(data / "bev_cache" / "default"), BevADDataset(data)
    with caplog.at_level("WARNING", logger="bevad.data.bev_cache"):
        CachedBEVDraws(cache, dataset, augment=True)
        assert not caplog.records
        cache.info["draws"] = 2
        CachedBEVDraws(cache, dataset, augment=False)
        assert not caplog.records
        CachedBEVDraws(cache, dataset, augment=True)
    assert len(caplog.records) == 1 and "2 draws" in caplog.records[0].getMessage()
    assert "--draws 4" in caplog.records[0].getMessage()


def test_streams_side_by_side_give_each_episodes_own_features(tmp_path):
    """Episodes of different lengths run as one batch of streams (the shorter ones padded with
    their last frame) get the features and inputs of a build one episode at a time."""
    from bevad.data.convert import convert_logs
    from bevad.data.frames import ConvertConfig
    from bevad.world.collect import CollectConfig, collect
    from bevad.world.testing import SyntheticSource

    for name, episodes, frames, seed in (("a", 3, 21, 0), ("b", 3, 13, 1)):
        collect(
            CollectConfig(out=tmp_path / name, episodes=episodes, seed=seed, width=64, height=32,
                          progress=False),
            source=SyntheticSource(num_frames=frames),
        )  # fmt: skip
    data = tmp_path / "data"
    convert_logs([tmp_path / "a", tmp_path / "b"], data, ConvertConfig(image_height=32,
                 image_width=64), progress=False)  # fmt: skip
    policy = BevADPolicy.from_pretrained(_save_policy(tmp_path / "stage1", seed=1))
    built = {
        streams: BEVCache(
            build_bev_cache(
                policy, data, draws=2, chunk=8, streams=streams, name=f"s{streams}", progress=False
            )  # fmt: skip
        ).draws
        for streams in (1, 2)
    }
    from bevad.data.dataset import BevADDataset

    episodes = BevADDataset(data).episodes
    assert sorted({e.length for e in episodes}) == [13, 21]
    frames = BevADDataset(data).frames
    lanes = _lanes(episodes, 2, frames, 1, AugmentationConfig(), 0)  # two lanes of 3 episodes
    assert [len(lane.episodes) for lane in lanes] == [3, 3]
    assert sorted(len(lane.rows) for lane in lanes) == [47, 55]
    one, two = built[1], built[2]
    assert one.batch_size == two.batch_size
    assert (one.get(K.BEV_FEATURES).abs().sum(dim=(2, 3, 4)) > 0).all()  # every frame written
    torch.testing.assert_close(two.get(K.BEV_FEATURES), one.get(K.BEV_FEATURES), rtol=1e-5,
                               atol=1e-5)  # fmt: skip
    for key in (K.AUG_BEV_FROM_EGO, K.OBS_EGO_SPEED, K.OBS_EGO_VELOCITY):
        assert torch.equal(two.get(key), one.get(key))

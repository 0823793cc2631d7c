"""Training data on a real (small) dataset recorded on the sim rig and converted: the `tiny` preset on CPU."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from collect.recorder.recorder import RecorderSettings
from collect.session import SessionPlan, record_episodes
from dataset.convert import ConvertOptions, convert
from train.config import ConfigError, TrainConfig, preset
from train.data import (
    CaptionCache,
    DatasetInfo,
    LatentCache,
    Normalizer,
    TrainingDataset,
    build_dataloader,
    check_dataset,
    dataset_fingerprint,
)
from train.vae import VideoVAE, load_vae

TINY = preset("tiny")


def with_data(config: TrainConfig, **data: object) -> TrainConfig:
    return dataclasses.replace(config, data=dataclasses.replace(config.data, **data))  # type: ignore[arg-type]


@pytest.fixture(scope="module")
def root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    tmp = tmp_path_factory.mktemp("train-data")
    recorded = record_episodes(
        SessionPlan(out=tmp / "episodes", episodes=2, seconds=3.0),
        settings=RecorderSettings(min_free_bytes=1 << 26),
        log=lambda s: None,
    )
    out = tmp / "dataset"
    report = convert(
        [r.path for r in recorded],
        out,
        ConvertOptions(workers=1, on_gap="drop-span", min_span_s=0.5, tolerance_ms=250.0),
    )  # a wide tolerance: a frame the busy sim was late with is no gap that splits an episode
    assert report.converted, report.summary()
    return out


@pytest.fixture(scope="module")
def vae() -> VideoVAE:
    return load_vae(TINY)


@pytest.fixture(scope="module")
def info(root: Path) -> DatasetInfo:
    return check_dataset(TINY, root)


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("cache")


@pytest.fixture(scope="module")
def latent_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The cache folder of `cache` alone: other tests build caches of the same key in `cache_dir` in any order,
    so only here is `cache` sure to be the one that built it."""
    return tmp_path_factory.mktemp("latents")


@pytest.fixture(scope="module")
def cache(info: DatasetInfo, latent_dir: Path, vae: VideoVAE) -> LatentCache:
    built = LatentCache(TINY, info, latent_dir, vae).build()
    assert built.built
    return built


@pytest.fixture(scope="module")
def dataset(info: DatasetInfo, cache: LatentCache, cache_dir: Path) -> TrainingDataset:
    return TrainingDataset(
        TINY, info, Normalizer.from_dataset(info), CaptionCache(TINY, cache_dir), cache=cache
    )


# ---- the VAE ----------------------------------------------------------------------------------------------


def test_tiny_vae_compresses_8x_spatially_4x_in_time_and_is_deterministic(vae: VideoVAE) -> None:
    frames = torch.rand(2, 3, 5, 64, 64) * 2 - 1
    z = vae.encode(frames)
    assert z.shape == (2, TINY.model.latent_channels, 2, 8, 8)
    again = load_vae(TINY)
    assert again.fingerprint() == vae.fingerprint()
    assert torch.equal(again.encode(frames), z)
    # memory frames: each its own 1-frame clip
    per_frame = vae.encode_frames(frames[:, :, :2])
    assert per_frame.shape == (2, TINY.model.latent_channels, 2, 8, 8)
    assert torch.allclose(per_frame[:, :, 1], vae.encode(frames[:, :, 1:2])[:, :, 0], atol=1e-5)


def test_ltx_vae_without_a_local_folder_is_a_clear_error(tmp_path: Path) -> None:
    ltx = dataclasses.replace(
        TINY,
        model=dataclasses.replace(TINY.model, vae="ltx"),
        data=dataclasses.replace(TINY.data, future_frames=9),
    )
    with pytest.raises(ConfigError, match="vae-path"):
        load_vae(ltx)
    with pytest.raises(ConfigError, match=r"config\.json"):
        load_vae(dataclasses.replace(ltx, vae_path=tmp_path))


# ---- items ------------------------------------------------------------------------------------------------


def test_items_have_the_documented_shapes_dtypes_and_masks(
    dataset: TrainingDataset, info: DatasetInfo
) -> None:
    c, l_tokens = TINY.model.latent_channels, TINY.model.caption_tokens
    h = TINY.data.action_horizon
    t = TINY.data.memory_frames + 1 + (TINY.data.future_frames - 1) // TINY.model.temporal_compression
    item = dataset[10]
    expected = {
        "latents": ((3, c, t, 8, 8), torch.float32),
        "cond_mask": ((t,), torch.bool),
        "caption": ((l_tokens, TINY.model.caption_channels), torch.float32),
        "caption_mask": ((l_tokens,), torch.bool),
        "state": ((16,), torch.float32),
        "actions": ((h, 7), torch.float32),
        "force": ((h, 3), torch.float32),
        "future_state": ((h, 16), torch.float32),
        "action_pad": ((h,), torch.bool),
    }
    assert {k: (tuple(v.shape), v.dtype) for k, v in item.items()} == expected
    assert item["cond_mask"].tolist() == [True] * (t - 1) + [False]
    assert torch.isfinite(item["latents"]).all()
    start, stop = info.episode_bounds[0]
    assert not dataset[start]["action_pad"].any()
    assert dataset[stop - 1]["action_pad"].tolist() == [False] + [True] * (h - 1)
    assert dataset[stop - 3]["action_pad"].tolist() == [False] * 3 + [True] * (h - 3)
    # at the start of an episode the memory frames repeat its first frame (lerobot clamps)
    first = dataset[start]["latents"]
    assert torch.equal(first[:, :, 0], first[:, :, 1])


def test_windows_match_lerobot_delta_timestamps(dataset: TrainingDataset, info: DatasetInfo) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    h, fps = TINY.data.action_horizon, info.fps
    ref = LeRobotDataset(
        "local/test",
        root=info.root,
        delta_timestamps={
            "action": [k / fps for k in range(h)],
            "observation.state": [k / fps for k in range(h + 1)],
        },
    )
    norm = dataset.normalizer
    for index in (0, info.episode_bounds[0][1] - 2, len(dataset) - 1):
        ours, theirs = dataset[index], ref[index]
        assert torch.allclose(norm.denormalize("action", ours["actions"]), theirs["action"], atol=1e-4)
        assert torch.equal(ours["action_pad"], theirs["action_is_pad"])
        assert torch.allclose(
            norm.denormalize("state", ours["future_state"]), theirs["observation.state"][1:], atol=1e-4
        )
        assert torch.allclose(
            norm.denormalize("state", ours["state"]), theirs["observation.state"][0], atol=1e-4
        )


def test_cached_latents_equal_those_encoded_per_sample(
    dataset: TrainingDataset, info: DatasetInfo, vae: VideoVAE, cache_dir: Path
) -> None:
    slow = TrainingDataset(TINY, info, dataset.normalizer, CaptionCache(TINY, cache_dir), vae=vae)
    for index in (5, info.episode_bounds[1][0] + 1):
        assert torch.allclose(dataset[index]["latents"], slow[index]["latents"], atol=2e-3)


def test_dataloader_batches(root: Path, cache_dir: Path, vae: VideoVAE) -> None:
    loader, normalizer = build_dataloader(TINY, root, cache_dir, vae=vae)
    batch = next(iter(loader))
    b = TINY.optim.batch_size
    assert batch["latents"].shape[0] == b and batch["actions"].shape == (b, TINY.data.action_horizon, 7)
    assert set(normalizer.to_dict()) == {"observation.state", "action", "observation.virtual_force"}
    # worker processes (spawned, as build_dataloader's) map the cache files themselves; iterating to the end
    # shuts them down here rather than at garbage collection
    dataset = build_dataloader(with_data(TINY, workers=2), root, cache_dir, vae=vae)[0].dataset
    workers = DataLoader(dataset, batch_size=32, num_workers=2, multiprocessing_context="spawn")
    batches = list(workers)
    assert sum(len(b["state"]) for b in batches) == len(dataset)  # type: ignore[arg-type]
    assert torch.equal(batches[0]["latents"][0], dataset[0]["latents"])


def test_late_fusion_items_carry_tactile_latents(info: DatasetInfo, cache_dir: Path, vae: VideoVAE) -> None:
    config = with_data(TINY, views=("front", "wrist"), tactile_at_action_head=True)
    cache = LatentCache(config, info, cache_dir, vae).build()
    ds = TrainingDataset(
        config, info, Normalizer.from_dataset(info), CaptionCache(config, cache_dir), cache=cache
    )
    item = ds[3]
    assert item["latents"].shape[0] == 2
    assert item["tactile_latents"].shape == item["latents"].shape[1:]
    c, _, h, w = item["tactile_latents"].shape
    observed = config.data.memory_frames + 1
    assert item["tactile"].shape == (observed * h * w, c)
    assert torch.equal(item["tactile"][h * w], item["tactile_latents"][:, 1, 0, 0])  # frame-major tokens


# ---- normalisation ----------------------------------------------------------------------------------------


def test_normalisation_round_trips_and_its_stats_survive_json(dataset: TrainingDataset) -> None:
    norm = dataset.normalizer
    raw = dataset.action[:50]
    assert torch.allclose(norm.denormalize("action", norm.normalize("action", raw)), raw, atol=1e-4)
    restored = Normalizer.from_dict(json.loads(json.dumps(norm.to_dict())))
    for name in ("state", "action", "force"):
        assert torch.equal(restored.mean[name], norm.mean[name]) and torch.equal(
            restored.std[name], norm.std[name]
        )
    # dimensions that move (a near-constant joint is divided by eps, not by its ~0 std) become ~N(0, 1)
    moving = norm.std["action"] > 10 * norm.eps
    assert moving.sum() >= 3
    normalized = norm.normalize("action", dataset.action)[:, moving]
    assert normalized.mean(0).abs().max() < 0.1 and ((normalized.std(0) - 1).abs() < 0.1).all()


# ---- caches -----------------------------------------------------------------------------------------------


def test_latent_cache_is_reused_and_rebuilt_when_the_dataset_changes(
    cache: LatentCache, info: DatasetInfo, latent_dir: Path, vae: VideoVAE, tmp_path: Path
) -> None:
    cache_dir = latent_dir
    again = LatentCache(TINY, info, cache_dir, vae).build()
    assert (
        not again.built and again.dir == cache.dir
    )  # reused, not encoded again (its speed: bench.train_data)
    for view in ("front", "tactile"):
        assert np.array_equal(again.array("chunk", view), cache.array("chunk", view))

    # The rebuild uses one view only, to keep the test short: keys of the same preset before and after.
    front = with_data(TINY, views=("front",))
    copy = tmp_path / "dataset"
    shutil.copytree(info.root, copy)  # copy2 keeps mtimes: same content, same fingerprint
    assert dataset_fingerprint(copy) == dataset_fingerprint(info.root)
    before = LatentCache(front, check_dataset(front, copy), cache_dir, vae)
    data_file = next((copy / "data").rglob("*.parquet"))
    st = data_file.stat()
    os.utime(data_file, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000_000))
    changed = LatentCache(front, check_dataset(front, copy), cache_dir, vae)
    assert changed.key != before.key
    assert changed.build().built
    assert np.array_equal(changed.array("frame", "front"), cache.array("frame", "front"))
    # a build removes caches of the same folder and windows made from an older dataset (or VAE), keeps others
    stale = changed.parent / "stale-version"
    stale.mkdir()
    manifest = json.loads((changed.dir / "manifest.json").read_text())
    (stale / "manifest.json").write_text(json.dumps({**manifest, "dataset": "an older version"}))
    changed._prune_stale()
    assert not stale.exists() and changed.dir.is_dir()
    assert cache.dir.is_dir()


def test_captions_are_computed_once_per_task(cache_dir: Path) -> None:
    first = CaptionCache(TINY, cache_dir)
    a, mask = first.get("stack the red block")
    first.get("stack the red block")
    b, _ = first.get("open the drawer")
    assert first.computed == 2
    assert a.shape == (TINY.model.caption_tokens, TINY.model.caption_channels) and mask.dtype == torch.bool
    assert not torch.equal(a, b)
    second = CaptionCache(TINY, cache_dir)
    a2, mask2 = second.get("stack the red block")
    assert second.computed == 0 and torch.equal(a, a2) and torch.equal(mask, mask2)


# ---- checks before any compute ----------------------------------------------------------------------------


def meta_copy(root: Path, dest: Path, edit: dict[str, object] | None = None, drop: str | None = None) -> Path:
    """A copy of the dataset's metadata with info.json edited: what check_dataset reads."""
    shutil.copytree(root / "meta", dest / "meta")
    info = json.loads((dest / "meta" / "info.json").read_text())
    info.update(edit or {})
    if drop:
        del info["features"][drop]
    (dest / "meta" / "info.json").write_text(json.dumps(info))
    return dest


def test_check_dataset_names_what_is_missing_or_wrong(root: Path, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="not a LeRobot dataset"):
        check_dataset(TINY, tmp_path)
    no_tactile = meta_copy(root, tmp_path / "no-tactile", drop="observation.images.tactile")
    with pytest.raises(ValueError, match=r"no-tactile lacks observation\.images\.tactile"):
        check_dataset(TINY, no_tactile)
    with pytest.raises(ValueError, match="tactile"):
        check_dataset(with_data(TINY, views=("front", "wrist"), tactile_at_action_head=True), no_tactile)
    check_dataset(with_data(TINY, views=("front", "wrist")), no_tactile)  # vision-only needs no tactile
    no_force = meta_copy(root, tmp_path / "no-force", drop="observation.virtual_force")
    with pytest.raises(ValueError, match="virtual_force"):
        check_dataset(TINY, no_force)
    check_dataset(with_data(TINY, use_force=False), no_force)
    with pytest.raises(ValueError, match="15 fps"):
        check_dataset(TINY, meta_copy(root, tmp_path / "fps", edit={"fps": 15}))
    with pytest.raises(ValueError, match="fewer than one training window"):
        check_dataset(with_data(TINY, action_horizon=500), root)


def test_a_resolution_the_vae_cannot_take_fails_at_construction() -> None:
    with pytest.raises(ConfigError, match="multiples of 8"):
        with_data(TINY, height=60)

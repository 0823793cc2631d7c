"""The transactional LeRobot writer: real lerobot datasets written, extended, aborted, killed and read back."""

from __future__ import annotations

import errno
import hashlib
import os
import shutil
import signal
import subprocess
import sys
import textwrap
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from dataset import lerobot_writer
from dataset.lerobot_writer import (
    ACTION_NAMES,
    CAMERAS,
    CAPTURE_STREAMS,
    STATE_NAMES,
    DatasetLockedError,
    DatasetWriter,
    TransactionError,
    VideoFrameCountError,
    features,
    image_key,
)

FPS = 30
SIZES = {"front": (48, 64), "wrist": (48, 64), "tactile": (24, 32)}
SPEC = features(front=SIZES["front"], wrist=SIZES["wrist"], tactile=SIZES["tactile"])
REPO = "local/test"
T0 = 1_765_000_000_000_000_000  # a realistic host clock in ns: beyond float64's exact integers


def image(camera: str, k: int, seed: int) -> np.ndarray:
    """Smooth, distinct images, so lossy video keeps them close to the original."""
    h, w = SIZES[camera]
    y, x = np.mgrid[0:h, 0:w] / max(h, w)
    channels = [np.sin(3 * x + 0.2 * k + seed), np.cos(2 * y - 0.1 * k), np.sin(x + y + 0.3 * seed)]
    return (127.5 + 90 * np.stack(channels, axis=-1)).astype(np.uint8)


def frame(k: int, n: int, seed: int) -> dict[str, Any]:
    """Frame k of an n-frame episode; numeric values encode (seed, k) so they can be checked after reading."""
    out: dict[str, Any] = {image_key(cam): image(cam, k, seed) for cam in CAMERAS}
    out["observation.state"] = np.full(16, seed * 100 + k, dtype=np.float32)
    out["action"] = np.full(7, seed * 100 + k + 0.5, dtype=np.float32)
    out["observation.virtual_force"] = [0.5 * k, -1.0, float(seed)]  # a list: the writer casts it
    out["capture_ns"] = T0 + seed * 10**9 + k * 33_333_333 + np.arange(5, dtype=np.int64)
    out["next.success"] = k == n - 1
    out["next.done"] = k == n - 1
    return out


def frames(n: int, seed: int, fail_at: int | None = None) -> Iterator[dict[str, Any]]:
    for k in range(n):
        if k == fail_at:
            raise RuntimeError("the MCAP file is truncated")
        yield frame(k, n, seed)


def digest(root: Path) -> dict[str, str]:
    """Every file under root with the sha256 of its bytes."""
    return {
        p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def inodes(root: Path) -> dict[str, int]:
    return {p.relative_to(root).as_posix(): p.stat().st_ino for p in root.rglob("*") if p.is_file()}


def siblings(root: Path) -> list[str]:
    """What the writer keeps beside the dataset: only its lock file once it is done."""
    return sorted(p.name for p in root.parent.iterdir() if p.name.startswith(f".{root.name}."))


def writer(root: Path, spec: dict[str, dict[str, Any]] = SPEC, **kwargs: Any) -> DatasetWriter:
    return DatasetWriter(root, spec, fps=FPS, repo_id=REPO, **kwargs)


@pytest.fixture(autouse=True)
def _datasets_cache(tmp_path_factory: pytest.TempPathFactory, monkeypatch: pytest.MonkeyPatch) -> None:
    """Keep the Arrow caches that `datasets` builds when lerobot reads parquet out of ~/.cache."""
    import datasets.config

    monkeypatch.setattr(datasets.config, "HF_DATASETS_CACHE", tmp_path_factory.mktemp("hf_cache"))


@pytest.fixture(scope="module")
def pristine(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A dataset of two episodes (6 and 4 frames), written once; tests work on copies."""
    root = tmp_path_factory.mktemp("pristine") / "ds"
    with writer(root) as w:
        assert w.add_episode(frames(6, seed=0), task="pick the cube") == 0
        assert w.add_episode(frames(4, seed=1), task="place the cube") == 1
        w.commit()
    return root


@pytest.fixture()
def existing(pristine: Path, tmp_path: Path) -> Path:
    root = tmp_path / "data" / "ds"
    shutil.copytree(pristine, root)
    return root


def open_dataset(root: Path, **kwargs: Any) -> Any:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset(REPO, root=root, **kwargs)


# ---------------------------------------------------------------------------------------------------------


def test_feature_spec() -> None:
    assert SPEC["observation.images.front"] == {
        "dtype": "video",
        "shape": (48, 64, 3),
        "names": ["height", "width", "channels"],
    }
    full = features()
    assert full[image_key("wrist")]["shape"] == (480, 640, 3)
    assert full[image_key("tactile")]["shape"] == (240, 320, 3)
    assert full["observation.state"]["names"] == STATE_NAMES and full["observation.state"]["shape"] == (16,)
    assert full["action"]["shape"] == (7,) and full["action"]["names"][-1] == "gripper"
    assert full["capture_ns"] == {"dtype": "int64", "shape": (5,), "names": CAPTURE_STREAMS}
    assert full["next.done"] == {"dtype": "bool", "shape": (1,), "names": None}
    ee = features(action_space="ee")["action"]
    assert ee["shape"] == (10,) and ee["names"] == ACTION_NAMES["ee"]
    # lerobot feeds every "observation.*" feature to a policy as state: capture clocks must stay out of it.
    assert not [k for k in full if k.startswith("observation.") and "capture" in k]
    with pytest.raises(ValueError, match="action_space"):
        features(action_space="cartesian")  # type: ignore[arg-type]


def test_only_cpu_codecs(tmp_path: Path) -> None:
    for codec in ("auto", "h264_nvenc", "vp9"):
        with pytest.raises(ValueError, match="not allowed"):
            writer(tmp_path / "ds", codec=codec)
    assert not (tmp_path / "ds").exists()


def test_create_and_read_back(pristine: Path) -> None:
    assert siblings(pristine) == [".ds.lock"]
    ds = open_dataset(pristine)
    assert (ds.num_episodes, ds.num_frames, ds.fps) == (2, 10, FPS)
    assert ds.meta.robot_type == "xarm6"
    for key, ft in SPEC.items():
        stored = ds.meta.features[key]
        assert (stored["dtype"], tuple(stored["shape"]), stored["names"]) == (
            ft["dtype"],
            ft["shape"],
            ft["names"],
        )
    assert ds.meta.features[image_key("front")]["info"]["video.codec"] == "h264"
    assert [ds.meta.episodes[i]["length"] for i in range(2)] == [6, 4]
    assert ds.meta.episodes[1]["tasks"] == ["place the cube"]

    item = ds[8]  # episode 1, frame 2
    assert (
        int(item["episode_index"]) == 1 and int(item["frame_index"]) == 2 and item["task"] == "place the cube"
    )
    for cam in CAMERAS:
        h, w = SIZES[cam]
        decoded = item[image_key(cam)]
        assert tuple(decoded.shape) == (3, h, w)
        original = image(cam, 2, seed=1).transpose(2, 0, 1) / 255.0
        assert float(np.abs(decoded.numpy() - original).mean()) < 0.03
    assert item["observation.state"].dtype.is_floating_point and float(item["observation.state"][0]) == 102
    np.testing.assert_allclose(item["observation.virtual_force"].numpy(), [1.0, -1.0, 1.0])
    # int64 nanoseconds survive exactly (float64 could not hold them).
    assert item["capture_ns"].tolist() == [T0 + 10**9 + 2 * 33_333_333 + i for i in range(5)]
    assert [bool(ds[i]["next.done"]) for i in range(6, 10)] == [False, False, False, True]
    assert bool(ds[5]["next.success"]) and not bool(ds[4]["next.success"])


def test_delta_timestamps_windows(pristine: Path) -> None:
    dt = 1 / FPS
    ds = open_dataset(
        pristine, delta_timestamps={image_key("front"): [-dt, 0.0], "action": [0.0, dt, 2 * dt]}
    )
    first = ds[6]  # first frame of episode 1: the past image is padding
    assert tuple(first[image_key("front")].shape) == (2, 3, 48, 64)
    assert first[f"{image_key('front')}_is_pad"].tolist() == [True, False]
    last = ds[9]  # last frame: future actions are padding, and never leak from another episode
    assert tuple(last["action"].shape) == (3, 7)
    assert last["action_is_pad"].tolist() == [False, True, True]
    middle = ds[1]
    np.testing.assert_allclose(middle["action"][:, 0].numpy(), [1.5, 2.5, 3.5])


def test_extend_continues_indices_and_shares_unchanged_files(existing: Path, tmp_path: Path) -> None:
    before, before_inodes = digest(existing), inodes(existing)
    # Extra hard links to every original inode: whatever happens to `existing`, these show whether any byte
    # of the previous version was written in place.
    side = tmp_path / "side"
    for rel in before:
        (side / rel).parent.mkdir(parents=True, exist_ok=True)
        os.link(existing / rel, side / rel)

    with writer(existing) as w:
        assert w.extending
        assert w.add_episode(frames(5, seed=2), task="pick the cube") == 2
        assert w.add_episode(frames(3, seed=3), task="wipe the table") == 3
        w.commit()
    assert w.episodes_added == [2, 3]
    assert siblings(existing) == [".ds.lock"]
    assert digest(side) == before  # the previous version's inodes were never modified

    after, after_inodes = digest(existing), inodes(existing)
    shared = [rel for rel in before if rel.startswith(("data/", "videos/", "meta/episodes/"))]
    assert shared and all(after[rel] == before[rel] for rel in shared)
    assert all(after_inodes[rel] == before_inodes[rel] for rel in shared)  # hard links, not copies
    for rel in ("meta/info.json", "meta/stats.json", "meta/tasks.parquet"):
        assert after[rel] != before[rel] and after_inodes[rel] != before_inodes[rel]

    ds = open_dataset(existing)
    assert (ds.num_episodes, ds.num_frames) == (4, 18)
    assert ds.meta.total_tasks == 3
    item = ds[6 + 4 + 5 + 1]  # episode 3, frame 1
    assert (int(item["episode_index"]), int(item["frame_index"]), int(item["index"])) == (3, 1, 16)
    assert item["task"] == "wipe the table" and float(item["observation.state"][0]) == 301
    original = image("wrist", 1, seed=3).transpose(2, 0, 1) / 255.0
    assert float(np.abs(item[image_key("wrist")].numpy() - original).mean()) < 0.03
    assert float(ds[3]["observation.state"][0]) == 3  # the old episodes read as before


def test_abort_mid_episode_leaves_root_identical(existing: Path) -> None:
    before, before_inodes = digest(existing), inodes(existing)
    with pytest.raises(RuntimeError, match="truncated"), writer(existing) as w:
        w.add_episode(frames(4, seed=2), task="pick the cube")
        w.add_episode(frames(6, seed=3, fail_at=3), task="pick the cube")
    assert digest(existing) == before and inodes(existing) == before_inodes
    assert siblings(existing) == [".ds.lock"]
    assert open_dataset(existing).num_episodes == 2


def test_no_commit_publishes_nothing(existing: Path, tmp_path: Path) -> None:
    before = digest(existing)
    with writer(existing) as w:
        w.add_episode(frames(3, seed=2), task="pick the cube")
    assert digest(existing) == before and siblings(existing) == [".ds.lock"]

    new = tmp_path / "new" / "ds"
    with writer(new) as w:
        w.add_episode(frames(3, seed=2), task="pick the cube")
    assert not new.exists()

    with writer(new) as w:  # committing nothing creates nothing
        w.commit()
    assert not new.exists() and siblings(new) == [".ds.lock"]


def test_a_failed_episode_is_dropped_and_the_writer_goes_on(existing: Path) -> None:
    with writer(existing) as w:
        with pytest.raises(RuntimeError, match="truncated"):
            w.add_episode(frames(5, seed=2, fail_at=2), task="pick the cube")
        bad = frame(0, 1, seed=2)
        bad["observation.state"] = np.zeros(15, dtype=np.float32)
        with pytest.raises(ValueError, match=r"observation\.state"):
            w.add_episode([bad], task="pick the cube")
        with pytest.raises(ValueError, match="has 0 frame"):
            w.add_episode([], task="pick the cube")
        with pytest.raises(ValueError, match="has 1 frame"):
            w.add_episode(frames(1, seed=2), task="pick the cube")
        assert w.add_episode(frames(3, seed=4), task="pick the cube") == 2
        w.commit()
    ds = open_dataset(existing)
    assert (ds.num_episodes, ds.num_frames) == (3, 13)
    assert float(ds[10]["observation.state"][0]) == 400


def test_video_frame_count_mismatch_poisons_the_transaction(
    existing: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # The real check agrees with lerobot's metadata on a real file (episode 1 lives 6 frames into file-000).
    ep = open_dataset(existing).meta.episodes[1]
    video = existing / "videos" / image_key("tactile") / "chunk-000" / "file-000.mp4"
    key = f"videos/{image_key('tactile')}"
    count = lerobot_writer._count_video_frames(
        video, ep[f"{key}/from_timestamp"], ep[f"{key}/to_timestamp"], FPS
    )
    assert count == 4

    before = digest(existing)
    monkeypatch.setattr(lerobot_writer, "_count_video_frames", lambda *args: 2)
    with writer(existing) as w:
        with pytest.raises(VideoFrameCountError, match=r"decodes to 2 frames but the table has 3 rows"):
            w.add_episode(frames(3, seed=2), task="pick the cube")
        with pytest.raises(TransactionError, match="only be aborted"):
            w.commit()
    assert digest(existing) == before and siblings(existing) == [".ds.lock"]


def test_mismatched_features_are_refused(existing: Path) -> None:
    before = digest(existing)
    bigger = features(front=(96, 128), wrist=SIZES["wrist"], tactile=SIZES["tactile"])
    with pytest.raises(
        ValueError, match=r"'observation.images.front' shape: existing \(48, 64, 3\), new \(96, 128, 3\)"
    ):
        writer(existing, bigger).open()
    with pytest.raises(ValueError, match=r"'action' shape: existing \(7,\), new \(10,\)"):
        writer(existing, features(**SIZES, action_space="ee")).open()
    fewer = {k: v for k, v in SPEC.items() if k != "observation.virtual_force"}
    with pytest.raises(ValueError, match=r"'observation.virtual_force': existing .*new: \(absent\)"):
        writer(existing, fewer).open()
    with pytest.raises(ValueError, match="fps: existing 30, new 15"):
        DatasetWriter(existing, SPEC, fps=15, repo_id=REPO).open()
    with pytest.raises(ValueError, match="codec: existing 'h264', new 'av1'"):
        writer(existing, codec="libsvtav1").open()
    assert digest(existing) == before and siblings(existing) == [".ds.lock"]


def test_a_second_writer_is_locked_out(existing: Path) -> None:
    with writer(existing) as w:
        with pytest.raises(DatasetLockedError) as info:
            writer(existing).open()
        message = str(info.value)
        assert f"dataset {existing} is being written by another conversion (pid {os.getpid()})" in message
        assert f"remove the stale lock {existing.parent / '.ds.lock'}" in message
        w.add_episode(frames(2, seed=2), task="pick the cube")
        w.commit()
    with writer(existing) as w:  # released on commit
        w.abort()


KILLED_WRITER = textwrap.dedent(
    """
    import sys, time
    sys.path.insert(0, {tests!r})
    from test_lerobot_writer import frames, writer
    from pathlib import Path

    w = writer(Path({root!r}))
    w.open()
    w.add_episode(frames(4, seed=5), task="pick the cube")
    print(w.staging, flush=True)
    time.sleep(120)
    """
)


def test_a_killed_writer_leaves_root_unchanged_and_is_cleaned_up(existing: Path) -> None:
    before = digest(existing)
    code = KILLED_WRITER.format(tests=str(Path(__file__).parent), root=str(existing))
    repo = Path(__file__).parents[1]
    env = {**os.environ, "HF_DATASETS_CACHE": str(existing.parent / "hf_cache")}
    child = subprocess.Popen(
        [sys.executable, "-c", code], cwd=repo, env=env, stdout=subprocess.PIPE, text=True
    )
    try:
        assert child.stdout is not None
        staging = Path(child.stdout.readline().strip())
        assert staging.name.startswith(".ds.staging-") and (staging / "meta" / "info.json").exists()
        with pytest.raises(DatasetLockedError, match=f"pid {child.pid}"):
            writer(existing).open()
    finally:
        child.send_signal(signal.SIGKILL)
        child.wait(timeout=30)
        if child.stdout is not None:
            child.stdout.close()
    assert child.returncode == -signal.SIGKILL
    assert digest(existing) == before and staging.exists()

    with writer(existing) as w:  # the kernel dropped the dead writer's lock; its staging dir goes
        assert not staging.exists()
        assert w.add_episode(frames(2, seed=6), task="pick the cube") == 2
        w.commit()
    assert siblings(existing) == [".ds.lock"] and open_dataset(existing).num_episodes == 3


def test_an_interrupted_swap_is_rolled_back(existing: Path) -> None:
    """A commit without RENAME_EXCHANGE that died between its two renames: the previous version comes back."""
    before = digest(existing)
    parent = existing.parent
    os.rename(existing, parent / ".ds.old-999-abcd")
    (parent / ".ds.staging-999-abcd" / "meta").mkdir(parents=True)
    with writer(existing) as w:
        assert existing.exists()
        w.abort()
    assert digest(existing) == before and siblings(existing) == [".ds.lock"]


def test_swap_without_rename_exchange(existing: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(lerobot_writer, "exchange_paths", lambda a, b: False)
    with writer(existing) as w:
        w.add_episode(frames(2, seed=2), task="pick the cube")
        w.commit()
    assert siblings(existing) == [".ds.lock"] and open_dataset(existing).num_episodes == 3


def test_extending_without_hard_links_copies(existing: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Where the filesystem has no hard links the dataset is copied: slower, equally correct."""
    before, before_inodes = digest(existing), inodes(existing)

    def no_links(src: object, dst: object) -> None:
        raise OSError(errno.EPERM, "hard links not supported")

    monkeypatch.setattr(os, "link", no_links)
    with writer(existing) as w:
        assert w.add_episode(frames(3, seed=2), task="pick the cube") == 2
        w.commit()
    after, after_inodes = digest(existing), inodes(existing)
    assert all(after[rel] == before[rel] for rel in before if rel.startswith("data/"))
    assert all(after_inodes[rel] != before_inodes[rel] for rel in before)
    ds = open_dataset(existing)
    assert (ds.num_episodes, ds.num_frames) == (3, 13) and float(ds[11]["observation.state"][0]) == 201

"""Training data for the VTAM trainer: dataset checks, normalisation, caption and latent caches, the Dataset.

One training sample is taken at every frame ``t`` of every episode (LeRobot's convention), with windows given
as lerobot ``delta_timestamps`` and clamped to the episode with ``*_is_pad`` masks at its edges:

* memory frames at ``-k * memory_stride / fps`` for k = memory_frames .. 1 (oldest first, strictly past), each
  VAE-encoded as its own 1-frame clip: one latent frame each;
* the future chunk at ``+k * frame_stride / fps`` for k = 0 .. future_frames - 1, encoded as one clip:
  ``1 + (future_frames - 1) / temporal_compression`` latent frames. Its first latent frame is the current
  observation (the causal VAE encodes a clip's first frame alone, as LTX-Video's image-to-video does), so
  `cond_mask` marks it as conditioning together with the memory frames; the rest is what stage I predicts;
* actions and virtual force at ``0 .. H-1`` steps, the state at 0 (``state``) and ``1 .. H``
  (``future_state``: the state each action leads to).

Latent cache (design). "Training must not wait on video decoding", and on one GPU the VAE costs more than the
transformer's data wants, so everything visual is precomputed once per (dataset fingerprint, VAE fingerprint,
views, resolution, future_frames, frame_stride) under ``cache_dir/latents/<key>/``:

* ``frame_<view>.npy``: (K, N, C, h, w) float16, the 1-frame-clip latent of every frame (memory frames);
* ``chunk_<view>.npy``: (K, N, C, Tc, h, w) float16, the latent of the future chunk that starts at every frame
  (its frames clamped to the episode, exactly the frames lerobot's window gives).

K is 1 + ``data.jitter_copies`` for the camera views and 1 for the tactile one: copy 0 is the plain view, the
others are colour-jittered (one draw per episode and copy, so a sample's frames share it), and each sample reads
one copy at random (augmentation without a VAE pass per sample).

Encoding chunks on the fly from cached resized frames was rejected: it puts a VAE forward pass per view in
every sample (CPU dataloader workers cannot afford LTX's VAE) and resized uint8 frames are larger than the
latents (192x256x3 = 147 KB per view and frame vs (1 + Tc) x C x h x w x 2 B = 3 x 128 x 48 x 2 = 37 KB at
the paper's size). Disk cost: ``N x V x (1 + Tc) x C x h x w x 2`` bytes, i.e. ~110 KB per frame for the
paper preset (3 views, ~12 GB per hour of 30 Hz data) and 9 KiB per frame for `tiny` (3 views x 3 latent
frames x 8 x 8 x 8 x 2 B). Building costs one sequential decode of every video plus (1 + future_frames) VAE
frame-encodes per frame and view. Samples then read a few memory-mapped rows. A build is written to a
temporary folder and renamed into place when complete, so a killed build is never mistaken for a cache; a
new build removes the caches of the same dataset folder and windows built from an older dataset or VAE.

With ``data.latent_cache = False`` (or no cache given) items are decoded by lerobot and encoded per sample
(slow; the reference for the cache and a fallback).

Captions are cached per task string (`CaptionCache`): T5 embeddings of the instruction from the local encoder
in ``text_encoder`` (`train.text`), or without one a *stand-in*, a fixed random embedding seeded from the
string, with which the policy is conditioned on which task it is doing, not on the language of the instruction.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import time
from collections.abc import Callable, Collection, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.data import DataLoader, Dataset

from train.config import ACTION_DIM, FORCE_DIM, STATE_DIM, TrainConfig
from train.vae import VideoVAE, load_vae

logger = logging.getLogger(__name__)

REQUIRED_FPS = 30
STATE_KEY, ACTION_KEY, FORCE_KEY = "observation.state", "action", "observation.virtual_force"
NORMALIZED = {"state": STATE_KEY, "action": ACTION_KEY, "force": FORCE_KEY}
CACHE_FORMAT = 2  # bump when the cache layout or its contents change (2: jittered copies)
JITTERED_VIEWS = (
    "front",
    "wrist",
)  # colour jitter never touches the tactile view: its colours are its signal


def image_key(view: str) -> str:
    return f"observation.images.{view}"


def needed_views(config: TrainConfig) -> tuple[str, ...]:
    """The camera views whose latents a sample needs: the backbone's, plus tactile for late fusion."""
    views = tuple(config.data.views)
    return (*views, "tactile") if config.data.tactile_at_action_head else views


# ---- checking the dataset ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class DatasetInfo:
    """What the trainer reads from a checked LeRobot dataset (no frames loaded)."""

    root: Path
    fps: int
    total_frames: int
    features: dict[str, Any]
    episode_bounds: list[tuple[int, int]]  # [from, to) absolute frame indices per episode
    tasks: list[str]  # by task_index
    stats: dict[str, Any]


def window_span(config: TrainConfig) -> int:
    """Frames from the oldest memory frame to the last frame any target reaches (one full window)."""
    d = config.data
    return (
        d.memory_frames * d.memory_stride + max((d.future_frames - 1) * d.frame_stride, d.action_horizon) + 1
    )


def check_dataset(config: TrainConfig, root: Path) -> DatasetInfo:
    """Validate `root` for `config` before any compute; a `ValueError` names the dataset and the problem."""
    import pandas as pd
    import pyarrow.parquet as pq

    root = Path(root)
    info_path = root / "meta" / "info.json"
    if not info_path.is_file():
        raise ValueError(
            f"{root} is not a LeRobot dataset (no meta/info.json); make one with `vtam convert EPISODES --out DIR`"
        )
    try:
        info = json.loads(info_path.read_text(encoding="utf-8"))
        features = dict(info["features"])
        fps = int(info["fps"])
    except (ValueError, KeyError, TypeError) as e:
        raise ValueError(f"{root}: meta/info.json is not a LeRobot v3 info file ({e})") from e
    episode_files = sorted((root / "meta" / "episodes").glob("*/*.parquet"))
    stats_path = root / "meta" / "stats.json"
    if not episode_files or not stats_path.is_file() or not (root / "meta" / "tasks.parquet").is_file():
        raise ValueError(
            f"{root} is not a complete LeRobot v3 dataset: meta/episodes/, meta/stats.json or meta/tasks.parquet "
            "is missing"
        )
    if fps != REQUIRED_FPS:
        raise ValueError(
            f"{root} is recorded at {fps} fps; the trainer's windows (memory stride, 54-step chunks) assume "
            f"{REQUIRED_FPS} fps: convert it again with `vtam convert --fps {REQUIRED_FPS}`"
        )
    missing = []
    for view in needed_views(config):
        if features.get(image_key(view), {}).get("dtype") != "video":
            missing.append(image_key(view))
    expected = {STATE_KEY: STATE_DIM, ACTION_KEY: ACTION_DIM}
    if config.data.use_force:
        expected[FORCE_KEY] = FORCE_DIM
    missing += [key for key in expected if key not in features]
    if missing:
        why = []
        if any("tactile" in k for k in missing):
            why.append("the tactile view is needed by this preset (use vision-only to train without it)")
        if FORCE_KEY in missing:
            why.append("data.use_force needs the virtual force (use --data.no-use-force to train without it)")
        raise ValueError(
            f"dataset {root} lacks {', '.join(missing)}" + (f": {'; '.join(why)}" if why else "")
        )
    for key, dim in expected.items():
        shape = tuple(features[key].get("shape", ()))
        if shape != (dim,):
            hint = " (convert with --action-space joint)" if key == ACTION_KEY else ""
            raise ValueError(f"dataset {root}: {key} has shape {shape}, the trainer needs ({dim},){hint}")
    stats = json.loads(stats_path.read_text(encoding="utf-8"))
    for key in expected:
        if "mean" not in stats.get(key, {}) or "std" not in stats.get(key, {}):
            raise ValueError(f"dataset {root}: meta/stats.json has no mean/std for {key}")
    table = pq.read_table(episode_files, columns=["episode_index", "dataset_from_index", "dataset_to_index"])
    rows = sorted(table.to_pylist(), key=lambda r: r["episode_index"])
    bounds = [(int(r["dataset_from_index"]), int(r["dataset_to_index"])) for r in rows]
    span = window_span(config)
    longest = max((b - a for a, b in bounds), default=0)
    if longest < span:
        raise ValueError(
            f"dataset {root}: its longest episode has {longest} frames, fewer than one training window needs "
            f"({span}: {config.data.memory_frames} memory frames {config.data.memory_stride} apart + a "
            f"{config.data.action_horizon}-step chunk); record longer episodes or shorten the windows"
        )
    tasks_frame = pd.read_parquet(root / "meta" / "tasks.parquet")
    tasks = [str(t) for t in tasks_frame.sort_values("task_index").index]
    return DatasetInfo(root, fps, sum(b - a for a, b in bounds), features, bounds, tasks, stats)


def dataset_fingerprint(root: Path) -> str:
    """sha256 over meta/info.json, the episode and task tables, and the size + mtime of every data/video file.

    Cheap (no frame read) and changes whenever lerobot writes or a conversion extends the dataset.
    """
    root = Path(root)
    digest = hashlib.sha256()
    metas = [root / "meta" / "info.json", root / "meta" / "tasks.parquet"]
    metas += sorted((root / "meta" / "episodes").glob("*/*.parquet"))
    for path in metas:
        digest.update(str(path.relative_to(root)).encode())
        digest.update(path.read_bytes())
    for tree in ("data", "videos"):
        for path in sorted((root / tree).rglob("*")):
            if path.is_file():
                st = path.stat()
                digest.update(f"{path.relative_to(root)}:{st.st_size}:{st.st_mtime_ns}".encode())
    return digest.hexdigest()


# ---- normalisation ----------------------------------------------------------------------------------------


class Normalizer:
    """Per-dimension mean/std normalisation of state (16), action (7) and virtual force (3).

    Names are "state", "action", "force". Constant dimensions (std ~ 0) are divided by `eps` instead, so
    they map to 0 rather than to inf. Stored in every checkpoint with `to_dict()` (plain JSON).
    """

    def __init__(self, stats: dict[str, tuple[list[float], list[float]]], *, eps: float = 1e-4) -> None:
        self.eps = float(eps)
        self.mean = {k: torch.tensor(m, dtype=torch.float32) for k, (m, _) in stats.items()}
        self.std = {
            k: torch.tensor(s, dtype=torch.float32).clamp_min(self.eps) for k, (_, s) in stats.items()
        }

    @classmethod
    def from_dataset(cls, info: DatasetInfo) -> Normalizer:
        stats = {
            name: (list(info.stats[key]["mean"]), list(info.stats[key]["std"]))
            for name, key in NORMALIZED.items()
            if key in info.stats
        }
        return cls(stats)

    def normalize(self, name: str, x: torch.Tensor) -> torch.Tensor:
        """(..., D) raw values -> (..., D) normalised."""
        return (x - self.mean[name].to(x)) / self.std[name].to(x)

    def denormalize(self, name: str, x: torch.Tensor) -> torch.Tensor:
        """(..., D) normalised values -> (..., D) in the dataset's units."""
        return x * self.std[name].to(x) + self.mean[name].to(x)

    def to_dict(self) -> dict[str, Any]:
        """JSON-safe: ``{lerobot feature key: {"mean": [...], "std": [...], "eps": float}}``."""
        return {
            NORMALIZED[name]: {
                "mean": self.mean[name].tolist(),
                "std": self.std[name].tolist(),
                "eps": self.eps,
            }
            for name in self.mean
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Normalizer:
        names = {key: name for name, key in NORMALIZED.items()}
        unknown = sorted(set(data) - set(names))
        if unknown:
            raise ValueError(
                f"normaliser statistics for unknown features {unknown}; expected {sorted(names)}"
            )
        eps = {float(v.get("eps", 1e-4)) for v in data.values()}
        return cls({names[k]: (v["mean"], v["std"]) for k, v in data.items()}, eps=min(eps, default=1e-4))


# ---- captions ---------------------------------------------------------------------------------------------


class CaptionCache:
    """One caption embedding (caption_tokens, caption_channels) + mask (caption_tokens,) per task string.

    Computed once and stored as ``cache_dir/captions/<key>.safetensors``, the key hashing the task, the caption
    shape and what made the embedding. With ``config.text_encoder`` (a local T5 folder, `train.text`) that is
    the encoder's fingerprint, so another encoder never reuses these embeddings; the encoder is loaded only
    when some task is not cached yet, on `device`, and freed as soon as the missing tasks are encoded.

    Without a text encoder the embedding is a *stand-in*: standard-normal values seeded from the task string
    (every token valid), so the policy is conditioned on task identity, not on language.
    """

    STANDIN = "standin-v1"
    ENCODED = "t5-v1"

    def __init__(
        self, config: TrainConfig, cache_dir: Path, *, device: str | torch.device | None = None
    ) -> None:
        from train.text import inspect_text_encoder

        self.tokens = config.model.caption_tokens
        self.channels = config.model.caption_channels
        self.dir = Path(cache_dir) / "captions"
        # checked here, before any compute: a wrong folder or width fails with the fix in the message
        self.encoder = (
            None
            if config.text_encoder is None
            else inspect_text_encoder(config.text_encoder, channels=self.channels)
        )
        self.device = device or ("cuda" if torch.cuda.is_available() else "cpu")
        self.computed = 0  # embeddings computed (not read back) by this instance: for tests and logs
        self._memory: dict[str, tuple[torch.Tensor, torch.Tensor]] = {}

    @property
    def kind(self) -> str:
        return self.STANDIN if self.encoder is None else f"{self.ENCODED}:{self.encoder.fingerprint}"

    def path(self, task: str) -> Path:
        key = hashlib.sha256(f"{self.kind}:{self.tokens}:{self.channels}:{task}".encode()).hexdigest()[:32]
        return self.dir / f"{key}.safetensors"

    def get(self, task: str) -> tuple[torch.Tensor, torch.Tensor]:
        """(caption (L, C) float32, mask (L,) bool) of `task`, from memory, disk, or computed and stored."""
        return self.get_many([task])[0]

    def get_many(self, tasks: list[str]) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """`get` for several tasks; those not cached are computed together (one encoder load at most)."""
        from safetensors.torch import load_file, save_file

        missing = []
        for task in dict.fromkeys(tasks):
            if task in self._memory:
                continue
            path = self.path(task)
            if path.is_file():
                tensors = load_file(path)
                self._memory[task] = (tensors["caption"], tensors["mask"].bool())
            else:
                missing.append(task)
        if missing:
            captions, masks = self._compute(missing)
            self.dir.mkdir(parents=True, exist_ok=True)
            for task, caption, mask in zip(missing, captions, masks, strict=True):
                path = self.path(task)
                tmp = path.with_suffix(f".tmp-{os.getpid()}")
                metadata = {"task": task, "kind": self.kind}
                if self.encoder is not None:
                    metadata["encoder"] = str(self.encoder.path)
                save_file({"caption": caption, "mask": mask.to(torch.uint8)}, tmp, metadata=metadata)
                os.replace(tmp, path)
                self._memory[task] = (caption, mask)
            self.computed += len(missing)
        return [self._memory[task] for task in tasks]

    def _compute(self, tasks: list[str]) -> tuple[torch.Tensor, torch.Tensor]:
        """(N, L, C) float32 captions and (N, L) bool masks for `tasks`."""
        if self.encoder is None:
            captions = []
            for task in tasks:
                seed = int.from_bytes(hashlib.sha256(task.encode()).digest()[:8], "little")
                generator = torch.Generator().manual_seed(seed)
                captions.append(torch.randn(self.tokens, self.channels, generator=generator))
            return torch.stack(captions), torch.ones(len(tasks), self.tokens, dtype=torch.bool)
        from train import text

        logger.info("encoding %d task captions with %s", len(tasks), self.encoder.model)
        with text.load_text_encoder(
            self.encoder.path, tokens=self.tokens, channels=self.channels, device=self.device
        ) as encoder:
            return encoder.encode(tasks)


# ---- frames -----------------------------------------------------------------------------------------------


def resize_frames(frames: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """(N, 3, H, W) float in [0, 1] or uint8 -> (N, 3, height, width) uint8 (antialiased bilinear, no crop).

    Quantised to uint8 so the cached and the on-the-fly paths see the same pixels.
    """
    x = frames.float() / 255.0 if frames.dtype == torch.uint8 else frames.float()
    if x.shape[-2:] != (height, width):
        x = F.interpolate(x, size=(height, width), mode="bilinear", antialias=True, align_corners=False)
    return (x.clamp(0, 1) * 255.0).round().to(torch.uint8)


def random_shift(latents: torch.Tensor, cells: int) -> torch.Tensor:
    """(C, T, h, w) latents shifted by up to `cells` latent cells each way, edge-padded (DrQ's random shift on the
    latent grid: a random crop that keeps the size), the same shift for every frame."""
    c, t, h, w = latents.shape
    padded = F.pad(latents.reshape(c * t, 1, h, w), (cells,) * 4, mode="replicate").reshape(
        c, t, h + 2 * cells, -1
    )
    dy, dx = (int(v) for v in torch.randint(0, 2 * cells + 1, (2,)))
    return padded[:, :, dy : dy + h, dx : dx + w].contiguous()


def to_vae_range(frames: torch.Tensor) -> torch.Tensor:
    """uint8 frames -> float in [-1, 1]."""
    return frames.float() / 127.5 - 1.0


class _Windows:
    """LeRobot's window semantics on in-memory index arrays: offsets clamped to the episode, with pad masks."""

    def __init__(self, config: TrainConfig, fps: int) -> None:
        from lerobot.datasets.feature_utils import check_delta_timestamps, get_delta_indices

        d = config.data
        self.delta_timestamps = {
            "memory": [-k * d.memory_stride / fps for k in range(d.memory_frames, 0, -1)],
            "future": [k * d.frame_stride / fps for k in range(d.future_frames)],
            "action": [k / fps for k in range(d.action_horizon)],
            "state": [k / fps for k in range(d.action_horizon + 1)],  # [now, future_state...]
        }
        check_delta_timestamps(self.delta_timestamps, fps, tolerance_s=1e-4)
        self.delta = {
            k: np.asarray(v, dtype=np.int64) for k, v in get_delta_indices(self.delta_timestamps, fps).items()
        }

    def query(self, key: str, index: int, start: int, stop: int) -> tuple[np.ndarray, np.ndarray]:
        """(absolute indices clamped to [start, stop), is_pad) of window `key` around frame `index`."""
        raw = index + self.delta[key]
        return np.clip(raw, start, stop - 1), (raw < start) | (raw >= stop)


# ---- latent cache -----------------------------------------------------------------------------------------


class LatentCache:
    """VAE latents of every frame of every needed view, built once per key and memory-mapped (see module doc).

    `build()` reuses a complete cache or builds one; `built` says whether this instance built it and
    `build_seconds` how long it took.
    """

    def __init__(self, config: TrainConfig, info: DatasetInfo, cache_dir: Path, vae: VideoVAE) -> None:
        self.config, self.info, self.vae = config, info, vae
        self.views = needed_views(config)
        d = config.data
        spec = {
            "format": CACHE_FORMAT,
            "dataset": dataset_fingerprint(info.root),
            "vae": vae.fingerprint(),
            "views": list(self.views),
            "size": [d.height, d.width],
            "future_frames": d.future_frames,
            "frame_stride": d.frame_stride,
            "jitter": [d.jitter_copies, *d.color_jitter] if d.jitter_copies else None,
        }
        self.spec = spec
        self.key = hashlib.sha256(json.dumps(spec, sort_keys=True).encode()).hexdigest()[:24]
        self.parent = Path(cache_dir) / "latents"
        self.dir = self.parent / self.key
        self.built = False
        self.build_seconds = 0.0
        self._arrays: dict[str, np.ndarray] = {}

    @property
    def complete(self) -> bool:
        return (self.dir / "manifest.json").is_file()

    def build(self, *, log: Callable[[str], None] | None = None) -> LatentCache:
        """Build the cache unless a complete one exists; returns self."""
        if self.complete:
            return self
        t0 = time.perf_counter()
        self.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.parent / f".{self.key}.tmp-{os.getpid()}"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir()
        try:
            self._encode_all(tmp, log)
            manifest = {**self.spec, "root": str(self.info.root.resolve()), "frames": self.info.total_frames}
            (tmp / "manifest.json").write_text(json.dumps(manifest, indent=1))
            try:
                os.rename(tmp, self.dir)
            except OSError:
                if not self.complete:  # else another process finished the same cache first: use theirs
                    raise
                shutil.rmtree(tmp, ignore_errors=True)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        self._prune_stale()
        self.built = True
        self.build_seconds = time.perf_counter() - t0
        return self

    def _prune_stale(self) -> None:
        """Remove caches of the same dataset folder built under another key (older dataset/VAE/preset)."""
        root = str(self.info.root.resolve())
        for other in self.parent.iterdir():
            if other == self.dir or not (other / "manifest.json").is_file():
                continue
            try:
                manifest = json.loads((other / "manifest.json").read_text())
            except ValueError:
                continue
            # Same folder and windows: only the dataset's content or the VAE differ, so it can never be hit again.
            same_windows = all(
                manifest.get(k) == self.spec[k]
                for k in ("format", "views", "size", "future_frames", "frame_stride")
            )
            if manifest.get("root") == root and same_windows:
                logger.info("removing stale latent cache %s", other)
                shutil.rmtree(other, ignore_errors=True)

    def _encode_all(self, out: Path, log: Callable[[str], None] | None) -> None:
        d, vae, info = self.config.data, self.vae, self.info
        c, s = vae.latent_channels, vae.spatial_compression
        h, w = d.height // s, d.width // s
        tc = vae.latent_frames(d.future_frames)
        n = info.total_frames
        windows = _Windows(self.config, info.fps)
        batch = 32
        for view in self.views:
            copies = 1 + (d.jitter_copies if view in JITTERED_VIEWS else 0)
            frame_lat = np.lib.format.open_memmap(
                out / f"frame_{view}.npy", "w+", np.float16, (copies, n, c, h, w)
            )
            chunk_lat = np.lib.format.open_memmap(
                out / f"chunk_{view}.npy", "w+", np.float16, (copies, n, c, tc, h, w)
            )
            for ep, plain in episode_frames(info, view, d.height, d.width):
                start, stop = int(ep["dataset_from_index"]), int(ep["dataset_to_index"])
                for copy in range(copies):
                    # copy 0 is the plain view; copy k one colour-jitter draw for the whole episode, so every
                    # frame a sample reads from it shares that draw (GE-Act draws once per clip)
                    pixels = (
                        plain
                        if copy == 0
                        else jitter(plain, d.color_jitter, seed=(ep["episode_index"], copy))
                    )
                    for a in range(0, stop - start, batch):
                        clips = to_vae_range(pixels[a : a + batch]).unsqueeze(2)  # (b, 3, 1, H, W)
                        frame_lat[copy, start + a : start + a + len(clips)] = vae.encode(clips)[
                            :, :, 0
                        ].numpy()
                    for a in range(start, stop, batch):
                        starts = range(a, min(stop, a + batch))
                        rows = np.stack([windows.query("future", t, start, stop)[0] - start for t in starts])
                        clips = to_vae_range(pixels[torch.from_numpy(rows)]).permute(
                            0, 2, 1, 3, 4
                        )  # (b, 3, F, H, W)
                        chunk_lat[copy, a : a + len(rows)] = vae.encode(clips).numpy()
                if log is not None:
                    log(f"latent cache: {view} episode {ep['episode_index']} ({stop - start} frames)")
            frame_lat.flush()
            chunk_lat.flush()
            del frame_lat, chunk_lat

    def array(self, kind: str, view: str) -> np.ndarray:
        """The memory-mapped latents: kind "frame" (K, N, C, h, w) or "chunk" (K, N, C, Tc, h, w), float16, where
        copy 0 of K is the plain view and the others colour-jittered ones (camera views, data.jitter_copies)."""
        name = f"{kind}_{view}"
        if name not in self._arrays:
            self._arrays[name] = np.load(self.dir / f"{name}.npy", mmap_mode="r")
        return self._arrays[name]

    def __getstate__(self) -> dict[str, Any]:
        # Each dataloader worker maps the files itself (a pickled memmap would copy the whole array) and
        # reads only: the VAE's weights stay in the main process.
        return {**self.__dict__, "_arrays": {}, "vae": None}


def _numeric_columns(root: Path, columns: list[str]) -> dict[str, np.ndarray]:
    """Whole-dataset columns from the data parquet files, ordered by the absolute frame index."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    files = sorted((root / "data").glob("*/*.parquet"))
    table = pq.read_table(files, columns=["index", *columns])
    order = np.argsort(table.column("index").to_numpy())
    out = {}
    for name in columns:
        column = table.column(name).combine_chunks()
        if isinstance(column.type, pa.FixedSizeListType):
            values = column.flatten().to_numpy().reshape(len(column), column.type.list_size)
        else:
            values = column.to_numpy()
        out[name] = values[order]
    return out


def episode_frames(
    info: DatasetInfo, view: str, height: int, width: int, *, only: Collection[int] | None = None
) -> Iterator[tuple[dict[str, Any], torch.Tensor]]:
    """(episode row, its frames (E, 3, height, width) uint8) for every episode of `view` (or those whose
    episode_index is in `only`), in episode order.

    Each episode is decoded once, sequentially, in slices (bounded memory for the decoder)."""
    import pyarrow.parquet as pq
    from lerobot.datasets.video_utils import decode_video_frames

    episodes = pq.read_table(sorted((info.root / "meta" / "episodes").glob("*/*.parquet"))).to_pylist()
    episodes.sort(key=lambda r: r["episode_index"])
    timestamps = _numeric_columns(info.root, ["timestamp"])["timestamp"]
    video_path = str(json.loads((info.root / "meta" / "info.json").read_text())["video_path"])
    key = image_key(view)
    for ep in episodes:
        if only is not None and ep["episode_index"] not in only:
            continue
        start, stop = int(ep["dataset_from_index"]), int(ep["dataset_to_index"])
        path = info.root / video_path.format(
            video_key=key,
            chunk_index=int(ep[f"videos/{key}/chunk_index"]),
            file_index=int(ep[f"videos/{key}/file_index"]),
        )
        offset = float(ep[f"videos/{key}/from_timestamp"])
        resized = []
        for a in range(start, stop, 128):
            ts = [offset + float(t) for t in timestamps[a : min(stop, a + 128)]]
            frames = decode_video_frames(path, ts, tolerance_s=1e-4, return_uint8=True)
            resized.append(resize_frames(frames, height, width))
        yield ep, torch.cat(resized)


def jitter(
    frames: torch.Tensor, strength: tuple[float, float, float, float], *, seed: tuple[int, int]
) -> torch.Tensor:
    """(N, 3, H, W) uint8 frames with one colour-jitter draw applied to all of them (torchvision's ColorJitter:
    brightness, contrast, saturation, hue), drawn from a generator seeded by `seed`: reproducible per cache."""
    from torchvision.transforms import ColorJitter

    generator = torch.Generator().manual_seed(seed[0] * 1_000_003 + seed[1])
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(torch.randint(0, 2**62, (1,), generator=generator)))
        # one draw of the factors and their order, applied to the whole stack (N frames as a batch)
        return ColorJitter(*strength)(frames)


# ---- the dataset ------------------------------------------------------------------------------------------


class TrainingDataset(Dataset[dict[str, torch.Tensor]]):
    """One sample per dataset frame. Items (all float32 unless noted, normalised):

    * ``latents`` (V, C, T, h, w): memory latent frames then the future chunk's, T = M + 1 + (F - 1) / t
    * ``cond_mask`` (T,) bool: memory frames and the chunk's first latent frame (the current observation)
    * ``caption`` (L, caption_channels), ``caption_mask`` (L,) bool
    * ``state`` (16,), ``actions`` (H, 7), ``force`` (H, 3) (zeros without ``use_force``), ``future_state`` (H, 16)
    * ``action_pad`` (H,) bool: steps past the episode's end (their values repeat the last frame's)
    * with late fusion, ``tactile_latents`` (C, T, h, w) and ``tactile`` (L_t, C): the observed (cond_mask)
      tactile latent frames as tokens, L_t = (M + 1) h w, what `train.model` feeds the action expert

    With `cache` the latents are read from it; without, frames are decoded by lerobot and encoded by `vae`.
    """

    def __init__(
        self,
        config: TrainConfig,
        info: DatasetInfo,
        normalizer: Normalizer,
        captions: CaptionCache,
        *,
        cache: LatentCache | None = None,
        vae: VideoVAE | None = None,
    ) -> None:
        if cache is None and vae is None:
            raise ValueError("TrainingDataset needs a LatentCache or a VideoVAE to encode frames")
        if cache is not None and not cache.complete:
            raise ValueError("the LatentCache is not built: call cache.build() first")
        self.config, self.info, self.normalizer, self.cache, self.vae = config, info, normalizer, cache, vae
        self.windows = _Windows(config, info.fps)
        keys = [STATE_KEY, ACTION_KEY, "episode_index", "task_index"]
        if config.data.use_force:
            keys.append(FORCE_KEY)
        columns = _numeric_columns(info.root, keys)
        self.state = torch.from_numpy(columns[STATE_KEY].astype(np.float32))
        self.action = torch.from_numpy(columns[ACTION_KEY].astype(np.float32))
        self.force = (
            torch.from_numpy(columns[FORCE_KEY].astype(np.float32))
            if config.data.use_force
            else torch.zeros(len(self.state), FORCE_DIM)
        )
        self.episode = columns["episode_index"].astype(np.int64)
        self.task = columns["task_index"].astype(np.int64)
        self.captions = captions.get_many(info.tasks)  # computed once, before any worker starts
        self.views = tuple(config.data.views)
        self._lerobot: Any = None

    def __len__(self) -> int:
        return len(self.state)

    def _bounds(self, index: int) -> tuple[int, int]:
        return self.info.episode_bounds[int(self.episode[index])]

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        start, stop = self._bounds(index)
        tc = 1 + (self.config.data.future_frames - 1) // self.config.model.temporal_compression
        m = self.config.data.memory_frames
        views = needed_views(self.config)
        per_view = (
            self._cached_latents(index, start, stop, views) if self.cache else self._encoded(index, views)
        )
        if self.config.data.latent_shift:
            per_view = {view: random_shift(z, self.config.data.latent_shift) for view, z in per_view.items()}
        state_idx, _ = self.windows.query("state", index, start, stop)
        action_idx, action_pad = self.windows.query("action", index, start, stop)
        caption, caption_mask = self.captions[int(self.task[index])]
        n = self.normalizer
        item = {
            "latents": torch.stack([per_view[v] for v in self.views]),
            "cond_mask": torch.arange(m + tc) < m + 1,
            "caption": caption,
            "caption_mask": caption_mask,
            "state": n.normalize("state", self.state[index]),
            "actions": n.normalize("action", self.action[action_idx]),
            "force": n.normalize("force", self.force[action_idx])
            if self.config.data.use_force
            else self.force[action_idx],
            "future_state": n.normalize("state", self.state[state_idx[1:]]),
            "action_pad": torch.from_numpy(action_pad),
        }
        if self.config.data.tactile_at_action_head:
            tactile = per_view["tactile"]  # (C, T, h, w)
            item["tactile_latents"] = tactile
            # The action head's tokens: only the observed latent frames (memory + current), since the future
            # tactile frames are unknown at inference. (C, M+1, h, w) -> (L_t = (M+1) h w, C)
            item["tactile"] = tactile[:, item["cond_mask"]].flatten(1).T.contiguous()
        return item

    def _cached_latents(
        self, index: int, start: int, stop: int, views: tuple[str, ...]
    ) -> dict[str, torch.Tensor]:
        assert self.cache is not None
        memory_idx, _ = self.windows.query("memory", index, start, stop)
        out = {}
        for view in views:
            frames, chunks = self.cache.array("frame", view), self.cache.array("chunk", view)
            # one copy for the whole sample (its memory frames and chunk share a jitter draw); a copy per view
            copy = int(torch.randint(len(frames), ())) if len(frames) > 1 else 0
            memory = torch.from_numpy(np.asarray(frames[copy, memory_idx], dtype=np.float32))
            chunk = torch.from_numpy(np.asarray(chunks[copy, index], dtype=np.float32))
            out[view] = torch.cat([memory.permute(1, 0, 2, 3), chunk], dim=1)  # (C, M + Tc, h, w)
        return out

    def _encoded(self, index: int, views: tuple[str, ...]) -> dict[str, torch.Tensor]:
        """Decode the windows with lerobot and encode them (the slow path without a cache)."""
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        assert self.vae is not None
        d, w = self.config.data, self.windows
        if self._lerobot is None:  # opened lazily: once per dataloader worker
            frames_ts = w.delta_timestamps["memory"] + w.delta_timestamps["future"]
            self._lerobot = LeRobotDataset(
                f"local/{self.info.root.name}",
                root=self.info.root,
                delta_timestamps={image_key(v): frames_ts for v in views},
            )
        raw = self._lerobot[index]
        m = d.memory_frames
        out = {}
        for view in views:
            resized = resize_frames(raw[image_key(view)], d.height, d.width)  # (M + F, 3, H, W) uint8
            if d.jitter_copies and view in JITTERED_VIEWS and torch.rand(()) * (1 + d.jitter_copies) >= 1:
                # as the cache: plain with probability 1 / (1 + copies), else one draw for the whole window
                resized = jitter(resized, d.color_jitter, seed=(index, int(torch.randint(2**30, ()))))
            pixels = to_vae_range(resized)
            clip = pixels.permute(1, 0, 2, 3).unsqueeze(0)  # (1, 3, M + F, H, W)
            memory = self.vae.encode_frames(clip[:, :, :m])[0] if m else None
            chunk = self.vae.encode(clip[:, :, m:])[0]
            # Through float16, as the cache stores them, so both paths give the same numbers.
            latents = chunk if memory is None else torch.cat([memory, chunk], dim=1)
            out[view] = latents.half().float()
        return out


def build_dataloader(
    config: TrainConfig,
    root: Path,
    cache_dir: Path,
    *,
    shuffle: bool = True,
    vae: VideoVAE | None = None,
    log: Callable[[str], None] | None = None,
    device: str | torch.device | None = None,
) -> tuple[DataLoader[dict[str, torch.Tensor]], Normalizer]:
    """Check the dataset, build (or reuse) the caption and latent caches, and return the loader + normaliser.

    Batches stack the item keys of `TrainingDataset` with a leading batch dimension B = optim.batch_size.
    `device` runs the text encoder, if the config has one and some task's caption is not cached.
    """
    info = check_dataset(config, root)
    normalizer = Normalizer.from_dataset(info)
    captions = CaptionCache(config, cache_dir, device=device)
    vae = vae or load_vae(config)
    cache = LatentCache(config, info, cache_dir, vae).build(log=log) if config.data.latent_cache else None
    dataset = TrainingDataset(config, info, normalizer, captions, cache=cache, vae=None if cache else vae)
    loader = DataLoader(
        dataset,
        batch_size=config.optim.batch_size,
        shuffle=shuffle,
        drop_last=shuffle,  # training: equal batches; evaluation: every sample
        num_workers=config.data.workers,
        persistent_workers=config.data.workers > 0,
        # spawn, not fork: the trainer's process runs threads (torch, lerobot's decoders), and forking a
        # threaded process can deadlock the child
        multiprocessing_context="spawn" if config.data.workers > 0 else None,
    )
    return loader, normalizer

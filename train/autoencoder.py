"""The `cpu` preset's encoder: a small LTX-style video VAE trained on the dataset's own frames, before stage I.

No pretrained VAE can be downloaded here, and a randomly initialised one (the `tiny` preset's) maps frames to
latents that keep little of the scene. So `model.vae = "learned"` trains one first, on every needed view of
the dataset (one VAE for all views, as LTX-Video's serves all of GE's cameras):

    vtam train-vae --preset cpu --dataset DATA      # or let `vtam train --preset cpu` do it when it is missing

Training alternates 1-frame clips (how memory frames and the current frame are encoded) and clips of
`data.future_frames` frames `data.frame_stride` apart (the future chunk), both drawn at random from the training
episodes; the loss is the pixel MSE in [-1, 1] plus `autoencoder.kl_weight` x the posterior's KL to N(0, I).
Afterwards the latents' per-channel mean and std over the training frames become the VAE's
`latents_mean` / `latents_std`, so `VideoVAE.encode` hands the backbone latents of unit scale.

The result is cached like the latents, under ``cache_dir/vae/<key>/`` where the key hashes the dataset's
fingerprint, the views, the resolution, the windows and `autoencoder` (so both stages and every run on the same
data share it, and a changed dataset trains a new one). The folder is a diffusers folder (config.json +
diffusion_pytorch_model.safetensors, which `--vae-path` also accepts) with

    report.json           reconstruction error (MSE and PSNR per view) on the held-out episodes, steps, seconds
    reconstruction_<view>.png   held-out frames (top row) above their reconstructions (bottom row)

A build is written to a temporary folder and renamed into place when complete, as the latent cache is.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from train.config import TrainConfig
from train.data import DatasetInfo, _Windows, dataset_fingerprint, episode_frames, needed_views, to_vae_range
from train.vae import new_learned_vae

VAE_FORMAT = 1  # bump when what is trained or stored changes
PREVIEW_FRAMES = 6  # frames per reconstruction PNG


@dataclass(frozen=True)
class AutoencoderReport:
    """What `train_autoencoder` measured: the held-out reconstruction error per view."""

    folder: Path  # the trained VAE (a diffusers folder)
    mse: dict[str, float]  # per view, on [-1, 1] pixels of the held-out frames
    psnr_db: dict[str, float]  # per view, 10 log10(2^2 / mse)
    steps: int
    seconds: float  # training time (0 when the cached VAE was reused)
    trained: bool  # False: a complete cached one was found

    def summary(self) -> str:
        errors = ", ".join(f"{v} MSE {self.mse[v]:.4f} ({self.psnr_db[v]:.1f} dB)" for v in self.mse)
        what = (
            f"trained in {self.seconds:.0f} s ({self.steps} steps)" if self.trained else "found in the cache"
        )
        return f"learned VAE {what}: {self.folder}; held-out reconstruction: {errors}"


def autoencoder_folder(config: TrainConfig, info: DatasetInfo, cache_dir: Path) -> Path:
    """Where the learned VAE of this dataset and config lives (whether or not it is built yet)."""
    d = config.data
    spec = {
        "format": VAE_FORMAT,
        "dataset": dataset_fingerprint(info.root),
        "views": list(needed_views(config)),
        "size": [d.height, d.width],
        "future_frames": d.future_frames,
        "frame_stride": d.frame_stride,
        "latent_channels": config.model.latent_channels,
        "autoencoder": {k: getattr(config.autoencoder, k) for k in config.autoencoder.__dataclass_fields__},
    }
    if config.model.learned_vae_patch != 4:  # (the 16x VAEs trained before the option keep their keys)
        spec["patch"] = config.model.learned_vae_patch
    key = hashlib.sha256(json.dumps(spec, sort_keys=True, default=list).encode()).hexdigest()[:24]
    return Path(cache_dir) / "vae" / key


def train_autoencoder(
    config: TrainConfig,
    info: DatasetInfo,
    cache_dir: Path,
    *,
    log: Callable[[str], None] | None = None,
) -> AutoencoderReport:
    """Train the learned VAE on `info`'s frames unless a complete one is cached; returns its report."""
    folder = autoencoder_folder(config, info, cache_dir)
    if (folder / "report.json").is_file():
        report = json.loads((folder / "report.json").read_text())
        return AutoencoderReport(folder, report["mse"], report["psnr_db"], report["steps"], 0.0, False)
    say = log or (lambda line: None)
    if config.threads:
        torch.set_num_threads(config.threads)
    t0 = time.perf_counter()
    views = needed_views(config)
    d, a = config.data, config.autoencoder
    # every view's frames in memory, uint8: 64x64x3 is 12 KiB a frame, ~0.7 GB for an hour of three views
    frames: dict[str, list[torch.Tensor]] = {v: [] for v in views}
    for view in views:
        for _, pixels in episode_frames(info, view, d.height, d.width):
            frames[view].append(pixels)
    episodes = len(info.episode_bounds)
    held = min(a.holdout_episodes, episodes - 1)  # keep at least one episode to train on
    train_eps = list(range(episodes - held))
    test_eps = list(range(episodes - held, episodes)) or train_eps
    say(
        f"learned VAE: training on {len(train_eps)} episodes x {len(views)} views, "
        f"{len(test_eps) if held else 0} held out, {a.steps} steps"
    )

    model = new_learned_vae(config).train()
    optimizer = torch.optim.AdamW(model.parameters(), lr=a.lr, weight_decay=0.0)
    generator = torch.Generator().manual_seed(a.seed)
    offsets = _Windows(config, info.fps).delta["future"]
    for step in range(a.steps):
        clip_frames = offsets if step % 2 else np.zeros(1, dtype=np.int64)
        x = _sample_clips(frames, train_eps, clip_frames, a.batch_size, generator)
        posterior = model.encode(x).latent_dist
        recon = model.decode(posterior.sample(generator=None)).sample
        mse = torch.mean((recon - x) ** 2)
        kl = posterior.kl().mean() / math.prod(posterior.mean.shape[1:])
        loss = mse + a.kl_weight * kl
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        optimizer.step()
        if (step + 1) % max(1, a.steps // 10) == 0:
            say(f"learned VAE: step {step + 1}/{a.steps}, reconstruction MSE {float(mse.detach()):.4f}")

    model.eval()
    with torch.no_grad():
        _set_latent_statistics(model, frames, train_eps)
        mse_by_view, previews = _evaluate(model, frames, test_eps)
    seconds = time.perf_counter() - t0
    psnr = {v: 10 * math.log10(4.0 / max(m, 1e-12)) for v, m in mse_by_view.items()}
    tmp = folder.parent / f".{folder.name}.tmp-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        model.save_pretrained(tmp, safe_serialization=True)
        for view, image in previews.items():
            _write_png(tmp / f"reconstruction_{view}.png", image)
        report = {
            "mse": mse_by_view,
            "psnr_db": psnr,
            "steps": a.steps,
            "seconds": seconds,
            "held_out_episodes": held,
            "dataset": str(info.root.resolve()),
        }
        (tmp / "report.json").write_text(json.dumps(report, indent=1))
        try:
            os.rename(tmp, folder)
        except OSError:
            if not (folder / "report.json").is_file():
                raise
            shutil.rmtree(tmp, ignore_errors=True)  # another process finished the same VAE first: use theirs
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return AutoencoderReport(folder, mse_by_view, psnr, a.steps, seconds, True)


def _sample_clips(
    frames: dict[str, list[torch.Tensor]],
    episodes: list[int],
    offsets: np.ndarray,
    batch: int,
    generator: torch.Generator,
) -> torch.Tensor:
    """(batch, 3, F, H, W) clips in [-1, 1]: a random view, episode and start each, frames clamped to the episode."""
    views = list(frames)
    clips = []
    for _ in range(batch):
        view = views[int(torch.randint(len(views), (), generator=generator))]
        pixels = frames[view][episodes[int(torch.randint(len(episodes), (), generator=generator))]]
        start = int(torch.randint(len(pixels), (), generator=generator))
        rows = np.clip(start + offsets, 0, len(pixels) - 1)
        clips.append(pixels[torch.from_numpy(rows)])  # (F, 3, H, W)
    return to_vae_range(torch.stack(clips)).permute(0, 2, 1, 3, 4)


def _set_latent_statistics(model: Any, frames: dict[str, list[torch.Tensor]], episodes: list[int]) -> None:
    """latents_mean / latents_std from the posterior means of (up to 2048) training frames of every view."""
    sample = torch.cat([frames[v][e] for v in frames for e in episodes])
    picked = sample[torch.linspace(0, len(sample) - 1, min(2048, len(sample))).long()]
    z = torch.cat(
        [
            model.encode(to_vae_range(picked[i : i + 64]).unsqueeze(2)).latent_dist.mean
            for i in range(0, len(picked), 64)
        ]
    )  # (N, C, 1, h, w)
    model.latents_mean.copy_(z.mean(dim=(0, 2, 3, 4)))
    model.latents_std.copy_(z.std(dim=(0, 2, 3, 4)).clamp_min(1e-4))


def _evaluate(
    model: Any, frames: dict[str, list[torch.Tensor]], episodes: list[int]
) -> tuple[dict[str, float], dict[str, np.ndarray]]:
    """Per view: the MSE of 1-frame reconstructions of (up to 256) held-out frames, and a preview image
    (2 rows x PREVIEW_FRAMES: originals above reconstructions) as (2H, 6W, 3) uint8."""
    mse, previews = {}, {}
    for view, per_episode in frames.items():
        pixels = torch.cat([per_episode[e] for e in episodes])
        picked = pixels[torch.linspace(0, len(pixels) - 1, min(256, len(pixels))).long()]
        x = to_vae_range(picked).unsqueeze(2)
        recon = torch.cat([model(x[i : i + 64]).sample for i in range(0, len(x), 64)]).clamp(-1, 1)
        mse[view] = float(torch.mean((recon - x) ** 2))
        show = torch.linspace(0, len(x) - 1, PREVIEW_FRAMES).long()
        rows = [torch.cat(list(t[show, :, 0]), dim=-1) for t in (x, recon)]  # each (3, H, 6W)
        image = ((torch.cat(rows, dim=-2) + 1) * 127.5).round().clamp(0, 255).to(torch.uint8)
        previews[view] = image.permute(1, 2, 0).numpy()
    return mse, previews


def _write_png(path: Path, image: np.ndarray) -> None:
    from PIL import Image

    Image.fromarray(image).save(path)

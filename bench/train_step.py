"""Trainer step benchmarks on synthetic batches of a preset's shapes (no dataset needed).

    .venv/bin/python -m bench.train_step --preset tiny            # CPU: step time and peak memory
    .venv/bin/python -m bench.train_step --preset small
    .venv/bin/python -m bench.train_step --preset paper --batch 16 --steps 10   # on a GPU: the device benchmark

Per stage it reports the median step time (forward + backward + AdamW), samples/s, peak memory (CUDA
max_memory_allocated on a GPU, process RSS on the CPU) and, on a GPU, MFU against the card's bf16 peak
(dense-training FLOPs ~ 6 x trainable-parameter-equivalent x tokens is too crude for attention, so the
forward FLOPs are counted with torch.utils.flop_counter and tripled for the backward). Then the latency of
one policy chunk: the backbone once plus `--denoise-steps` expert steps. For a preset with the learned VAE
(`cpu`) it first times one step of the VAE's own training (train/autoencoder.py) on each clip length.

    .venv/bin/python -m bench.train_step --preset cpu --steps 10      # the figures the cpu preset was sized by

On a shared machine the medians move with the other load: the load average is printed with them.
"""

from __future__ import annotations

import os
import statistics
import time
from dataclasses import dataclass

import psutil
import torch
import tyro

from train.config import TrainConfig, preset
from train.model import VTAM

H100_BF16_PEAK = 989e12  # dense bf16 FLOP/s of an H100 SXM


@dataclass
class Args:
    preset: str = "tiny"
    batch: int | None = None  # default: the preset's batch size
    steps: int = 6  # timed steps per stage (after 2 warm-up steps)
    denoise_steps: int = 10
    threads: int | None = None  # torch CPU threads (default: the preset's `threads`, else torch's own)
    peak_flops: float = H100_BF16_PEAK  # for MFU on a GPU


def synthetic_batch(config: TrainConfig, batch: int, device: torch.device) -> dict[str, torch.Tensor]:
    d, m = config.data, config.model
    h, w = d.height // m.spatial_compression, d.width // m.spatial_compression
    t = d.memory_frames + 1 + (d.future_frames - 1) // m.temporal_compression
    views = len(d.views)
    out = {
        "latents": torch.randn(batch, views, m.latent_channels, t, h, w),
        "cond_mask": (torch.arange(t) < d.memory_frames + 1).expand(batch, t).clone(),
        "caption": torch.randn(batch, m.caption_tokens, m.caption_channels),
        "caption_mask": torch.ones(batch, m.caption_tokens, dtype=torch.bool),
        "state": torch.randn(batch, 16),
        "actions": torch.randn(batch, d.action_horizon, 7),
        "force": torch.randn(batch, d.action_horizon, 3),
        "future_state": torch.randn(batch, d.action_horizon, 16),
        "action_pad": torch.zeros(batch, d.action_horizon, dtype=torch.bool),
    }
    if d.tactile_at_action_head:
        out["tactile"] = torch.randn(batch, (d.memory_frames + 1) * h * w, m.latent_channels)
    return {k: v.to(device) for k, v in out.items()}


def autoencoder_steps(config: TrainConfig, steps: int) -> None:
    """Median time of one training step of the learned VAE, on 1-frame clips and on future-chunk clips."""
    from train.vae import new_learned_vae

    model = new_learned_vae(config).train()
    optimizer = torch.optim.AdamW(model.parameters(), lr=config.autoencoder.lr)
    d, batch = config.data, config.autoencoder.batch_size
    params = sum(p.numel() for p in model.parameters()) / 1e6
    for frames in (1, d.future_frames):
        x = torch.rand(batch, 3, frames, d.height, d.width) * 2 - 1
        times = []
        for i in range(steps + 1):
            t0 = time.perf_counter()
            posterior = model.encode(x).latent_dist
            loss = (
                torch.mean((model.decode(posterior.sample()).sample - x) ** 2) + posterior.kl().mean() * 1e-9
            )
            loss.backward()
            optimizer.step()
            optimizer.zero_grad(set_to_none=True)
            if i:
                times.append(time.perf_counter() - t0)
        print(
            f"learned VAE ({params:.2f} M): median step {statistics.median(times) * 1e3:.0f} ms on {batch} clips "
            f"of {frames} frame(s) at {d.height}x{d.width}",
            flush=True,
        )


def main(args: Args) -> None:
    config = preset(args.preset)
    cuda = torch.cuda.is_available()
    device = torch.device("cuda" if cuda else "cpu")
    batch = args.batch or config.optim.batch_size
    dtype = torch.bfloat16 if cuda else torch.float32
    threads = args.threads if args.threads is not None else config.threads
    if threads and not cuda:
        torch.set_num_threads(threads)  # as `vtam train` runs the preset
    print(
        f"preset {args.preset}, batch {batch}, {device}, {dtype}, {torch.get_num_threads()} threads, "
        f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs"
    )
    if config.model.vae == "learned":
        autoencoder_steps(config, args.steps)
    model = VTAM(config).to(device)
    data = synthetic_batch(config, batch, device)
    proc = psutil.Process()
    for stage in (1, 2):
        model.freeze_for(stage)
        params = [p for p in model.trainable_parameters(stage) if p.requires_grad]
        optimizer = torch.optim.AdamW(params, lr=1e-4, betas=(0.9, 0.95), weight_decay=1e-5)
        loss_fn = model.stage1_loss if stage == 1 else model.stage2_loss
        if cuda:
            torch.cuda.reset_peak_memory_stats()
        times = []
        peak_rss = 0
        for i in range(args.steps + 2):
            if cuda:
                torch.cuda.synchronize()
            t0 = time.perf_counter()
            with torch.autocast(device.type, dtype=dtype, enabled=cuda):
                loss = loss_fn(data)["loss"]
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, 1.0)
            optimizer.step()
            optimizer.zero_grad(set_to_none=True)
            if cuda:
                torch.cuda.synchronize()
            if i >= 2:
                times.append(time.perf_counter() - t0)
            peak_rss = max(peak_rss, proc.memory_info().rss)
        step = statistics.median(times)
        memory = torch.cuda.max_memory_allocated() / 2**30 if cuda else peak_rss / 2**30
        line = (
            f"stage {stage}: {sum(p.numel() for p in params) / 1e6:.2f} M trainable, median step {step * 1e3:.1f} ms, "
            f"{batch / step:.1f} samples/s, peak {'GPU' if cuda else 'RSS'} {memory:.2f} GiB"
        )
        if cuda:
            from torch.utils.flop_counter import FlopCounterMode

            with FlopCounterMode(display=False) as counter, torch.autocast("cuda", dtype=dtype):
                loss_fn(data)["loss"]
            flops = 3 * counter.get_total_flops()  # forward + ~2x for the backward
            line += f", MFU {flops / step / args.peak_flops:.1%}"
        print(line, flush=True)
        optimizer.zero_grad(set_to_none=True)
        del optimizer
    model.eval()
    latencies = []
    with torch.no_grad(), torch.autocast(device.type, dtype=dtype, enabled=cuda):
        one = {k: v[:1] for k, v in data.items()}
        for i in range(5):
            if cuda:
                torch.cuda.synchronize()
            t0 = time.perf_counter()
            model.predict_chunk(one, steps=args.denoise_steps)
            if cuda:
                torch.cuda.synchronize()
            if i >= 1:
                latencies.append(time.perf_counter() - t0)
    print(
        f"inference: median {statistics.median(latencies) * 1e3:.1f} ms per {config.data.action_horizon}-step "
        f"chunk (backbone once + {args.denoise_steps} expert steps, batch 1)"
    )


if __name__ == "__main__":
    main(tyro.cli(Args))

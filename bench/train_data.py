"""Training-data throughput: items per second of the trainer's dataloader with and without the latent cache.

    .venv/bin/python -m bench.train_data --dataset PATH              # the tiny preset (CPU)
    .venv/bin/python -m bench.train_data --dataset PATH --preset small --vae-path VAE_DIR
    .venv/bin/python -m bench.train_data --dataset PATH --preset cpu --cache-dir DATA/../.vtam-cache  # its VAE

Prints the cache build time and size (a fresh cache folder unless --cache-dir is given), the reuse time, then
items/s through `build_dataloader` with the cache, and with `data.latent_cache = False` (lerobot decodes the
windows' video frames and the VAE encodes them per sample).
"""

from __future__ import annotations

import dataclasses
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import tyro

from train.config import preset
from train.data import LatentCache, build_dataloader, check_dataset
from train.vae import load_vae


@dataclass
class Args:
    dataset: Path  # a LeRobot dataset made by `vtam convert`
    preset: str = "tiny"
    vae_path: Path | None = None  # for presets with the LTX VAE
    cache_dir: Path | None = None  # default: a fresh temporary folder (so the build is timed)
    items: int = 64  # items to time per mode
    workers: int | None = None  # dataloader workers (default: the preset's)


def folder_bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def items_per_second(config: object, dataset: Path, cache_dir: Path, items: int, vae: object) -> float:
    loader, _ = build_dataloader(config, dataset, cache_dir, shuffle=True, vae=vae)  # type: ignore[arg-type]
    batches = iter(loader)
    next(batches)  # worker start-up and first-touch costs are not throughput
    seen, t0 = 0, time.perf_counter()
    while seen < items:
        try:
            batch = next(batches)
        except StopIteration:
            batches = iter(loader)
            continue
        seen += int(batch["state"].shape[0])
    return seen / (time.perf_counter() - t0)


def main(args: Args) -> None:
    config = dataclasses.replace(preset(args.preset), dataset=args.dataset, vae_path=args.vae_path)
    if args.workers is not None:
        config = dataclasses.replace(config, data=dataclasses.replace(config.data, workers=args.workers))
    with tempfile.TemporaryDirectory(prefix="vtam-bench-train-data-") as tmp:
        cache_dir = args.cache_dir or Path(tmp)
        info = check_dataset(config, args.dataset)
        if config.model.vae == "learned" and config.vae_path is None:
            from train.autoencoder import train_autoencoder

            report = train_autoencoder(config, info, cache_dir, log=print)  # found, or trained (timed apart)
            print(report.summary())
            config = dataclasses.replace(config, vae_path=report.folder)
        vae = load_vae(config)
        print(
            f"{args.dataset}: {info.total_frames} frames, {len(info.episode_bounds)} episodes; preset "
            f"{args.preset} ({config.data.height}x{config.data.width}, views {', '.join(config.data.views)}, "
            f"batch {config.optim.batch_size}, workers {config.data.workers})"
        )
        cache = LatentCache(config, info, cache_dir, vae).build()
        size = folder_bytes(cache.dir)
        rate = f" ({info.total_frames / cache.build_seconds:.1f} frames/s)" if cache.built else ""
        print(
            f"latent cache {'built' if cache.built else 'found'} in {cache.build_seconds:.1f} s{rate}: "
            f"{size / 2**20:.2f} MiB, {size / info.total_frames / 1024:.1f} KiB per frame"
        )
        t0 = time.perf_counter()
        LatentCache(config, info, cache_dir, vae).build()
        print(f"latent cache reused in {time.perf_counter() - t0:.3f} s")
        cached = items_per_second(config, args.dataset, cache_dir, args.items, vae)
        print(f"with the cache:    {cached:8.1f} items/s")
        uncached_config = dataclasses.replace(
            config, data=dataclasses.replace(config.data, latent_cache=False)
        )
        uncached = items_per_second(uncached_config, args.dataset, cache_dir, max(4, args.items // 4), vae)
        print(f"without the cache: {uncached:8.1f} items/s ({cached / uncached:.0f}x slower)")


if __name__ == "__main__":
    main(tyro.cli(Args))

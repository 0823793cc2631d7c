"""How much of the sim's chip a learned VAE keeps: the chip's pixels in its reconstructions, per camera view.

    PYTHONPATH=. .venv/bin/python -m bench.vae_chip --dataset DATA --vae DATA/../.vtam-cache/vae/KEY

A VAE's reconstruction error is dominated by the table and the arm; the chip is a few pixels of a 64x64 view,
and a policy that cannot see it from the home pose cannot find it. So this counts, in the frames the preset
sees (the dataset's frames resized to its size), the chip's pixels (the chip's orange) and the share of them
still orange in the VAE's reconstruction, with the mean absolute error (0-255) on them and on the rest. It does
so for the first frame of every episode (the home pose) and for every `--stride`-th frame. The VAE folder is
any learned VAE `vtam train-vae` wrote (its compression is read from its config).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import torch
import tyro


@dataclass
class Args:
    dataset: Path  # a dataset `vtam convert` made from sim demos
    vae: Path  # a learned VAE's folder (config.json + diffusion_pytorch_model.safetensors)
    preset: str = "cpu"  # the frame size and views come from it
    stride: int = 15  # frames between the sampled frames of an episode


def orange(rgb: torch.Tensor) -> torch.Tensor:
    """(..., 3) 0-255 -> (...) bool: the chip's orange (collect.sim.render.CHIP_COLOR), not the table's colours."""
    r, g, b = rgb.unbind(-1)
    return (r > 150) & (r - b > 100) & (g < 180)


def main(args: Args) -> None:
    from diffusers import AutoencoderKLLTXVideo

    from train.config import preset
    from train.data import check_dataset, episode_frames, to_vae_range

    torch.set_num_threads(1)
    config = dataclasses.replace(preset(args.preset), dataset=args.dataset)
    info = check_dataset(config, args.dataset)
    model = AutoencoderKLLTXVideo.from_pretrained(args.vae, local_files_only=True).eval()
    d = config.data
    print(
        f"{args.vae}: {model.spatial_compression_ratio}x spatial, {d.height}x{d.width} frames of "
        f"{len(info.episode_bounds)} episodes"
    )
    print("| view | frames | chip px a frame | chip px still orange | error on chip / rest (0-255) |")
    print("|---|---|---|---|---|")
    for view in ("front", "wrist"):
        episodes = [frames for _, frames in episode_frames(info, view, d.height, d.width)]
        for name, picked in (("first", [f[:1] for f in episodes]), (f"every {args.stride}th", episodes)):
            frames = torch.cat(picked if name == "first" else [f[:: args.stride] for f in picked])
            with torch.no_grad():
                z = model.encode(to_vae_range(frames)[:, :, None]).latent_dist.mean
                recon = model.decode(z).sample[:, :, 0].clamp(-1, 1)
            image = frames.float().permute(0, 2, 3, 1)
            rebuilt = ((recon + 1) * 127.5).permute(0, 2, 3, 1)
            chip = orange(image)
            error = (rebuilt - image).abs().mean(-1)
            n = int(chip.sum())
            kept = float((orange(rebuilt) & chip).sum()) / max(1, n)
            on_chip = f"{float(error[chip].mean()):.1f}" if n else "-"
            print(
                f"| {view}, {name} | {len(frames)} | {n / len(frames):.1f} | {kept:.0%} | "
                f"{on_chip} / {float(error[~chip].mean()):.1f} |"
            )


if __name__ == "__main__":
    main(tyro.cli(Args))

"""The video VAE that turns camera frames into the backbone's latents (LTX-Video's, or a tiny one for tests).

`load_vae(config)` returns a `VideoVAE`:

* ``model.vae == "ltx"``: diffusers' `AutoencoderKLLTXVideo` from the local folder `config.vae_path`
  (32x spatial, 8x temporal compression); never downloaded.
* ``model.vae == "tiny"``: a randomly initialised `AutoencoderKLLTXVideo` with two down blocks of 8/16
  channels and patch size 2 (~170 k parameters), seeded, so CPU tests are fast and reproducible. Its
  compression is exactly 8x spatial (patch 2 x two 2x down-samplings) and 4x temporal (two 2x), which is
  what `ModelConfig.spatial_compression` / `temporal_compression` promise for "tiny" (checked at load).
* ``model.vae == "learned"``: the same family with patch size 4 and `autoencoder.channels` wide blocks (16x
  spatial, 4x temporal), trained on the dataset's own frames by `train.autoencoder` and read from the folder it
  wrote (`config.vae_path`, a diffusers folder like LTX-Video's).

Latents are normalised with the VAE's own statistics, ``(z - latents_mean) / latents_std``, and are the
posterior mean (no sampling), so encoding is deterministic and cacheable.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import torch

from train.config import ConfigError, TrainConfig

TINY_SEED = 0  # the tiny VAE's weights are a pure function of this seed and its config


def _tiny_kwargs(latent_channels: int, channels: tuple[int, int] = (8, 16), patch: int = 2) -> dict[str, Any]:
    # patch 2 (2x spatially) then two spatio-temporal down blocks (2x each in t, h and w): 8x / 4x.
    return {
        "latent_channels": latent_channels,
        "block_out_channels": channels,
        "decoder_block_out_channels": channels,
        "layers_per_block": (1, 1, 1),
        "decoder_layers_per_block": (1, 1, 1),
        "spatio_temporal_scaling": (True, True),
        "decoder_spatio_temporal_scaling": (True, True),
        "decoder_inject_noise": (False, False, False),
        "downsample_type": ("conv", "conv"),
        "upsample_residual": (False, False),
        "upsample_factor": (1, 1),
        "patch_size": patch,
        "patch_size_t": 1,
    }


def new_learned_vae(config: TrainConfig) -> Any:
    """An untrained "learned" VAE (patch `model.learned_vae_patch` then two 2x blocks: 16x spatial at patch 4,
    4x temporal), seeded."""
    from diffusers import AutoencoderKLLTXVideo

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(config.autoencoder.seed)
        return AutoencoderKLLTXVideo(
            **_tiny_kwargs(
                config.model.latent_channels,
                config.autoencoder.channels,
                patch=config.model.learned_vae_patch,
            )
        )


class VideoVAE:
    """A frozen video VAE in eval mode; every call runs under `torch.no_grad`.

    Attributes:
        latent_channels: C of the latents.
        spatial_compression / temporal_compression: H / h and (F - 1) / (T - 1) of a clip.
    """

    def __init__(self, model: Any, *, description: dict[str, Any]) -> None:
        self.model = model.eval().requires_grad_(False)
        self.description = description  # what was loaded (kind, path): part of the fingerprint
        self.latent_channels = int(model.config.latent_channels)
        self.spatial_compression = int(model.spatial_compression_ratio)
        self.temporal_compression = int(model.temporal_compression_ratio)
        self._fingerprint: str | None = None

    @property
    def device(self) -> torch.device:
        return next(self.model.parameters()).device

    @property
    def dtype(self) -> torch.dtype:
        return next(self.model.parameters()).dtype

    def to(self, device: torch.device | str, dtype: torch.dtype | None = None) -> VideoVAE:
        self.model.to(device=device, dtype=dtype)
        return self

    def latent_frames(self, frames: int) -> int:
        """Latent frames of a clip of `frames` frames (the causal VAE encodes the first one alone)."""
        return 1 + (frames - 1) // self.temporal_compression

    @torch.no_grad()
    def encode(self, frames: torch.Tensor) -> torch.Tensor:
        """Encode clips: (B, 3, F, H, W) in [-1, 1], F = t*k + 1 -> normalised latents (B, C, T, h, w).

        T = 1 + (F - 1) / temporal_compression, h = H / spatial_compression, w = W / spatial_compression.
        """
        if frames.ndim != 5 or frames.shape[1] != 3:
            raise ValueError(f"VideoVAE.encode takes (B, 3, F, H, W) frames, got {tuple(frames.shape)}")
        x = frames.to(device=self.device, dtype=self.dtype)
        mean = self.model.latents_mean.view(1, -1, 1, 1, 1).to(x)
        std = self.model.latents_std.view(1, -1, 1, 1, 1).to(x)
        z = self.model.encode(x).latent_dist.mean
        return ((z - mean) / std).float()

    @torch.no_grad()
    def encode_frames(self, frames: torch.Tensor) -> torch.Tensor:
        """Encode each frame as its own 1-frame clip (memory frames): (B, 3, N, H, W) -> (B, C, N, h, w)."""
        b, c, n, h, w = frames.shape
        clips = frames.permute(0, 2, 1, 3, 4).reshape(b * n, c, 1, h, w)
        z = self.encode(clips)  # (B*N, C, 1, h', w')
        return z.reshape(b, n, *z.shape[1:]).squeeze(3).permute(0, 2, 1, 3, 4)

    def fingerprint(self) -> str:
        """sha256 of the VAE's kind, config and every weight: a latent cache key. Where it was loaded from is
        left out, so the same VAE read from a checkpoint (stage II, a resume) finds the latents stage I cached
        with the copy beside the dataset, instead of encoding the whole dataset again."""
        if self._fingerprint is None:
            digest = hashlib.sha256()
            config = {k: v for k, v in dict(self.model.config).items() if not k.startswith("_")}
            what = {k: v for k, v in self.description.items() if k != "path"}
            digest.update(json.dumps({"config": config, **what}, sort_keys=True, default=str).encode())
            for name, tensor in sorted(self.model.state_dict().items()):
                digest.update(name.encode())
                digest.update(tensor.detach().cpu().contiguous().view(torch.uint8).numpy().tobytes())
            self._fingerprint = digest.hexdigest()
        return self._fingerprint


def load_vae(config: TrainConfig) -> VideoVAE:
    """The VAE of `config.model.vae`; "ltx" reads `config.vae_path` (a local diffusers folder), never the hub."""
    from diffusers import AutoencoderKLLTXVideo

    model_config = config.model
    if model_config.vae == "tiny":
        # Seed a private generator's worth of global state, then restore it: loading must not perturb the
        # caller's RNG stream.
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(TINY_SEED)
            model = AutoencoderKLLTXVideo(**_tiny_kwargs(model_config.latent_channels))
        vae = VideoVAE(model, description={"kind": "tiny", "seed": TINY_SEED})
    else:
        path = config.vae_path
        if path is None and model_config.vae == "learned":
            raise ConfigError(
                "model.vae = 'learned' needs the VAE trained on this dataset: `vtam train` trains it first "
                "(or `vtam train-vae --preset NAME --dataset DATA`), or pass --vae-path to the folder it wrote"
            )
        if path is None:
            raise ConfigError(
                "model.vae = 'ltx' needs --vae-path: a local diffusers folder holding LTX-Video's VAE "
                "(config.json + diffusion_pytorch_model.safetensors, e.g. the 'vae' subfolder of "
                "Lightricks/LTX-Video); nothing is downloaded"
            )
        path = Path(path)
        if not (path / "config.json").is_file():
            nested = path / "vae" / "config.json"
            hint = f" (it has a 'vae' subfolder: pass {path / 'vae'})" if nested.is_file() else ""
            raise ConfigError(
                f"vae_path {path} is not a diffusers VAE folder: it should contain config.json and "
                f"diffusion_pytorch_model.safetensors of AutoencoderKLLTXVideo{hint}"
            )
        try:
            model = AutoencoderKLLTXVideo.from_pretrained(path, local_files_only=True)
        except (OSError, ValueError) as e:
            raise ConfigError(
                f"cannot load AutoencoderKLLTXVideo from {path}: {e}; the folder should contain config.json "
                "and diffusion_pytorch_model.safetensors"
            ) from e
        vae = VideoVAE(model, description={"kind": model_config.vae, "path": str(path.resolve())})
    if (vae.spatial_compression, vae.temporal_compression) != (
        model_config.spatial_compression,
        model_config.temporal_compression,
    ):
        raise ConfigError(
            f"the {model_config.vae} VAE compresses {vae.spatial_compression}x spatially and "
            f"{vae.temporal_compression}x in time, but the config assumes {model_config.spatial_compression}x "
            f"and {model_config.temporal_compression}x"
        )
    if vae.latent_channels != model_config.latent_channels:
        raise ConfigError(
            f"the VAE has {vae.latent_channels} latent channels but model.latent_channels = "
            f"{model_config.latent_channels}"
        )
    return vae

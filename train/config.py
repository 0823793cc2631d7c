"""Trainer configuration: one frozen dataclass tree, named presets, overridable from the command line (tyro).

The two stages of the paper are one config that differs in `stage`: stage 1 trains the multi-view video
backbone (flow matching on VAE latents of future frames), stage 2 freezes it and trains the action expert
(flow matching on [action; virtual force; state] chunks). Presets:

    tiny          a few layers at 64x64 on a random VAE: runs on a CPU in seconds (tests)
    cpu           a model and inputs sized so each stage trains in ~20 minutes on 2 CPU cores, on a VAE trained
                  on the dataset's own frames (`train/autoencoder.py`)
    small         one GPU
    paper         28 layers, 32 heads x 64 = 2048 hidden, 192x256, 9-frame chunks, 54-step actions (appendix A)
    vision-only   paper + the vision-only ablation, late-fusion and no-force-reg likewise

The paper's ablations (Table 2) are an option that applies to any preset, `--ablation NAME` (`with_ablation`),
recorded in every checkpoint:

    vision-only   no tactile input at all: no tactile view and no virtual-force target (GE-Act's baseline)
    late-fusion   tactile only at the action head (not a backbone view); the force target stays
    no-force-reg  no virtual-force term in the stage-II loss, and no force channels in the expert's input

Every check that can fail runs in `__post_init__`, before any compute, and says how to fix it.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

VIEWS = ("front", "wrist", "tactile")
ACTION_DIM, FORCE_DIM, STATE_DIM = 7, 3, 16
ABLATIONS = ("none", "vision-only", "late-fusion", "no-force-reg")
Ablation = Literal["none", "vision-only", "late-fusion", "no-force-reg"]


class ConfigError(ValueError):
    """An impossible training configuration; the message names the field and the fix."""


@dataclass(frozen=True)
class ModelConfig:
    layers: int = 28  # transformer blocks of the backbone; the action expert has as many
    heads: int = 32  # attention heads of the backbone
    head_dim: int = 64  # hidden size = heads * head_dim
    cross_attention_dim: int = 2048  # width of the caption tokens after projection
    caption_channels: int = 4096  # width of the precomputed caption embeddings (T5-XXL)
    caption_tokens: int = 128  # caption length
    latent_channels: int = 128  # VAE latent channels
    cross_view_every: int = (
        3  # blocks 0, k, 2k, ... attend across the concatenated views; the rest within one
    )
    max_views: int = 3  # size of the learned view embedding table
    expert_width: int = 512  # action expert hidden size
    expert_heads: int = 16
    # The expert adds a fixed sin-cos position (view, latent frame, row, column) to every backbone token it
    # cross-attends to. GE-Act's expert has none: its backbone's RoPE rotates queries and keys only, so a token's
    # hidden state says what is there but hardly where, which a large pretrained backbone can afford and a small
    # one trained for minutes cannot (the cpu preset's measured figures are in its docstring, `_cpu`).
    expert_token_positions: bool = False
    # "ltx": LTX-Video's VAE from --vae-path (32x spatial, 8x temporal); "tiny": randomly initialised, for
    # tests (8x, 4x); "learned": a small VAE trained on the dataset's own frames first (train/autoencoder.py;
    # 16x, 4x), since no pretrained weights can be downloaded here
    vae: Literal["ltx", "tiny", "learned"] = "ltx"
    # The learned VAE's first step folds learned_vae_patch x learned_vae_patch pixels into a cell before its two 2x
    # down-samplings: 4 compresses 16x, 2 compresses 8x. At 64x64 the 16x VAE loses the chip in the wrist view
    # from the home pose (where a policy must find it) and the 8x VAE keeps it (issue 16's figures).
    learned_vae_patch: int = 4
    # Latent cells per backbone token along each side (DiT's patch size): 2 packs 2x2 cells (4 x latent_channels)
    # into one token, so an 8x VAE's finer latents cost the backbone no more tokens than a 16x VAE's.
    token_patch: int = 1
    activation_checkpointing: bool = False  # recompute activations in the backward pass (large presets)

    @property
    def hidden(self) -> int:
        return self.heads * self.head_dim

    @property
    def spatial_compression(self) -> int:
        """Pixels per latent cell along each side."""
        return {"ltx": 32, "tiny": 8, "learned": 4 * self.learned_vae_patch}[self.vae]

    @property
    def token_size(self) -> int:
        """Pixels per backbone token along each side."""
        return self.spatial_compression * self.token_patch

    @property
    def temporal_compression(self) -> int:
        return 8 if self.vae == "ltx" else 4

    def __post_init__(self) -> None:
        for name in ("layers", "heads", "head_dim", "expert_width", "expert_heads", "cross_view_every"):
            if getattr(self, name) < 1:
                raise ConfigError(f"model.{name} must be >= 1")
        if self.learned_vae_patch not in (1, 2, 4, 8) or self.token_patch < 1:
            raise ConfigError("model.learned_vae_patch must be 1, 2, 4 or 8 and model.token_patch >= 1")
        if self.expert_width % self.expert_heads:
            raise ConfigError(
                f"model.expert_width ({self.expert_width}) must be divisible by model.expert_heads "
                f"({self.expert_heads})"
            )


@dataclass(frozen=True)
class DataConfig:
    height: int = 192  # every view is resized to this; a multiple of the VAE's spatial compression
    width: int = 256
    views: tuple[str, ...] = VIEWS  # backbone views, in order
    tactile_at_action_head: bool = False  # late fusion: the tactile stream conditions only the action expert
    memory_frames: int = 4  # past frames, each encoded as its own 1-frame clip (conditioning, no loss)
    memory_stride: int = 8  # frames between memory frames (at 30 Hz)
    future_frames: int = 9  # the predicted chunk: 8k + 1 frames for the causal VAE
    frame_stride: int = 1  # frames between consecutive future frames
    action_horizon: int = 54  # actions per chunk (at 30 Hz)
    use_force: bool = True  # the virtual force is part of the stage-II target
    # Augmentation. GE-Act's public trainer jitters the colour of every camera clip (brightness 0.3, contrast 0.4,
    # saturation 0.5, hue 0.1; one draw per clip, the same over its frames) and does not random-crop; the paper
    # names neither. The tactile view is never jittered: its colours are the gel's deformation signal.
    color_jitter: tuple[float, float, float, float] = (0.3, 0.4, 0.5, 0.1)
    # With the latent cache the jitter is drawn per episode: the cache holds this many jittered copies of every
    # camera view besides the plain one (each copy of an episode one draw), and each sample reads one of them
    # at random. 0 turns colour jitter off. Each copy costs one more encode of the camera views and their disk.
    jitter_copies: int = 0
    # Random shift (DrQ-style random crop on the latent grid): every view of a sample is shifted by up to this many
    # latent cells (edge-padded), the same for all its frames; 0 = none (GE-Act: random_crop False)
    latent_shift: int = 0
    latent_cache: bool = True  # encode every view once per dataset + preset and reuse the latents
    workers: int = 2  # dataloader processes

    def __post_init__(self) -> None:
        unknown = [v for v in self.views if v not in VIEWS]
        if unknown or not self.views:
            raise ConfigError(f"data.views must be a non-empty subset of {VIEWS}, got {self.views}")
        if len(set(self.views)) != len(self.views):
            raise ConfigError(f"data.views has a repeated view: {self.views}")
        if self.tactile_at_action_head and "tactile" in self.views:
            raise ConfigError(
                "late fusion keeps tactile out of the backbone: remove 'tactile' from data.views"
            )
        for name in ("memory_frames", "memory_stride", "frame_stride", "action_horizon"):
            if getattr(self, name) < 0 or (name != "memory_frames" and getattr(self, name) < 1):
                raise ConfigError(f"data.{name} must be positive")
        if self.jitter_copies < 0 or self.latent_shift < 0 or min(self.color_jitter) < 0:
            raise ConfigError("data.jitter_copies, data.latent_shift and data.color_jitter must be >= 0")
        if self.color_jitter[3] > 0.5:
            raise ConfigError(f"data.color_jitter's hue ({self.color_jitter[3]}) must be <= 0.5")


@dataclass(frozen=True)
class OptimConfig:
    lr: float = 3e-4  # stage I: 3e-4; stage II: 5e-5 (appendix A)
    betas: tuple[float, float] = (0.9, 0.95)
    weight_decay: float = 1e-5
    warmup_steps: int = 1000  # linear warm-up, then constant
    grad_clip: float = 1.0
    batch_size: int = 16  # per device
    # Exponential moving average of the trained weights, what checkpoints serve as the policy and as stage II's
    # backbone; 0 = none. The paper gives no EMA for VTAM (its pi0.5 baseline uses 0.999); GE-Act has none.
    ema_decay: float = 0.0
    # Stage II: the backbone trains too, at lr x this (0: frozen, as the paper and GE-Act). The action loss then
    # shapes what the backbone makes of the images, where a backbone trained for minutes on future frames gives
    # the expert too little of where things are.
    backbone_lr_scale: float = 0.0

    def __post_init__(self) -> None:
        if self.lr <= 0 or self.batch_size < 1 or self.warmup_steps < 0 or self.grad_clip <= 0:
            raise ConfigError("optim: lr and grad_clip must be > 0, batch_size >= 1, warmup_steps >= 0")
        if self.backbone_lr_scale < 0:
            raise ConfigError(
                f"optim.backbone_lr_scale = {self.backbone_lr_scale}: use 0 (frozen) or a scale > 0"
            )
        if not 0.0 <= self.ema_decay < 1.0:
            raise ConfigError(f"optim.ema_decay = {self.ema_decay}: use 0 (no EMA) or a decay in (0, 1)")


@dataclass(frozen=True)
class LossConfig:
    state_weight: float = 1.0  # lambda_1 in L = L_action + l1 L_state + l2 L_force
    force_weight: float = 1.0  # lambda_2; 0 is the no-force-reg ablation
    caption_dropout: float = 0.06  # probability of training a sample without its caption
    first_frame_noise: float = 0.1  # noise injected into the conditioning (memory) latents in stage I


@dataclass(frozen=True)
class AutoencoderConfig:
    """How the "learned" VAE (model.vae = "learned") is trained on the dataset's frames, before stage I."""

    channels: tuple[int, int] = (32, 64)  # widths of its two down blocks; the decoder mirrors them
    steps: int = 2000  # optimizer steps; half on 1-frame clips (memory frames), half on future-chunk clips
    batch_size: int = 8  # clips per step, views mixed
    lr: float = 1e-3
    kl_weight: float = 1e-4  # KL to N(0, I) against the pixel MSE: keeps the latent space smooth for the flow
    holdout_episodes: int = 1  # the last episodes, never trained on, measure the reconstruction error
    seed: int = 0

    def __post_init__(self) -> None:
        if (
            self.steps < 1
            or self.batch_size < 1
            or self.lr <= 0
            or self.kl_weight < 0
            or self.holdout_episodes < 0
        ):
            raise ConfigError(
                "autoencoder: steps, batch_size >= 1, lr > 0, kl_weight and holdout_episodes >= 0"
            )


@dataclass(frozen=True)
class TrainConfig:
    """`vtam train`: one of the presets, with any field overridden from the command line."""

    preset: str = "paper"  # the preset these values came from (recorded in every checkpoint)
    # the paper's ablation these values implement (`with_ablation`; "none": the full model): recorded in every
    # checkpoint and checked against the fields it sets, so a run never claims an ablation it does not train
    ablation: Ablation = "none"
    stage: Literal[1, 2] = 1
    dataset: Path | None = None  # a LeRobot dataset made by `vtam convert`
    out: Path = Path("runs/vtam")  # checkpoints, metrics.jsonl
    init: Path | None = (
        None  # stage 2: the stage-1 checkpoint; stage 1: optionally a GE-base style checkpoint
    )
    vae_path: Path | None = None  # a local diffusers folder with LTX-Video's VAE (no hub downloads)
    # a local T5 encoder folder for the caption embeddings (train/text.py; no hub downloads); without one the
    # captions are a stand-in embedding per task string, so the policy is conditioned on task identity only
    text_encoder: Path | None = None
    # latents and caption embeddings, keyed by dataset, VAE, encoder and preset, so both stages and every run on
    # the same data share them; None: <dataset's parent>/.vtam-cache (beside the datasets, outside any one of them)
    cache_dir: Path | None = None
    resume: bool = False  # continue from the latest checkpoint in `out`
    steps: int = 50_000
    seed: int = 0
    mixed_precision: Literal["no", "bf16"] = "bf16"  # bf16 on GPU; CPU runs in fp32
    checkpoint_every: int = 1000
    log_every: int = 10
    # torch's intra-op CPU threads; 0 = torch's default (one per core). On a 2-core machine shared with other
    # work, 2 threads measured ~5x slower a step than 1 (bench/train_step.py at load ~6): they spin-wait on
    # each other whenever one is descheduled
    threads: int = 0
    deepspeed: Path | None = None  # a DeepSpeed config (ZeRO-2 is shipped as train/deepspeed_zero2.json)
    model: ModelConfig = field(default_factory=ModelConfig)
    data: DataConfig = field(default_factory=DataConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    autoencoder: AutoencoderConfig = field(default_factory=AutoencoderConfig)  # model.vae = "learned" only

    def __post_init__(self) -> None:
        c, p = self.model.spatial_compression, self.model.token_patch
        if self.data.height % (c * p) or self.data.width % (c * p):
            raise ConfigError(
                f"data.height x data.width = {self.data.height}x{self.data.width}: the VAE compresses 1/{c} "
                f"spatially and a backbone token packs {p}x{p} latent cells, so both must be multiples of {c * p}"
            )
        t = self.model.temporal_compression
        if self.data.future_frames < 1 or (self.data.future_frames - 1) % t:
            raise ConfigError(
                f"data.future_frames = {self.data.future_frames}: the causal video VAE takes {t}k + 1 frames "
                f"(1, {t + 1}, {2 * t + 1}, ...)"
            )
        if len(self.data.views) > self.model.max_views:
            raise ConfigError(f"{len(self.data.views)} views but model.max_views = {self.model.max_views}")
        if self.stage == 2 and self.init is None and not self.resume:  # a resumed run carries its backbone
            raise ConfigError("stage 2 trains on a stage-1 backbone: pass --init RUN_DIR/checkpoints/step_N")
        if self.resume and self.init is not None:
            raise ConfigError("cannot --resume and --init at once: resume continues a run, init starts one")
        if self.steps < 1:
            raise ConfigError("steps must be >= 1")
        if self.threads < 0:
            raise ConfigError("threads must be >= 0 (0: torch's default)")
        d, loss = self.data, self.loss
        wrong = {
            "none": None,
            "vision-only": self.needs_tactile or self.predicts_force,
            "late-fusion": not d.tactile_at_action_head,
            "no-force-reg": loss.force_weight != 0,
        }.get(self.ablation)
        if wrong:
            raise ConfigError(
                f"ablation {self.ablation!r} does not match the other fields (views {d.views}, "
                f"tactile_at_action_head {d.tactile_at_action_head}, use_force {d.use_force}, force_weight "
                f"{loss.force_weight}): set it with --ablation {self.ablation}, which sets them"
            )

    @property
    def predicts_force(self) -> bool:
        """Whether the expert's force channels are a target; without it they are zeros in and out of the expert."""
        return self.data.use_force and self.loss.force_weight > 0

    @property
    def needs_tactile(self) -> bool:
        return "tactile" in self.data.views or self.data.tactile_at_action_head


def _tiny() -> TrainConfig:
    return TrainConfig(
        preset="tiny",
        steps=20,
        mixed_precision="no",
        checkpoint_every=10,
        log_every=1,
        model=ModelConfig(
            layers=2,
            heads=2,
            head_dim=16,
            cross_attention_dim=32,
            caption_channels=16,
            caption_tokens=4,
            latent_channels=8,
            cross_view_every=2,
            expert_width=32,
            expert_heads=2,
            vae="tiny",
        ),
        data=DataConfig(
            height=64,
            width=64,
            memory_frames=2,
            memory_stride=4,
            future_frames=5,
            action_horizon=8,
            workers=0,
        ),
        optim=OptimConfig(lr=1e-3, warmup_steps=2, batch_size=2),
    )


def _cpu() -> TrainConfig:
    """Sized from `bench/train_step.py --preset cpu` on this project's 2-core machine (figures in the README).

    Differs from the paper where two CPU cores demand it, and says why:
    * the VAE is "learned" on the dataset's own frames (no pretrained weights can be had here) at 16x spatial
      compression, and the views are 64x64: 4x4 = 16 tokens per latent frame (paper 6x8 = 48), since the step's
      cost is dominated by the token count (3 views x 4 latent frames x 16 = 192 tokens a sample; at 8x the same
      model measured ~4x slower a step);
    * 4 blocks of 4 x 32 = 128 hidden (paper 28 of 2048), expert 128 wide (paper 512): 1.9 M (stage I) and 1.6 M
      (stage II) trained parameters, 1500 steps each (paper 50k / 20k);
    * 2 memory frames 15 apart (paper 4, 8 apart): the same ~1 s of history for half the memory tokens;
    * the 5-frame video chunk is strided 13 frames, so it covers 52 of the 54 actions' 1.8 s, as GE-Act pairs
      its video chunk with the action chunk; the action chunk keeps the paper's 54 steps (1.8 s at 30 Hz), long
      enough for a CPU policy's chunk (a few hundred ms) to stream without holding the arm;
    * 32-token captions (paper 128: a task instruction is ~12 T5 tokens), still 4096 wide so a local T5 fits;
    * lr 5e-4 with 200 warm-up steps in both stages (paper 3e-4 / 5e-5 over 1000): a few thousand steps, not 50k;
    * one torch thread (`threads`), since the 2 cores are shared with the simulator, the app or another run;
    * EMA 0.995 of the weights (the paper names none): it smooths the last few hundred of a short run's steps;
    * the expert knows where each backbone token is (`model.expert_token_positions`; GE-Act's does not): with
      a backbone trained for minutes, the policy's first chunk from the home pose hardly depended on where the
      chip lay; `bench/policy_offline.py` on the closed-loop bench's 100 demos, stage II at ~3700 steps, with /
      without: first-chunk error 0.100 / 0.114 rad (holding still: 0.131), its base joint's correlation with
      the demos' 0.65 / 0.47;
    * its VAE trains 2000 steps first (`autoencoder`; 0.25 / 0.6 s a step on 1- / 5-frame clips), once per dataset;
    * colour jitter stays off (the sim's lighting and colours never change, and each jittered copy would
      add a full encode of the camera views to the cache build); no random shift (a cell is 16 px at 64x64).
    """
    return TrainConfig(
        preset="cpu",
        # median of 3 bench runs on the shared 2-core machine: 0.55 s (stage I) / 0.67 s (stage II) a step, so
        # ~14-17 min each, leaving room for the latent cache and for heavier load (0.9 s a step at worst seen)
        steps=1500,
        mixed_precision="no",
        threads=1,  # see `threads`: a shared 2-core machine is this preset's home
        checkpoint_every=500,
        log_every=10,
        model=ModelConfig(
            layers=4,
            heads=4,
            head_dim=32,
            cross_attention_dim=128,
            caption_tokens=32,
            latent_channels=32,
            cross_view_every=2,
            expert_width=128,
            expert_heads=4,
            expert_token_positions=True,
            vae="learned",
        ),
        data=DataConfig(
            height=64,
            width=64,
            memory_frames=2,
            memory_stride=15,
            future_frames=5,
            frame_stride=13,
            action_horizon=54,
            workers=0,  # the cached latents are memory-mapped reads; worker processes would only share 2 cores
        ),
        optim=OptimConfig(lr=5e-4, warmup_steps=200, batch_size=16, ema_decay=0.995),
    )


def _small() -> TrainConfig:
    return TrainConfig(
        preset="small",
        steps=5000,
        model=ModelConfig(
            layers=8, heads=8, head_dim=64, cross_attention_dim=512, expert_width=256, expert_heads=8
        ),
        data=DataConfig(height=128, width=160),
        optim=OptimConfig(batch_size=8, warmup_steps=200),
    )


def _paper() -> TrainConfig:
    return TrainConfig(preset="paper", model=ModelConfig(activation_checkpointing=True))


def with_ablation(config: TrainConfig, ablation: str, *, name: str | None = None) -> TrainConfig:
    """`config` turned into one of the paper's ablations (module doc); `name` renames the preset it records."""
    if ablation not in ABLATIONS:
        raise ConfigError(f"unknown ablation {ablation!r}; choose one of {', '.join(ABLATIONS)}")
    if config.ablation not in ("none", ablation):
        raise ConfigError(
            f"preset {config.preset!r} is already the {config.ablation!r} ablation; start from a full preset "
            f"(tiny, cpu, small, paper) for --ablation {ablation}"
        )
    data, loss = config.data, config.loss
    if ablation == "vision-only":
        # GE-Act's vision-only policy sees no touch at all: no tactile view and no force target (a force target
        # would be tactile supervision reaching the vision model through the loss)
        data = dataclasses.replace(
            data, views=_cameras(data.views), tactile_at_action_head=False, use_force=False
        )
    elif ablation == "late-fusion":
        data = dataclasses.replace(data, views=_cameras(data.views), tactile_at_action_head=True)
    elif ablation == "no-force-reg":
        loss = dataclasses.replace(loss, force_weight=0.0)
    named = name or config.preset
    return dataclasses.replace(config, preset=named, ablation=ablation, data=data, loss=loss)  # type: ignore[arg-type]


def _cameras(views: tuple[str, ...]) -> tuple[str, ...]:
    return tuple(v for v in views if v != "tactile")


PRESETS: dict[str, TrainConfig] = {
    "tiny": _tiny(),
    "cpu": _cpu(),
    "small": _small(),
    "paper": _paper(),
    # the paper's Table 2 under their names: paper + the ablation (any preset takes --ablation NAME)
    **{name: with_ablation(_paper(), name, name=name) for name in ABLATIONS[1:]},
}


def preset(name: str) -> TrainConfig:
    """A named preset; an unknown name lists the known ones."""
    if name not in PRESETS:
        raise ConfigError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}")
    return PRESETS[name]


def stage_defaults(config: TrainConfig) -> TrainConfig:
    """Stage II's optimiser settings from the appendix where the preset left stage I's (lr 5e-5, 20k steps)."""
    if config.stage == 2 and config.preset != "tiny" and config.optim.lr == OptimConfig().lr:
        return dataclasses.replace(config, optim=dataclasses.replace(config.optim, lr=5e-5))
    return config

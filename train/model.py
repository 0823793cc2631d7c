"""VTAM: the multi-view backbone + the action expert, their flow-matching losses, inference, weight loading.

Flow matching everywhere (rectified flow, as diffusers' FlowMatchEulerDiscreteScheduler):
x_t = (1 - sigma) x0 + sigma eps, the network predicts the velocity eps - x0, timestep = sigma * 1000.

Batch keys (all tensors on the model's device; latents already normalised):

    latents       (B, V, C, T, h, w)  float: memory latent frames then future latent frames, per view
    cond_mask     (B, T)              bool: True on memory (conditioning) latent frames
    caption       (B, L, caption_channels) float: cached T5 embeddings
    caption_mask  (B, L)              bool
    -- stage II and predict_chunk add --
    state         (B, 16)             current proprioceptive state s_t (normalised)
    actions       (B, H, 7)           target chunk (normalised)
    force         (B, H, 3)           virtual force (unused, may be absent, when data.use_force is False)
    future_state  (B, H, 16)
    action_pad    (B, H)              bool: True on padded steps past the episode end (no loss)
    tactile       (B, L_t, C)         late fusion only: tactile latent tokens
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file
from torch import Tensor, nn

from train.backbone import MultiViewBackbone
from train.config import ACTION_DIM, FORCE_DIM, VIEWS, TrainConfig
from train.expert import ActionExpert

TIMESTEP_SCALE = 1000.0  # LTX / diffusers timesteps are sigma * 1000
ACTION, FORCE, STATE = (
    slice(0, ACTION_DIM),
    slice(ACTION_DIM, ACTION_DIM + FORCE_DIM),
    slice(ACTION_DIM + FORCE_DIM, None),
)


def shift_sigmas(sigma: Tensor, shift: float) -> Tensor:
    """The flow-match Euler scheduler's time shift, sigma' = s sigma / (1 + (s - 1) sigma); s = 1 is identity."""
    return shift * sigma / (1 + (shift - 1) * sigma)


def video_grid(config: TrainConfig) -> tuple[int, int, int, int]:
    """(views, latent frames, rows, columns) of the backbone's tokens: memory frames, then the future chunk."""
    d, m = config.data, config.model
    frames = d.memory_frames + 1 + (d.future_frames - 1) // m.temporal_compression
    c = m.token_size
    return len(d.views), frames, d.height // c, d.width // c


def _masked_mse(pred: Tensor, target: Tensor, weight: Tensor) -> Tensor:
    """Mean of (pred - target)^2 over the entries where weight = 1; weight broadcasts to pred."""
    weight = weight.expand_as(pred)
    return ((pred - target) ** 2 * weight).sum() / weight.sum().clamp_min(1.0)


class VTAM(nn.Module):
    """The Video-Tactile Action Model.

    Args:
        config: the training config; `model` sets the sizes, `data` the views / horizon / late fusion,
            `loss` the weights and regularisers.
        shift: the flow-match time shift applied to sampled sigmas (1.0: uniform sigma, as the paper's
            scheduler defaults; not yet a config field).
    """

    def __init__(self, config: TrainConfig, *, shift: float = 1.0) -> None:
        super().__init__()
        self.config = config
        self.shift = shift
        self.backbone = MultiViewBackbone(config.model, [VIEWS.index(view) for view in config.data.views])
        late = config.model.latent_channels if config.data.tactile_at_action_head else None
        self.expert = ActionExpert(
            config.model, config.data.action_horizon, tactile_channels=late, video_grid=video_grid(config)
        )

    def _tactile(self, batch: dict[str, Tensor]) -> Tensor | None:
        """Late fusion's tactile tokens (B, L_t, C); a missing key is an error, not a silent vision-only run."""
        if not self.config.data.tactile_at_action_head:
            return None
        if "tactile" not in batch:
            raise KeyError("late fusion (data.tactile_at_action_head) needs batch['tactile'] (B, L_t, C)")
        return batch["tactile"]

    def _mask_force(self, z: Tensor) -> Tensor:
        """z (B, H, 26) with its force channels zeroed when the force is no target (the same in training and
        inference, so the expert never sees a force it was not taught to denoise); unchanged otherwise."""
        if self.config.predicts_force:
            return z
        return torch.cat([z[..., ACTION], torch.zeros_like(z[..., FORCE]), z[..., STATE]], dim=-1)

    # -- stage I --------------------------------------------------------------------------------------

    def stage1_loss(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        """Flow matching on the future latent frames of every view; memory frames condition, no loss.

        Uses batch["latents"] (B, V, C, T, h, w), ["cond_mask"] (B, T), ["caption"], ["caption_mask"].
        Returns {"loss": scalar, "video": scalar} (the same value: stage I has one term).
        """
        x0 = batch["latents"]
        b = x0.shape[0]
        cond = batch["cond_mask"].to(x0.dtype)[:, None, None, :, None, None]  # (B, 1, 1, T, 1, 1)
        sigma = shift_sigmas(torch.rand(b, device=x0.device, dtype=x0.dtype), self.shift)
        eps = torch.randn_like(x0)
        s = sigma.view(b, 1, 1, 1, 1, 1)
        noisy = (1 - s) * x0 + s * eps
        # Memory frames stay clean up to a little noise, so the model does not over-trust them (GE's
        # first-frame noise); their timestep is 0 either way.
        memory = x0 + self.config.loss.first_frame_noise * torch.randn_like(x0)
        latents = cond * memory + (1 - cond) * noisy
        timestep = (1 - batch["cond_mask"].to(x0.dtype)) * sigma[:, None] * TIMESTEP_SCALE  # (B, T)

        caption, caption_mask = batch["caption"], batch["caption_mask"]
        if self.training and self.config.loss.caption_dropout > 0:
            keep = torch.rand(b, device=x0.device) >= self.config.loss.caption_dropout
            caption = caption * keep[:, None, None].to(caption.dtype)
            caption_mask = caption_mask & keep[:, None]

        velocity, _ = self.backbone(latents, timestep, caption, caption_mask)
        loss = _masked_mse(velocity, eps - x0, 1 - cond)
        return {"loss": loss, "video": loss.detach()}

    # -- stage II -------------------------------------------------------------------------------------

    def backbone_features(
        self, batch: dict[str, Tensor], *, generator: torch.Generator | None = None
    ) -> list[Tensor]:
        """Per-layer backbone hidden states for the expert; without gradients unless stage II trains the backbone
        too (`optim.backbone_lr_scale` > 0) and this is a training step.

        Future latent frames are pure noise (sigma = 1, timestep 1000), memory frames clean (timestep 0),
        as in GE-Act's action training and at inference (drawn from `generator`, default torch's global one).
        Returns `layers` tensors (B, V*T*h*w, hidden).
        """
        x0 = batch["latents"]
        cond = batch["cond_mask"].to(x0.dtype)
        noise = torch.randn(x0.shape, generator=generator, device=x0.device, dtype=x0.dtype)
        latents = torch.where(cond[:, None, None, :, None, None] > 0, x0, noise)
        timestep = (1 - cond) * TIMESTEP_SCALE
        grad = self.training and self.config.optim.backbone_lr_scale > 0 and torch.is_grad_enabled()
        with torch.set_grad_enabled(grad):
            _, hidden = self.backbone(
                latents, timestep, batch["caption"], batch["caption_mask"], return_hidden_states=True
            )
        return hidden

    def stage2_loss(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        """Flow matching on z0 = [action; force; state] chunks, conditioned on the frozen backbone.

        Uses the stage-I keys plus "state" (B, 16), "actions" (B, H, 7), "force" (B, H, 3), "future_state"
        (B, H, 16), "action_pad" (B, H) and, under late fusion, "tactile" (B, L_t, C).
        Returns {"loss", "action", "state", "force"} scalars; loss = action + l1 state + l2 force, and the
        force term is 0 (not computed) when loss.force_weight is 0 or data.use_force is False. Then the force
        channels are zeros in the expert's input too, here and in `predict_chunk`: the ablation removes the force
        objective and every path by which the measured force could reach the expert (issue 15).
        """
        hidden = self.backbone_features(batch)
        actions = batch["actions"]
        b, horizon, _ = actions.shape
        predicts_force = self.config.predicts_force
        force = batch["force"] if predicts_force else actions.new_zeros(b, horizon, FORCE_DIM)
        z0 = torch.cat([actions, force, batch["future_state"]], dim=-1)  # (B, H, 26)
        sigma = shift_sigmas(torch.rand(b, device=z0.device, dtype=z0.dtype), self.shift)
        eps = torch.randn_like(z0)
        noisy = self._mask_force((1 - sigma[:, None, None]) * z0 + sigma[:, None, None] * eps)
        velocity = self.expert(
            noisy, batch["state"], sigma * TIMESTEP_SCALE, hidden, tactile=self._tactile(batch)
        )
        target = eps - z0
        valid = (~batch["action_pad"]).to(z0.dtype)[:, :, None]  # (B, H, 1)

        action_loss = _masked_mse(velocity[..., ACTION], target[..., ACTION], valid)
        state_loss = _masked_mse(velocity[..., STATE], target[..., STATE], valid)
        loss = action_loss + self.config.loss.state_weight * state_loss
        force_loss = z0.new_zeros(())
        if predicts_force:
            force_loss = _masked_mse(velocity[..., FORCE], target[..., FORCE], valid)
            loss = loss + self.config.loss.force_weight * force_loss
        return {
            "loss": loss,
            "action": action_loss.detach(),
            "state": state_loss.detach(),
            "force": force_loss.detach(),
        }

    @torch.no_grad()
    def predict_chunk(
        self,
        batch: dict[str, Tensor],
        steps: int = 10,
        *,
        generator: torch.Generator | None = None,
        noise: float = 1.0,
    ) -> dict[str, Tensor]:
        """One action chunk: the backbone once (its hidden states cached), then `steps` Euler steps of the expert.

        The flow starts from Gaussian noise scaled by `noise`: 1 samples the learned distribution of chunks,
        0 starts every chunk from the noise's mean (for an undertrained expert, the average of what it learned).
        Both draws (the flow's start and the backbone's future frames) come from `generator`.

        Uses "latents", "cond_mask", "caption", "caption_mask", "state" (B, 16) and, under late fusion,
        "tactile". Returns {"action": (B, H, 7), "force": (B, H, 3), "state": (B, H, 16)}, normalised; "force" is
        absent when the model predicts none (`TrainConfig.predicts_force`).
        """
        hidden = self.backbone_features(batch, generator=generator)
        state = batch["state"]
        b, horizon = state.shape[0], self.config.data.action_horizon
        z = noise * torch.randn(
            b,
            horizon,
            ACTION_DIM + FORCE_DIM + state.shape[1],
            generator=generator,
            device=state.device,
            dtype=state.dtype,
        )
        sigmas = shift_sigmas(
            torch.linspace(1.0, 0.0, steps + 1, device=state.device, dtype=state.dtype), self.shift
        )
        z = self._mask_force(z)
        for sigma, sigma_next in itertools.pairwise(sigmas):
            velocity = self.expert(
                z, state, sigma.expand(b) * TIMESTEP_SCALE, hidden, tactile=self._tactile(batch)
            )
            # an Euler step towards sigma = 0 (the data)
            z = self._mask_force(z + (sigma_next - sigma) * velocity)
        out = {"action": z[..., ACTION], "state": z[..., STATE]}
        if self.config.predicts_force:
            out["force"] = z[..., FORCE]
        return out

    # -- what trains ----------------------------------------------------------------------------------

    def trainable_parameters(self, stage: int) -> list[nn.Parameter]:
        """Stage 1: the backbone's parameters; stage 2: the expert's (and the backbone's, after them, when
        `optim.backbone_lr_scale` > 0; else the backbone is frozen)."""
        if stage not in (1, 2):
            raise ValueError(f"stage must be 1 or 2, got {stage}")
        if stage == 1:
            return list(self.backbone.parameters())
        both = self.config.optim.backbone_lr_scale > 0
        return [*self.expert.parameters(), *(self.backbone.parameters() if both else ())]

    def parameter_groups(self, stage: int) -> list[dict[str, Any]]:
        """The optimiser's groups for `stage`: every trainable parameter at `optim.lr`, except stage II's
        backbone (when it trains) at `optim.backbone_lr_scale` times it (the scheduler scales both alike)."""
        trainable = [p for p in self.trainable_parameters(stage) if p.requires_grad]
        backbone = {id(p) for p in self.backbone.parameters()} if stage == 2 else set()
        lr = self.config.optim.lr
        groups = [{"params": [p for p in trainable if id(p) not in backbone], "lr": lr}]
        if any(id(p) in backbone for p in trainable):
            scaled = lr * self.config.optim.backbone_lr_scale
            groups.append({"params": [p for p in trainable if id(p) in backbone], "lr": scaled})
        return groups

    def freeze_for(self, stage: int) -> None:
        """Set requires_grad so that only `trainable_parameters(stage)` receive gradients."""
        trainable = {id(p) for p in self.trainable_parameters(stage)}
        for p in self.parameters():
            p.requires_grad_(id(p) in trainable)


# -- weight loading -------------------------------------------------------------------------------------

# Wrappers GE / accelerate / diffusers checkpoints put around the transformer's own key names.
_PREFIXES = ("module.", "model.", "transformer.", "backbone.", "video_model.")


@dataclass
class LoadReport:
    """What `load_backbone_checkpoint` did: keys the checkpoint lacked, had extra, or had at another shape."""

    loaded: list[str] = field(default_factory=list)
    missing: list[str] = field(default_factory=list)  # backbone keys left at their initial values
    unexpected: list[str] = field(default_factory=list)  # checkpoint keys with no backbone counterpart
    mismatched: list[tuple[str, tuple[int, ...], tuple[int, ...]]] = field(
        default_factory=list
    )  # (key, ckpt, model)

    def summary(self) -> str:
        """A few lines for the operator's log."""
        lines = [
            f"loaded {len(self.loaded)} tensors; {len(self.missing)} missing, {len(self.unexpected)} unexpected, "
            f"{len(self.mismatched)} mis-shaped (skipped)"
        ]
        lines += [f"  missing     {k}" for k in self.missing[:20]]
        lines += [f"  unexpected  {k}" for k in self.unexpected[:20]]
        lines += [
            f"  mis-shaped  {k}: checkpoint {tuple(c)} vs model {tuple(m)}"
            for k, c, m in self.mismatched[:20]
        ]
        return "\n".join(lines)


def _backbone_key(key: str) -> str:
    """A checkpoint key as our backbone names it: our modules keep diffusers' LTX names, minus wrappers."""
    stripped = True
    while stripped:
        stripped = False
        for prefix in _PREFIXES:
            if key.startswith(prefix):
                key, stripped = key[len(prefix) :], True
    return key


def load_backbone_checkpoint(model: VTAM | MultiViewBackbone, path: str | Path) -> LoadReport:
    """Load a GE-base / diffusers LTX-Video transformer safetensors file (a local path) into the backbone.

    Keys are matched by name (diffusers' `LTXVideoTransformer3DModel` names: `proj_in`, `time_embed`,
    `caption_projection`, `transformer_blocks.N.*`, `scale_shift_table`, `proj_out`); tensors whose shape
    differs are skipped and reported rather than raising. The view embedding is new, so it is reported
    missing against a plain LTX checkpoint.
    """
    backbone = model.backbone if isinstance(model, VTAM) else model
    own = backbone.state_dict()
    report = LoadReport()
    to_load: dict[str, Tensor] = {}
    for key, tensor in load_file(str(path)).items():
        name = _backbone_key(key)
        if name not in own:
            report.unexpected.append(key)
        elif tuple(tensor.shape) != tuple(own[name].shape):
            report.mismatched.append((name, tuple(tensor.shape), tuple(own[name].shape)))
        else:
            to_load[name] = tensor
    backbone.load_state_dict(to_load, strict=False)
    report.loaded = sorted(to_load)
    report.missing = sorted(k for k in own if k not in to_load and k not in {m[0] for m in report.mismatched})
    return report

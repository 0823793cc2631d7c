"""The multi-view video backbone (stage I): LTX-Video's transformer with views stacked in the batch.

Each view (front camera, wrist camera, GelSight) is a separate LTX-Video latent clip. Most blocks attend
within one view, `(b v) l c`; blocks 0, k, 2k, ... (k = `model.cross_view_every`) attend across the
concatenated views, `b (v l) c`. RoPE coordinates are computed per view, so a token's position is the
same in both layouts: the model tells views apart only through the learned view embedding, which goes into
the AdaLN modulation rather than into the tokens.

Module names follow diffusers' `LTXVideoTransformer3DModel` (`proj_in`, `time_embed`, `caption_projection`,
`transformer_blocks.N`, `scale_shift_table`, `proj_out`) so that a GE-base / LTX-Video checkpoint loads
onto it key for key (`train.model.load_backbone_checkpoint`).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from diffusers.models.embeddings import PixArtAlphaTextProjection
from diffusers.models.normalization import AdaLayerNormSingle
from diffusers.models.transformers.transformer_ltx import LTXVideoRotaryPosEmbed, LTXVideoTransformerBlock
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint

from train.config import ModelConfig

# LTX-Video's video clips are 30 fps; GE passes rope_interpolation_scale = (8 / 30, 32, 32) for LTX's VAE.
VIDEO_FPS = 30.0


class MultiViewBackbone(nn.Module):
    """LTX-Video transformer over `views` latent clips with alternating intra- / cross-view attention.

    Args:
        model: the model config (width, depth, heads, caption and latent widths, cross-view period).
        view_ids: the view-embedding row of each backbone view, in input order (V entries, each
            < model.max_views); `VTAM` uses the view's index in `config.VIEWS`, so "tactile" keeps its
            embedding whether or not the other views are present (ablations).
    """

    view_ids: Tensor  # (V,) long, a non-persistent buffer

    def __init__(self, model: ModelConfig, view_ids: Sequence[int]) -> None:
        super().__init__()
        if not view_ids or not all(0 <= i < model.max_views for i in view_ids):
            raise ValueError(f"view_ids {list(view_ids)} must be non-empty, each in 0..{model.max_views - 1}")
        hidden = model.hidden
        self.num_views = len(view_ids)
        self.register_buffer("view_ids", torch.tensor(list(view_ids), dtype=torch.long), persistent=False)
        self.hidden = hidden
        self.activation_checkpointing = model.activation_checkpointing
        # Which blocks see all views at once; a plain attribute so that tests and ablations can change it.
        self.cross_view_blocks: tuple[int, ...] = tuple(range(0, model.layers, model.cross_view_every))
        self.rope_interpolation_scale = (
            model.temporal_compression / VIDEO_FPS,
            float(model.token_size),
            float(model.token_size),
        )
        # a token is p x p latent cells of one latent frame (`model.token_patch`; LTX-Video's is 1)
        self.patch = model.token_patch
        cell = model.latent_channels * self.patch**2
        self.proj_in = nn.Linear(cell, hidden)
        self.time_embed = AdaLayerNormSingle(hidden, use_additional_conditions=False)
        self.caption_projection = PixArtAlphaTextProjection(
            in_features=model.caption_channels, hidden_size=model.cross_attention_dim
        )
        # The view embedding shifts the 6 AdaLN modulation vectors of every block (shift/scale/gate x 2).
        # Its output layer starts at zero, so a freshly loaded LTX checkpoint computes exactly what it did.
        self.view_embedding = nn.Embedding(model.max_views, hidden)
        view_out = nn.Linear(hidden, 6 * hidden)
        nn.init.zeros_(view_out.weight)
        nn.init.zeros_(view_out.bias)
        self.view_modulation = nn.Sequential(nn.SiLU(), view_out)
        self.rope = LTXVideoRotaryPosEmbed(dim=hidden, base_num_frames=20, base_height=2048, base_width=2048)
        self.transformer_blocks = nn.ModuleList(
            LTXVideoTransformerBlock(
                dim=hidden,
                num_attention_heads=model.heads,
                attention_head_dim=model.head_dim,
                cross_attention_dim=model.cross_attention_dim,
            )
            for _ in range(model.layers)
        )
        self.scale_shift_table = nn.Parameter(torch.randn(2, hidden) / hidden**0.5)
        self.norm_out = nn.LayerNorm(hidden, eps=1e-6, elementwise_affine=False)
        self.proj_out = nn.Linear(hidden, cell)

    def forward(
        self,
        latents: Tensor,
        timestep: Tensor,
        caption: Tensor,
        caption_mask: Tensor,
        *,
        return_hidden_states: bool = False,
    ) -> tuple[Tensor, list[Tensor]]:
        """Predict the flow-matching velocity of every latent token.

        Args:
            latents: (B, V, C, T, h, w) normalised latents (noisy future frames, clean memory frames).
            timestep: (B, T) or (B, V, T) per latent frame, sigma * 1000; memory frames get 0.
            caption: (B, L, caption_channels) precomputed text embeddings.
            caption_mask: (B, L) bool, True where the caption token is real.
            return_hidden_states: also return every block's output (for the action expert).

        Returns:
            velocity (B, V, C, T, h, w) and, if asked, a list of `layers` tensors (B, V*T*h*w, hidden)
            (otherwise an empty list).
        """
        b, v, c, t, lh, lw = latents.shape
        if v != self.num_views:
            raise ValueError(f"latents have {v} views, the backbone was built for {self.num_views}")
        p = self.patch
        h, w = lh // p, lw // p  # the token grid
        tokens_per_view = t * h * w
        # (B, V, C, T, h p, w p) -> (B*V, T*h*w, C p p), token order (t, h, w) as LTX packs it.
        packed = latents.reshape(b * v, c, t, h, p, w, p).permute(0, 2, 3, 5, 1, 4, 6)
        x = self.proj_in(packed.reshape(b * v, tokens_per_view, c * p * p))

        # Timesteps are per latent frame: embed B*V*T of them, then repeat over the h*w tokens of a frame.
        frame_t = timestep.expand(b, v, t) if timestep.dim() == 3 else timestep[:, None].expand(b, v, t)
        temb_frames, emb_frames = self.time_embed(
            frame_t.flatten(), batch_size=b * v * t, hidden_dtype=x.dtype
        )[:2]
        view_ids = self.view_ids.to(latents.device).repeat(b)  # (B*V,) embedding row of each stacked clip
        view_mod = self.view_modulation(self.view_embedding(view_ids))  # (B*V, 6*hidden)
        temb_frames = temb_frames.view(b * v, t, -1) + view_mod[:, None]
        temb = temb_frames.repeat_interleave(h * w, dim=1)  # (B*V, L, 6*hidden)
        embedded = emb_frames.view(b * v, t, -1).repeat_interleave(h * w, dim=1)  # (B*V, L, hidden)

        cos, sin = self.rope(x[:1], t, h, w, self.rope_interpolation_scale)  # (1, L, hidden), same per view
        rope_intra = (cos.expand(b * v, -1, -1), sin.expand(b * v, -1, -1))
        rope_cross = (cos.repeat(1, v, 1).expand(b, -1, -1), sin.repeat(1, v, 1).expand(b, -1, -1))

        text = self.caption_projection(caption)  # (B, L_c, cross_attention_dim)
        # Additive attention bias as LTX builds it: 0 for real tokens, -10000 for padding. (B, 1, L_c)
        text_bias = ((1.0 - caption_mask.to(x.dtype)) * -10000.0)[:, None]
        text_intra, bias_intra = text.repeat_interleave(v, dim=0), text_bias.repeat_interleave(v, dim=0)
        temb_cross = temb.reshape(b, v * tokens_per_view, -1)

        hidden_states: list[Tensor] = []
        for index, block in enumerate(self.transformer_blocks):
            if index in self.cross_view_blocks:
                x = self._run(
                    block, x.reshape(b, v * tokens_per_view, -1), text, temb_cross, rope_cross, text_bias
                )
                x = x.reshape(b * v, tokens_per_view, -1)
            else:
                x = self._run(block, x, text_intra, temb, rope_intra, bias_intra)
            if return_hidden_states:
                hidden_states.append(x.reshape(b, v * tokens_per_view, -1))

        shift, scale = (self.scale_shift_table[None, None] + embedded[:, :, None]).unbind(dim=2)
        out = self.proj_out(self.norm_out(x) * (1 + scale) + shift)  # (B*V, L, C p p)
        velocity = (
            out.reshape(b, v, t, h, w, c, p, p).permute(0, 1, 5, 2, 3, 6, 4, 7).reshape(b, v, c, t, lh, lw)
        )
        return velocity, hidden_states

    def _run(
        self,
        block: nn.Module,
        x: Tensor,
        text: Tensor,
        temb: Tensor,
        rope: tuple[Tensor, Tensor],
        text_bias: Tensor,
    ) -> Tensor:
        """One LTX block; recomputed in the backward pass when activation checkpointing is on."""
        if self.activation_checkpointing and torch.is_grad_enabled():
            out = checkpoint(block, x, text, temb, rope, text_bias, use_reentrant=False)
        else:
            out = block(x, text, temb, rope, text_bias)
        assert isinstance(out, Tensor)
        return out

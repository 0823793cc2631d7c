"""The action expert (stage II): a narrow transformer beside the backbone, one block per backbone block.

Tokens: a condition token c = [0_(7+3); s_t] (timestep 0, dropped from the output), then H noisy tokens
z_t = [action 7; force 3; state 16]. Block i self-attends over these tokens (1-D RoPE), cross-attends to the
output of backbone block i (all views concatenated), and, under late fusion, to the tactile latent tokens.
With `model.expert_token_positions` each backbone token carries a fixed sin-cos code of where it is (view,
latent frame, row, column) into that cross-attention (`token_positions`).
"""

from __future__ import annotations

import torch
from diffusers.models.attention import FeedForward
from diffusers.models.normalization import AdaLayerNormSingle, RMSNorm
from diffusers.models.transformers.transformer_ltx import LTXAttention, LTXVideoRotaryPosEmbed
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint

from train.config import ACTION_DIM, FORCE_DIM, STATE_DIM, ModelConfig

CHUNK_CHANNELS = ACTION_DIM + FORCE_DIM + STATE_DIM  # 26: [action; force; state] per step


def token_positions(grid: tuple[int, int, int, int], width: int) -> Tensor:
    """(V*T*h*w, width) sin-cos codes of the backbone's tokens, in its order (view, latent frame, row, column).

    Each of the four coordinates gets a quarter of the channels (sines and cosines of 10000^(-2k/d)-spaced
    frequencies, as in the Transformer's position encoding); channels left over are zero."""
    quarter = (width // 8) * 2
    coords = torch.cartesian_prod(*(torch.arange(n, dtype=torch.float32) for n in grid))  # (L, 4)
    freqs = 10000.0 ** (-torch.arange(quarter // 2, dtype=torch.float32) / max(quarter // 2, 1))
    angles = coords[:, :, None] * freqs  # (L, 4, quarter/2)
    codes = torch.cat([angles.sin(), angles.cos()], dim=-1).flatten(1)  # (L, 4 * quarter)
    return torch.nn.functional.pad(codes, (0, width - codes.shape[1]))


class ExpertBlock(nn.Module):
    """RMSNorm + AdaLN self-attention (RoPE), cross-attention to video (+ tactile), gated-GELU FFN (4x)."""

    def __init__(self, width: int, heads: int, video_width: int, *, tactile: bool) -> None:
        super().__init__()
        head_dim = width // heads
        self.norm1 = RMSNorm(width, eps=1e-6, elementwise_affine=False)
        self.attn1 = LTXAttention(query_dim=width, heads=heads, kv_heads=heads, dim_head=head_dim)
        # The backbone is wider than the expert: project its hidden states once, then attend at width.
        self.video_proj = nn.Linear(video_width, width)
        self.norm2 = RMSNorm(width, eps=1e-6, elementwise_affine=False)
        self.attn2 = LTXAttention(query_dim=width, heads=heads, kv_heads=heads, dim_head=head_dim)
        self.attn_tactile = (
            LTXAttention(query_dim=width, heads=heads, kv_heads=heads, dim_head=head_dim) if tactile else None
        )
        self.norm3 = RMSNorm(width, eps=1e-6, elementwise_affine=False)
        self.ff = FeedForward(width, mult=4, activation_fn="geglu")
        self.scale_shift_table = nn.Parameter(torch.randn(6, width) / width**0.5)

    def forward(
        self,
        x: Tensor,
        video: Tensor,
        temb: Tensor,
        rope: tuple[Tensor, Tensor],
        tactile: Tensor | None = None,
        video_positions: Tensor | None = None,
    ) -> Tensor:
        """x: (B, 1+H, width); video: (B, L_v, video_width); temb: (B, 1+H, 6*width); tactile (B, L_t, width);
        video_positions (L_v, width), added to the projected video tokens."""
        b, n, _ = x.shape
        mods = self.scale_shift_table[None, None] + temb.reshape(b, n, 6, -1)
        shift_msa, scale_msa, gate_msa, shift_mlp, scale_mlp, gate_mlp = mods.unbind(dim=2)
        x = x + gate_msa * self.attn1(self.norm1(x) * (1 + scale_msa) + shift_msa, image_rotary_emb=rope)
        query = self.norm2(x)
        keys = self.video_proj(video)
        if video_positions is not None:
            keys = keys + video_positions
        x = x + self.attn2(query, encoder_hidden_states=keys)
        if self.attn_tactile is not None and tactile is not None:
            x = x + self.attn_tactile(query, encoder_hidden_states=tactile)
        return x + gate_mlp * self.ff(self.norm3(x) * (1 + scale_mlp) + shift_mlp)


class ActionExpert(nn.Module):
    """Flow-matching velocity of an action chunk, conditioned on the state and the backbone's hidden states.

    Args:
        model: the model config (depth = model.layers, width = model.expert_width, model.expert_heads).
        horizon: the action chunk length H (sets the RoPE position scale).
        tactile_channels: latent channels of the tactile tokens under late fusion; None without it.
        video_grid: (views, latent frames, rows, columns) of the backbone's tokens; needed (and used) only with
            `model.expert_token_positions`.
    """

    video_positions: Tensor | None  # (L_v, width), a non-persistent buffer

    def __init__(
        self,
        model: ModelConfig,
        horizon: int,
        *,
        tactile_channels: int | None = None,
        video_grid: tuple[int, int, int, int] | None = None,
    ) -> None:
        super().__init__()
        width = model.expert_width
        if model.expert_token_positions and video_grid is None:
            raise ValueError("model.expert_token_positions needs the backbone's video_grid (V, T, h, w)")
        positions = (
            token_positions(video_grid, width) if model.expert_token_positions and video_grid else None
        )
        self.register_buffer("video_positions", positions, persistent=False)
        self.activation_checkpointing = model.activation_checkpointing
        self.proj_in = nn.Linear(CHUNK_CHANNELS, width)
        self.time_embed = AdaLayerNormSingle(width, use_additional_conditions=False)
        # 1-D RoPE from LTX's 3-D one: positions on the frame axis, height and width coordinates fixed at 0
        # (a constant rotation of q and k alike, which leaves q.k unchanged).
        self.rope = LTXVideoRotaryPosEmbed(
            dim=width, base_num_frames=horizon + 1, base_height=1, base_width=1
        )
        self.tactile_proj = nn.Linear(tactile_channels, width) if tactile_channels is not None else None
        self.blocks = nn.ModuleList(
            ExpertBlock(width, model.expert_heads, model.hidden, tactile=tactile_channels is not None)
            for _ in range(model.layers)
        )
        self.scale_shift_table = nn.Parameter(torch.randn(2, width) / width**0.5)
        self.norm_out = nn.LayerNorm(width, eps=1e-6, elementwise_affine=False)
        self.proj_out = nn.Linear(width, CHUNK_CHANNELS)

    def forward(
        self,
        noisy: Tensor,
        state: Tensor,
        timestep: Tensor,
        video_hidden: list[Tensor],
        *,
        tactile: Tensor | None = None,
    ) -> Tensor:
        """Velocity of the chunk.

        Args:
            noisy: (B, H, 26) z_t = [action; force; state] at noise level sigma.
            state: (B, 16) current proprioceptive state s_t (the condition token).
            timestep: (B,) sigma * 1000 of the chunk tokens (the condition token gets 0).
            video_hidden: `layers` tensors (B, L_v, hidden), the backbone block outputs.
            tactile: (B, L_t, latent_channels) tactile tokens for late fusion, or None.

        Returns:
            (B, H, 26) velocity; the condition token is not part of it.
        """
        if len(video_hidden) != len(self.blocks):
            raise ValueError(
                f"{len(video_hidden)} backbone hidden states for {len(self.blocks)} expert blocks"
            )
        b, horizon, _ = noisy.shape
        condition = torch.cat([state.new_zeros(b, 1, ACTION_DIM + FORCE_DIM), state[:, None]], dim=-1)
        x = self.proj_in(torch.cat([condition, noisy], dim=1))  # (B, 1+H, width)
        token_t = torch.cat([timestep.new_zeros(b, 1), timestep[:, None].expand(b, horizon)], dim=1)
        temb, embedded = self.time_embed(
            token_t.flatten(), batch_size=b * (1 + horizon), hidden_dtype=x.dtype
        )[:2]
        temb, embedded = temb.view(b, 1 + horizon, -1), embedded.view(b, 1 + horizon, -1)
        positions = torch.arange(1 + horizon, device=x.device, dtype=torch.float32)
        coords = torch.stack([positions, torch.zeros_like(positions), torch.zeros_like(positions)])[None]
        rope = self.rope(x[:1], video_coords=coords)  # (1, 1+H, width) each; broadcasts over the batch
        tactile_tokens = (
            self.tactile_proj(tactile) if self.tactile_proj is not None and tactile is not None else None
        )

        where = self.video_positions
        if where is not None and where.shape[0] != video_hidden[0].shape[1]:
            raise ValueError(
                f"{video_hidden[0].shape[1]} backbone tokens for the expert's {where.shape[0]} positions"
            )
        for block, video in zip(self.blocks, video_hidden, strict=True):
            if self.activation_checkpointing and torch.is_grad_enabled():
                x = checkpoint(block, x, video, temb, rope, tactile_tokens, where, use_reentrant=False)
            else:
                x = block(x, video, temb, rope, tactile_tokens, where)

        shift, scale = (self.scale_shift_table[None, None] + embedded[:, :, None]).unbind(dim=2)
        out = self.proj_out(self.norm_out(x) * (1 + scale) + shift)
        return out[:, 1:]  # drop the condition token

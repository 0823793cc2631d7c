"""The VTAM model on the `tiny` preset (CPU, seconds): shapes, loss masks, freezing, view mixing, loading."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch
from safetensors.torch import save_file
from torch import Tensor, nn

from train.config import PRESETS, TrainConfig, with_ablation
from train.model import VTAM, load_backbone_checkpoint

B = 2
TINY = PRESETS["tiny"]


@pytest.fixture(autouse=True, scope="module")
def one_thread() -> Iterator[None]:
    """These tensors are tiny: thread start-up costs more than it saves, and more so on a shared CPU."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def latent_frames(config: TrainConfig) -> int:
    """Memory frames (one latent each) + the future clip's latent frames."""
    return (
        config.data.memory_frames + 1 + (config.data.future_frames - 1) // config.model.temporal_compression
    )


def make_batch(config: TrainConfig, *, seed: int = 0) -> dict[str, Tensor]:
    """A random batch with every key stage I, stage II and predict_chunk read."""
    g = torch.Generator().manual_seed(seed)
    m, d = config.model, config.data
    t = latent_frames(config)
    h, w = d.height // m.spatial_compression, d.width // m.spatial_compression
    horizon = d.action_horizon
    cond = torch.zeros(B, t, dtype=torch.bool)
    cond[:, : d.memory_frames] = True
    pad = torch.zeros(B, horizon, dtype=torch.bool)
    pad[1, -2:] = True  # the second sample's episode ended two steps early
    caption_mask = torch.ones(B, m.caption_tokens, dtype=torch.bool)
    caption_mask[0, -1] = False
    batch = {
        "latents": torch.randn(B, len(d.views), m.latent_channels, t, h, w, generator=g),
        "cond_mask": cond,
        "caption": torch.randn(B, m.caption_tokens, m.caption_channels, generator=g),
        "caption_mask": caption_mask,
        "state": torch.randn(B, 16, generator=g),
        "actions": torch.randn(B, horizon, 7, generator=g),
        "force": torch.randn(B, horizon, 3, generator=g),
        "future_state": torch.randn(B, horizon, 16, generator=g),
        "action_pad": pad,
    }
    if d.tactile_at_action_head:
        batch["tactile"] = torch.randn(B, t * h * w, m.latent_channels, generator=g)
    return batch


def variant(config: TrainConfig = TINY, **model_fields: object) -> TrainConfig:
    return dataclasses.replace(config, model=dataclasses.replace(config.model, **model_fields))  # type: ignore[arg-type]


def build(config: TrainConfig = TINY, *, seed: int = 0) -> VTAM:
    torch.manual_seed(seed)
    return VTAM(config)


def test_shapes() -> None:
    model = build().eval()
    batch = make_batch(TINY)
    latents = batch["latents"]
    b, v, _, t, h, w = latents.shape
    timestep = (~batch["cond_mask"]).float() * 500.0
    velocity, hidden = model.backbone(
        latents, timestep, batch["caption"], batch["caption_mask"], return_hidden_states=True
    )
    assert velocity.shape == latents.shape
    assert len(hidden) == TINY.model.layers
    assert all(x.shape == (b, v * t * h * w, TINY.model.hidden) for x in hidden)
    assert model.backbone(latents, timestep, batch["caption"], batch["caption_mask"])[1] == []

    chunk = model.predict_chunk(batch, steps=3)
    horizon = TINY.data.action_horizon
    assert {k: tuple(x.shape) for k, x in chunk.items()} == {
        "action": (B, horizon, 7),
        "force": (B, horizon, 3),
        "state": (B, horizon, 16),
    }
    assert set(model.stage1_loss(batch)) == {"loss", "video"}
    assert set(model.stage2_loss(batch)) == {"loss", "action", "state", "force"}


def test_condition_token_is_not_in_the_prediction() -> None:
    model = build().eval()
    batch = make_batch(TINY)
    hidden = model.backbone_features(batch)
    horizon = TINY.data.action_horizon
    noisy = torch.randn(B, horizon, 26)
    out = model.expert(noisy, batch["state"], torch.full((B,), 700.0), hidden)
    assert out.shape == (B, horizon, 26)  # H outputs for H noisy tokens: the condition token is dropped
    # ... but it conditions them: another current state changes the prediction.
    other = model.expert(noisy, batch["state"] + 1.0, torch.full((B,), 700.0), hidden)
    assert not torch.allclose(out, other)


def test_conditioning_frames_get_no_loss() -> None:
    """Garbage in the model's output at memory frames leaves the stage-I loss exactly as it was."""
    model = build().train()
    batch = make_batch(TINY)
    cond = batch["cond_mask"]

    def garbage_at_memory_frames(_: nn.Module, __: object, output: tuple[Tensor, list[Tensor]]) -> object:
        velocity = output[0].clone()
        velocity[:, :, :, cond[0]] = 1e4
        return velocity, output[1]

    torch.manual_seed(1)
    clean = model.stage1_loss(batch)["loss"]
    handle = model.backbone.register_forward_hook(garbage_at_memory_frames)
    torch.manual_seed(1)
    spoiled = model.stage1_loss(batch)["loss"]
    handle.remove()
    assert torch.equal(clean, spoiled)

    # And the loss's gradient w.r.t. the velocity at memory frames is exactly zero.
    captured: dict[str, Tensor] = {}

    def keep_grad(_: nn.Module, __: object, output: tuple[Tensor, list[Tensor]]) -> None:
        output[0].retain_grad()
        captured["velocity"] = output[0]

    handle = model.backbone.register_forward_hook(keep_grad)
    model.stage1_loss(batch)["loss"].backward()
    handle.remove()
    grad = captured["velocity"].grad
    assert grad is not None
    assert torch.count_nonzero(grad[:, :, :, cond[0]]) == 0
    assert torch.count_nonzero(grad[:, :, :, ~cond[0]]) > 0


def test_stage2_leaves_the_backbone_untouched() -> None:
    model = build().train()
    model.freeze_for(2)
    before = {k: p.detach().clone() for k, p in model.backbone.named_parameters()}
    expert_before = [p.detach().clone() for p in model.expert.parameters()]
    optimizer = torch.optim.AdamW(model.trainable_parameters(2), lr=1e-3)
    assert {id(p) for p in model.trainable_parameters(2)} == {id(p) for p in model.expert.parameters()}
    model.stage2_loss(make_batch(TINY))["loss"].backward()
    optimizer.step()
    for name, p in model.backbone.named_parameters():
        assert p.grad is None, name
        assert not p.requires_grad, name
        assert torch.equal(p, before[name]), name
    assert any(not torch.equal(p, q) for p, q in zip(model.expert.parameters(), expert_before, strict=True))
    model.freeze_for(1)
    assert all(p.requires_grad for p in model.backbone.parameters())
    assert not any(p.requires_grad for p in model.expert.parameters())


def test_stage2_trains_the_backbone_too_at_its_scaled_lr_when_asked() -> None:
    config = dataclasses.replace(TINY, optim=dataclasses.replace(TINY.optim, backbone_lr_scale=0.1))
    model = build(config).train()
    model.freeze_for(2)
    groups = model.parameter_groups(2)
    assert [g["lr"] for g in groups] == [pytest.approx(config.optim.lr), pytest.approx(config.optim.lr * 0.1)]
    assert {id(p) for p in groups[1]["params"]} == {id(p) for p in model.backbone.parameters()}
    before = {k: p.detach().clone() for k, p in model.backbone.named_parameters()}
    optimizer = torch.optim.AdamW(groups)
    model.stage2_loss(make_batch(config))["loss"].backward()
    optimizer.step()
    changed = [k for k, p in model.backbone.named_parameters() if not torch.equal(p, before[k])]
    assert "proj_in.weight" in changed  # the action loss reaches what the backbone makes of the latents
    # a model in eval mode (inference, the policy) never builds a graph through it
    assert all(not h.requires_grad for h in model.eval().backbone_features(make_batch(config)))


def _view1_output(model: VTAM, latents: Tensor, batch: dict[str, Tensor]) -> Tensor:
    timestep = (~batch["cond_mask"]).float() * 500.0
    with torch.no_grad():
        return model.backbone(latents, timestep, batch["caption"], batch["caption_mask"])[0][:, 1]


def test_cross_view_blocks_mix_views() -> None:
    model = build().eval()
    batch = make_batch(TINY)
    changed = batch["latents"].clone()
    changed[:, 0] += 1.0  # only view 0 changes

    assert model.backbone.cross_view_blocks == (0,)  # tiny: 2 layers, cross_view_every 2
    assert not torch.allclose(
        _view1_output(model, batch["latents"], batch), _view1_output(model, changed, batch)
    )

    model.backbone.cross_view_blocks = ()  # every block intra-view: views never meet
    torch.testing.assert_close(
        _view1_output(model, batch["latents"], batch), _view1_output(model, changed, batch), rtol=0, atol=1e-6
    )


def test_cross_view_block_indices() -> None:
    # Blocks 0, k, 2k, ... (the paper's 28 layers with k = 3: 0, 3, ..., 27). Block 0 is always one, so a
    # period longer than the depth still leaves exactly one cross-view block.
    assert build(variant(layers=4, cross_view_every=2)).backbone.cross_view_blocks == (0, 2)
    assert build(variant(layers=2, cross_view_every=5)).backbone.cross_view_blocks == (0,)
    paper = PRESETS["paper"].model
    assert tuple(range(0, paper.layers, paper.cross_view_every))[-1] == 27


def test_vision_only_has_two_views() -> None:
    config = dataclasses.replace(TINY, data=dataclasses.replace(TINY.data, views=("front", "wrist")))
    model = build(config)
    assert model.backbone.num_views == 2
    batch = make_batch(config)
    assert batch["latents"].shape[1] == 2
    assert torch.isfinite(model.stage1_loss(batch)["loss"])
    # A view keeps its embedding row whichever other views are present.
    assert model.backbone.view_ids.tolist() == [0, 1]
    config = dataclasses.replace(TINY, data=dataclasses.replace(TINY.data, views=("front", "tactile")))
    assert build(config).backbone.view_ids.tolist() == [0, 2]


def test_no_force_reg_has_no_force_term() -> None:
    config = dataclasses.replace(
        TINY, loss=dataclasses.replace(TINY.loss, force_weight=0.0, state_weight=0.5)
    )
    out = build(config).stage2_loss(make_batch(config))
    assert out["force"] == 0
    torch.testing.assert_close(out["loss"], out["action"] + 0.5 * out["state"])

    with_force = build(TINY).stage2_loss(make_batch(TINY))
    assert with_force["force"] > 0
    torch.testing.assert_close(
        with_force["loss"], with_force["action"] + with_force["state"] + with_force["force"]
    )


def expert_inputs(model: VTAM) -> list[Tensor]:
    """Every `noisy` chunk (B, H, 26) the expert is given from now on."""
    seen: list[Tensor] = []
    model.expert.register_forward_pre_hook(lambda module, args: seen.append(args[0].detach().clone()))
    return seen


@pytest.mark.parametrize("ablation", ["no-force-reg", "vision-only"])
def test_without_the_force_target_the_expert_never_sees_a_force(ablation: str) -> None:
    """Issue 15: with force_weight = 0 the measured force rode into the expert through the noisy chunk in
    training, while at inference those channels were noise. Now they are zeros in both, and the loss cannot
    depend on the force at all."""
    config = with_ablation(TINY, ablation)
    model = build(config)
    batch = make_batch(config)
    seen = expert_inputs(model)
    losses = []
    for scale in (1.0, 100.0):
        torch.manual_seed(3)  # the same sigma and noise for both forces
        losses.append(model.stage2_loss({**batch, "force": batch["force"] * scale}))
    for key in ("loss", "action", "state"):
        torch.testing.assert_close(losses[0][key], losses[1][key])
    model.eval()
    out = model.predict_chunk(batch, steps=3)
    assert "force" not in out and out["action"].shape == (B, config.data.action_horizon, 7)
    assert len(seen) == 2 + 3
    assert all(torch.count_nonzero(noisy[..., 7:10]) == 0 for noisy in seen)
    assert all(torch.count_nonzero(noisy[..., :7]) > 0 for noisy in seen)

    full = build(TINY)
    seen = expert_inputs(full)
    batch = make_batch(TINY)
    full.stage2_loss(batch)
    full.eval()
    assert "force" in full.predict_chunk(batch, steps=2)
    assert all(torch.count_nonzero(noisy[..., 7:10]) > 0 for noisy in seen)


def test_padded_action_steps_get_no_loss() -> None:
    """Garbage in the expert's output at padded steps leaves every stage-II loss term as it was.

    (Padded steps are still tokens the expert attends to, as in GE-Act: the loader pads by repeating the
    last step, so they carry plausible values; only their error is excluded.)
    """
    model = build()
    batch = make_batch(TINY)
    pad = batch["action_pad"]

    def garbage_at_padding(_: nn.Module, __: object, output: Tensor) -> Tensor:
        output = output.clone()
        output[pad] = 1e4
        return output

    torch.manual_seed(3)
    reference = model.stage2_loss(batch)
    handle = model.expert.register_forward_hook(garbage_at_padding)
    torch.manual_seed(3)
    out = model.stage2_loss(batch)
    handle.remove()
    for key in ("loss", "action", "state", "force"):
        assert torch.equal(out[key], reference[key]), key


def test_late_fusion_uses_tactile_tokens() -> None:
    config = PRESETS["late-fusion"]
    config = dataclasses.replace(
        TINY, data=dataclasses.replace(TINY.data, views=config.data.views, tactile_at_action_head=True)
    )
    model = build(config).eval()
    batch = make_batch(config)
    assert model.backbone.num_views == 2
    torch.manual_seed(0)
    a = model.predict_chunk(batch, steps=2)["action"]
    torch.manual_seed(0)
    b = model.predict_chunk({**batch, "tactile": batch["tactile"] + 1.0}, steps=2)["action"]
    assert not torch.allclose(a, b)
    assert torch.isfinite(model.stage2_loss(batch)["loss"])
    with pytest.raises(KeyError, match="tactile"):
        model.stage2_loss({k: x for k, x in batch.items() if k != "tactile"})


@pytest.mark.parametrize("positions", [False, True])
def test_the_expert_knows_where_a_backbone_token_is_only_with_token_positions(positions: bool) -> None:
    """Cross-attention reads the backbone's tokens as a set: swapping two tokens' hidden states (the chip seen
    in another cell) changes nothing for the expert, unless it adds where each token is
    (`model.expert_token_positions`, the cpu preset's choice)."""
    model = build(variant(expert_token_positions=positions)).eval()
    batch = make_batch(TINY)
    hidden = model.backbone_features(batch)
    swapped = [h[:, [1, 0, *range(2, h.shape[1])]] for h in hidden]  # the first two tokens trade places
    b, horizon = batch["actions"].shape[:2]
    noisy = torch.randn(b, horizon, 26, generator=torch.Generator().manual_seed(1))
    timestep = torch.full((b,), 500.0)
    with torch.no_grad():
        out, out_swapped = (model.expert(noisy, batch["state"], timestep, h) for h in (hidden, swapped))
    assert torch.allclose(out, out_swapped, atol=1e-5) != positions
    assert (model.expert.video_positions is not None) == positions
    assert (
        "video_positions" not in model.state_dict()
    )  # a fixed code, not a weight: checkpoints are unchanged


def test_a_token_patch_packs_each_2x2_block_of_latent_cells_into_one_token() -> None:
    config = variant(TINY, token_patch=2, expert_token_positions=True)
    model = build(config).eval()
    batch = make_batch(config)
    latents = batch["latents"]
    b, v, _, t, h, w = latents.shape
    timestep = (~batch["cond_mask"]).float() * 500.0
    args = (timestep, batch["caption"], batch["caption_mask"])
    velocity, hidden = model.backbone(latents, *args, return_hidden_states=True)
    assert velocity.shape == latents.shape  # the model still predicts every latent cell ...
    assert all(
        x.shape == (b, v * t * (h // 2) * (w // 2), config.model.hidden) for x in hidden
    )  # ... from 1/4
    assert model.expert.video_positions is not None and model.expert.video_positions.shape[0] == v * t * 16
    assert model.predict_chunk(batch, steps=2)["action"].shape == (B, config.data.action_horizon, 7)
    # without the blocks no token sees another: a poke at one latent cell moves exactly its token's 2x2 cells
    model.backbone.transformer_blocks = nn.ModuleList()
    base = model.backbone(latents, *args)[0]
    poked = latents.clone()
    poked[:, 1, :, 2, 3, 4] += 5.0
    moved = (model.backbone(poked, *args)[0] - base).abs().amax(dim=(0, 2)) > 0  # (V, T, h, w)
    expected = torch.zeros_like(moved)
    expected[1, 2, 2:4, 4:6] = True
    assert torch.equal(moved, expected)


def test_a_token_patch_must_tile_the_latent_grid() -> None:
    from train.config import ConfigError

    with pytest.raises(ConfigError, match="multiples of 48"):
        dataclasses.replace(TINY, model=dataclasses.replace(TINY.model, token_patch=6))


def test_activation_checkpointing_gives_the_same_gradients() -> None:
    batch = make_batch(TINY)
    grads = []
    for flag in (False, True):
        model = build(variant(activation_checkpointing=flag)).train()
        torch.manual_seed(5)
        model.stage1_loss(batch)["loss"].backward()
        grads.append(model.backbone.proj_in.weight.grad)
    assert grads[0] is not None and grads[1] is not None
    torch.testing.assert_close(grads[0], grads[1])


def test_load_backbone_checkpoint_reports_each_problem(tmp_path: Path) -> None:
    source = build(seed=1).backbone.state_dict()
    target = build(seed=2)
    ckpt = {
        f"model.{k}": v.clone() for k, v in source.items() if not k.startswith("view_")
    }  # a wrapper prefix
    del ckpt["model.transformer_blocks.1.attn2.to_k.weight"]  # missing
    ckpt["model.proj_out.weight"] = torch.zeros(3, 3)  # mis-shaped
    ckpt["model.audio_proj.weight"] = torch.zeros(2)  # unexpected
    path = tmp_path / "ge_base.safetensors"
    save_file(ckpt, str(path))

    report = load_backbone_checkpoint(target, path)
    assert report.unexpected == ["model.audio_proj.weight"]
    assert report.mismatched == [("proj_out.weight", (3, 3), tuple(source["proj_out.weight"].shape))]
    assert set(report.missing) == {
        "transformer_blocks.1.attn2.to_k.weight",
        "view_embedding.weight",
        "view_modulation.1.weight",
        "view_modulation.1.bias",
    }
    loaded = target.backbone.state_dict()
    assert torch.equal(
        loaded["transformer_blocks.0.attn1.to_q.weight"], source["transformer_blocks.0.attn1.to_q.weight"]
    )
    assert not torch.equal(loaded["proj_out.weight"], source["proj_out.weight"])  # skipped, not crashed
    summary = report.summary()
    assert "1 missing" not in summary and "4 missing" in summary and "audio_proj" in summary


@pytest.mark.slow
@pytest.mark.parametrize(("stage", "lr", "factor"), [(1, 1e-2, 0.75), (2, 3e-3, 0.3)])
def test_learning_reduces_the_loss(stage: int, lr: float, factor: float) -> None:
    """30 AdamW steps on one fixed batch with fixed noise and sigma (reseeded each step) cut the loss.

    At init the output is ~0, so each loss starts near E[(eps - x0)^2] = 2 per channel. Stage I must
    memorise eps from x_t for ~3k random latent values with ~60k parameters: observed 0.56-0.63x over
    three init seeds, hence 0.75x. Stage II's target (26 x 8 values) is small next to the expert: ~0.03x.
    """
    batch = make_batch(TINY)
    model = build().train()
    model.freeze_for(stage)
    optimizer = torch.optim.AdamW(model.trainable_parameters(stage), lr=lr)
    losses = []
    for _ in range(30):
        torch.manual_seed(7)
        loss = (model.stage1_loss if stage == 1 else model.stage2_loss)(batch)["loss"]
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    assert losses[-1] < factor * losses[0], (losses[0], losses[-1])


def test_one_view_matches_diffusers_ltx() -> None:
    """With one view (intra = cross view) and a diffusers checkpoint loaded, we compute what LTX computes."""
    from diffusers.models.transformers.transformer_ltx import LTXVideoTransformer3DModel

    m = TINY.model
    config = dataclasses.replace(TINY, data=dataclasses.replace(TINY.data, views=("front",)))
    torch.manual_seed(0)
    ltx = LTXVideoTransformer3DModel(
        in_channels=m.latent_channels,
        out_channels=m.latent_channels,
        num_attention_heads=m.heads,
        attention_head_dim=m.head_dim,
        cross_attention_dim=m.cross_attention_dim,
        num_layers=m.layers,
        caption_channels=m.caption_channels,
    )  # no dropout in LTX: train / eval mode computes the same
    model = build(config).eval()
    report_keys = set(ltx.state_dict())
    own_keys = {k for k in model.backbone.state_dict() if not k.startswith("view_")}
    assert report_keys == own_keys
    model.backbone.load_state_dict(ltx.state_dict(), strict=False)

    batch = make_batch(config)
    latents = batch["latents"]
    _, _, c, t, h, w = latents.shape
    frame_t = (~batch["cond_mask"]).float() * 600.0  # (B, T)
    ours = model.backbone(latents, frame_t, batch["caption"], batch["caption_mask"])[0]
    with torch.no_grad():
        theirs = ltx(
            hidden_states=latents[:, 0].flatten(2).transpose(1, 2),
            encoder_hidden_states=batch["caption"],
            timestep=frame_t.repeat_interleave(h * w, dim=1),
            encoder_attention_mask=batch["caption_mask"].long(),
            num_frames=t,
            height=h,
            width=w,
            rope_interpolation_scale=model.backbone.rope_interpolation_scale,
            return_dict=False,
        )[0]
    torch.testing.assert_close(ours[:, 0].detach(), theirs.transpose(1, 2).reshape(B, c, t, h, w))

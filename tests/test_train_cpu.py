"""The `cpu` preset's pieces on the sim demos: its config, the learned VAE, EMA, augmentation, ablations.

The model sizes are shrunk to tiny ones where a test only needs the pipeline (the learned VAE, checkpoints);
the windows (54-step chunks, strided memory and chunk frames) stay the cpu preset's.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from safetensors.torch import load_file

from train.autoencoder import _evaluate, autoencoder_folder, episode_frames, train_autoencoder
from train.config import ABLATIONS, ConfigError, TrainConfig, preset, with_ablation
from train.data import (
    CaptionCache,
    LatentCache,
    Normalizer,
    TrainingDataset,
    check_dataset,
    random_shift,
    window_span,
)
from train.loop import read_checkpoint, resolve_checkpoint, train
from train.model import video_grid
from train.vae import load_vae, new_learned_vae


def shrunk(dataset: Path, out: Path, **overrides: object) -> TrainConfig:
    """The cpu preset with a tiny model and a few VAE steps: the same pipeline, in seconds."""
    cpu = preset("cpu")
    config = dataclasses.replace(
        cpu,
        dataset=dataset,
        out=out,
        steps=2,
        checkpoint_every=2,
        log_every=1,
        model=dataclasses.replace(
            cpu.model,
            layers=2,
            heads=2,
            head_dim=16,
            cross_attention_dim=32,
            caption_channels=16,
            latent_channels=8,
        ),
        autoencoder=dataclasses.replace(cpu.autoencoder, channels=(8, 16), steps=30, batch_size=4),
    )
    return dataclasses.replace(config, **overrides)  # type: ignore[arg-type]


# ---- config -----------------------------------------------------------------------------------------------


def test_a_finer_learned_vae_keeps_the_tokens_with_a_token_patch() -> None:
    cpu = preset("cpu")
    fine = dataclasses.replace(cpu, model=dataclasses.replace(cpu.model, learned_vae_patch=2, token_patch=2))
    assert (fine.model.spatial_compression, fine.model.token_size) == (8, 16)
    assert new_learned_vae(fine).spatial_compression_ratio == 8
    assert video_grid(fine) == video_grid(cpu)  # 8x8 latent cells, 4x4 tokens a frame, as with the 16x VAE


def test_the_cpu_preset_is_valid_and_sized_for_streaming() -> None:
    cpu = preset("cpu")
    assert cpu.model.vae == "learned" and cpu.model.spatial_compression == 16
    assert (cpu.data.height // 16) * (cpu.data.width // 16) == 16  # tokens per latent frame
    assert cpu.data.action_horizon / 30 >= 1.8  # the paper's 1.8 s chunk: room for a CPU policy to stream
    # the video chunk spans (almost) the action chunk, as GE-Act pairs them
    assert cpu.data.action_horizon - 3 <= (cpu.data.future_frames - 1) * cpu.data.frame_stride
    assert window_span(cpu) <= 12 * 30  # fits a 12 s demo
    # between tiny and small
    for field in ("layers", "expert_width"):
        assert (
            getattr(preset("tiny").model, field)
            <= getattr(cpu.model, field)
            <= getattr(preset("small").model, field)
        )
    assert preset("tiny").model.hidden < cpu.model.hidden < preset("small").model.hidden


@pytest.mark.parametrize("ablation", ABLATIONS[1:])
def test_every_ablation_applies_to_the_cpu_preset(ablation: str) -> None:
    config = with_ablation(preset("cpu"), ablation)
    assert config.ablation == ablation and config.preset == "cpu"
    assert ("tactile" in config.data.views) == (ablation == "no-force-reg")
    assert config.predicts_force == (ablation == "late-fusion")  # GE-Act's vision-only has no force target
    assert config.data.tactile_at_action_head == (ablation == "late-fusion")
    # the paper's names are paper + the ablation
    assert (
        preset(ablation).ablation == ablation
        and preset(ablation).data == with_ablation(preset("paper"), ablation).data
    )


def test_an_ablation_that_does_not_match_its_fields_is_refused() -> None:
    with pytest.raises(ConfigError, match="--ablation vision-only"):
        dataclasses.replace(preset("cpu"), ablation="vision-only")
    with pytest.raises(ConfigError, match="already the 'vision-only' ablation"):
        with_ablation(preset("vision-only"), "no-force-reg")
    with pytest.raises(ConfigError, match="unknown ablation"):
        with_ablation(preset("cpu"), "no-touch")


def test_the_command_line_takes_an_ablation_for_any_preset(tmp_path: Path) -> None:
    base = [sys.executable, "-m", "vtam", "train", "--preset", "cpu", "--out", str(tmp_path / "x")]
    bad = subprocess.run([*base, "--ablation", "no-touch"], capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "unknown ablation" in bad.stderr and "Traceback" not in bad.stderr
    shown = subprocess.run(
        [*base, "--ablation", "vision-only", "--help"], capture_output=True, text=True, timeout=120
    )
    assert shown.returncode == 0 and "vision-only" in shown.stdout
    assert not (tmp_path / "x").exists()


# ---- the learned VAE --------------------------------------------------------------------------------------


def test_an_8x_learned_vae_is_its_own_cache_and_bench_vae_chip_counts_what_it_keeps_of_the_chip(
    tiny_dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from bench.vae_chip import Args, main

    base = shrunk(tiny_dataset, tmp_path / "run")
    fine = dataclasses.replace(base, model=dataclasses.replace(base.model, learned_vae_patch=2))
    info = check_dataset(fine, tiny_dataset)
    assert autoencoder_folder(fine, info, tmp_path) != autoencoder_folder(base, info, tmp_path)
    report = train_autoencoder(fine, info, tmp_path / "cache")
    assert load_vae(dataclasses.replace(fine, vae_path=report.folder)).spatial_compression == 8
    main(Args(dataset=tiny_dataset, vae=report.folder))
    out = capsys.readouterr().out
    assert "8x spatial, 64x64 frames of 2 episodes" in out
    rows = {
        line.split("|")[1].strip(): line.split("|")[2:-1]
        for line in out.splitlines()
        if "| front" in line or "| wrist" in line
    }
    assert set(rows) == {"front, first", "front, every 15th", "wrist, first", "wrist, every 15th"}
    assert rows["wrist, first"][0].strip() == "2"  # both episodes' home-pose frames
    assert float(rows["wrist, first"][1]) > 5  # the chip is in the wrist camera's view from the home pose


def test_the_learned_vae_trains_on_the_dataset_caches_and_reports(tiny_dataset: Path, tmp_path: Path) -> None:
    config = shrunk(tiny_dataset, tmp_path / "run")
    info = check_dataset(config, tiny_dataset)
    report = train_autoencoder(config, info, tmp_path / "cache")
    assert report.trained and set(report.mse) == {"front", "wrist", "tactile"}
    folder = report.folder
    assert (folder / "config.json").is_file() and (folder / "diffusion_pytorch_model.safetensors").is_file()
    saved = json.loads((folder / "report.json").read_text())
    assert saved["mse"] == report.mse and saved["held_out_episodes"] == 1
    for view in report.mse:
        image = np.asarray(Image.open(folder / f"reconstruction_{view}.png"))
        assert image.shape == (2 * config.data.height, 6 * config.data.width, 3)

    # training lowered the held-out reconstruction error below the untrained VAE's
    frames = {v: [pixels for _, pixels in episode_frames(info, v, 64, 64)] for v in report.mse}
    with torch.no_grad():
        untrained, _ = _evaluate(new_learned_vae(config).eval(), frames, [len(info.episode_bounds) - 1])
    assert all(report.mse[v] < untrained[v] for v in report.mse), (report.mse, untrained)

    again = train_autoencoder(config, info, tmp_path / "cache")
    assert not again.trained and again.folder == folder and again.mse == report.mse

    vae = load_vae(dataclasses.replace(config, vae_path=folder))
    assert (vae.spatial_compression, vae.temporal_compression) == (16, 4)
    clips = (frames["front"][0][:64].float() / 127.5 - 1).unsqueeze(2)
    z = vae.encode(clips)  # normalised by the statistics of the training frames: about unit scale
    assert z.shape == (64, 8, 1, 4, 4) and 0.3 < float(z.std()) < 3.0

    # the same VAE read from elsewhere (the copy a checkpoint carries, for stage II) keys the same latent cache
    copy = shutil.copytree(folder, tmp_path / "checkpoint-vae")
    assert load_vae(dataclasses.replace(config, vae_path=copy)).fingerprint() == vae.fingerprint()


def test_a_cpu_run_carries_its_vae_and_its_ema_to_the_policy(tiny_dataset: Path, tmp_path: Path) -> None:
    from train.policy import LocalPolicy, Observation

    s1 = train(shrunk(tiny_dataset, tmp_path / "s1", cache_dir=tmp_path / "cache"), log=lambda line: None)
    assert (s1 / "vae" / "config.json").is_file() and (s1 / "ema.safetensors").is_file()
    raw, ema = load_file(str(s1 / "model.safetensors")), load_file(str(s1 / "ema.safetensors"))
    assert ema and all(k.startswith("backbone.") for k in ema)
    assert any(not torch.equal(ema[k], raw[k]) for k in ema), "the average lags the trained weights"
    averaged, _ = read_checkpoint(s1, ema=True)
    assert all(torch.equal(averaged[k], ema[k]) for k in ema)

    config = shrunk(
        tiny_dataset, tmp_path / "s2", stage=2, init=tmp_path / "s1", cache_dir=tmp_path / "cache"
    )
    s2 = train(with_ablation(config, "vision-only"), log=lambda line: None)
    stage2 = load_file(str(s2 / "model.safetensors"))
    # stage II stands on stage I's averaged backbone
    assert all(torch.equal(stage2[k], ema[k]) for k in ema)
    _, description = read_checkpoint(s2)
    assert description["config"]["ablation"] == "vision-only"

    policy = LocalPolicy(s2, denoise_steps=2)
    spec = policy.spec
    assert spec.views == ("front", "wrist") and spec.horizon == 54
    frame = np.zeros((spec.memory_frames + 1, 48, 64, 3), np.uint8)
    task = check_dataset(config, tiny_dataset).tasks[0]
    chunk = policy.predict(Observation(images={v: frame for v in spec.views}, state=np.zeros(16), task=task))
    assert chunk.action.shape == (54, 7) and np.isfinite(chunk.action).all()
    assert np.isnan(chunk.force).all(), "vision-only predicts no force: it says so rather than inventing one"


def test_a_resumed_run_keeps_its_vae_when_the_checkpoint_it_resumed_is_pruned(
    tiny_dataset: Path, tmp_path: Path
) -> None:
    run, cache = tmp_path / "s1", tmp_path / "cache"
    train(shrunk(tiny_dataset, run, steps=1, cache_dir=cache), log=lambda line: None)
    first = resolve_checkpoint(run)
    # resumed to step 5, saving every step: the retention (the last 3) deletes the checkpoint it resumed from
    resumed = shrunk(tiny_dataset, run, steps=5, checkpoint_every=1, resume=True, cache_dir=cache)
    last = train(resumed, log=lambda line: None)
    assert not first.exists() and last.name == "step_000005"
    assert (last / "vae" / "config.json").is_file()
    _, description = read_checkpoint(last)
    assert Path(description["config"]["vae_path"]) == run / "vae"  # the run's own copy, not a pruned folder


def test_ema_resumes_exactly(tiny_dataset: Path, tmp_path: Path) -> None:
    def tiny(out: Path, **overrides: object) -> TrainConfig:
        config = dataclasses.replace(preset("tiny"), dataset=tiny_dataset, out=out, checkpoint_every=2)
        config = dataclasses.replace(config, optim=dataclasses.replace(config.optim, ema_decay=0.5))
        return dataclasses.replace(config, **overrides)  # type: ignore[arg-type]

    straight = train(tiny(tmp_path / "a", steps=4), log=lambda line: None)
    train(tiny(tmp_path / "b", steps=2), log=lambda line: None)
    resumed = train(tiny(tmp_path / "b", steps=4, resume=True), log=lambda line: None)
    a, b = load_file(str(straight / "ema.safetensors")), load_file(str(resumed / "ema.safetensors"))
    assert a.keys() == b.keys() and a
    for key in a:
        torch.testing.assert_close(a[key], b[key], rtol=1e-5, atol=1e-6, msg=key)
    none = train(
        dataclasses.replace(preset("tiny"), dataset=tiny_dataset, out=tmp_path / "c", steps=1), log=print
    )
    assert not (resolve_checkpoint(none) / "ema.safetensors").exists()


# ---- augmentation -----------------------------------------------------------------------------------------


def test_colour_jitter_copies_are_cached_for_the_cameras_only(tiny_dataset: Path, tmp_path: Path) -> None:
    config = dataclasses.replace(
        preset("tiny"), data=dataclasses.replace(preset("tiny").data, jitter_copies=2)
    )
    info = check_dataset(config, tiny_dataset)
    cache = LatentCache(config, info, tmp_path, load_vae(config)).build()
    front, tactile = cache.array("frame", "front"), cache.array("frame", "tactile")
    assert front.shape[0] == 3 and tactile.shape[0] == 1
    assert not np.array_equal(front[0], front[1]) and not np.array_equal(front[1], front[2])
    plain = LatentCache(preset("tiny"), info, tmp_path / "plain", load_vae(config)).build()
    np.testing.assert_array_equal(front[0], plain.array("frame", "front")[0])  # copy 0 is the plain view

    dataset = TrainingDataset(
        config, info, Normalizer.from_dataset(info), CaptionCache(config, tmp_path), cache=cache
    )
    torch.manual_seed(0)
    seen = {dataset[5]["latents"][0].sum().item() for _ in range(30)}  # view 0 = front
    assert len(seen) == 3, "samples read every copy"


def test_random_shift_moves_the_latent_grid_and_keeps_its_size() -> None:
    latents = torch.arange(2 * 3 * 4 * 4, dtype=torch.float32).reshape(2, 3, 4, 4)
    torch.testing.assert_close(random_shift(latents, 0), latents)
    torch.manual_seed(0)
    shifted = [random_shift(latents, 1) for _ in range(40)]
    assert all(s.shape == latents.shape for s in shifted)
    padded = torch.nn.functional.pad(latents.reshape(6, 1, 4, 4), (1,) * 4, mode="replicate").reshape(
        2, 3, 6, 6
    )
    crops = {(dy, dx) for dy in range(3) for dx in range(3)}
    found = {
        (dy, dx)
        for s in shifted
        for dy, dx in crops
        if torch.equal(s, padded[:, :, dy : dy + 4, dx : dx + 4])
    }
    assert found == crops, "every shift of up to one cell each way, the same for all frames and channels"

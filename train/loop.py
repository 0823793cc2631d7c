"""The training loop for both stages, on HF accelerate (CPU, one GPU, DDP, DeepSpeed ZeRO-2).

    vtam train --preset tiny --dataset DATA --stage 1 --steps 20 --out runs/s1
    vtam train --preset tiny --dataset DATA --stage 2 --init runs/s1/checkpoints/latest --steps 20 --out runs/s2

Stage 1 trains the multi-view video backbone; stage 2 loads it, freezes it and trains the action expert: the
two stages differ only in what they load, what they freeze and which loss they call.

A run folder holds `metrics.jsonl` (one JSON object per logged step: step, loss and each loss term, lr,
step time, samples/s) and `checkpoints/step_NNNNNN/` with

    model.safetensors   the model's weights
    ema.safetensors     with optim.ema_decay > 0: the moving average of the trained weights, which a policy and
                        stage II's --init read in place of theirs (`read_checkpoint(..., ema=True)`)
    vae/                with model.vae = "learned": the VAE the latents came from (train/autoencoder.py)
    config.json         the full TrainConfig, the dataset's normalisation statistics, stage and step
    state.pt            a plain dict of tensors and numbers (optimizer, LR schedule, RNG states, step),
                        loaded with `torch.load(weights_only=True)`: nothing in a checkpoint is code

`checkpoints/latest` names the newest one. `--resume` continues from it exactly: same weights, optimizer
moments, LR, data order and random state, so the next step matches an uninterrupted run. Ctrl-C (SIGINT) lets
the step in progress finish, saves a checkpoint and stops; a second Ctrl-C stops at once, saving nothing.

A run killed outright (SIGKILL, power) resumes from its last checkpoint: a checkpoint folder is complete before
its name appears and `latest` is replaced atomically, so a kill mid-write leaves the previous checkpoint named.
The resumed run logs the steps between that checkpoint and the kill again, with the same values, after the
ones the killed run logged (metrics.jsonl is only ever appended to).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import random
import shutil
import signal
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from train.checkpoints import CHECKPOINTS, LATEST, resolve_checkpoint
from train.config import TrainConfig

VAE_FOLDER = "vae"  # in a checkpoint: the learned VAE its latents came from


def cache_folder(config: TrainConfig) -> Path:
    """Where the latent and caption caches live: shared by both stages and by every run on the dataset."""
    if config.cache_dir is not None:
        return config.cache_dir
    assert config.dataset is not None
    return Path(config.dataset).resolve().parent / ".vtam-cache"


def config_to_dict(config: TrainConfig) -> dict[str, Any]:
    def plain(value: Any) -> Any:
        if isinstance(value, Path):
            return str(value)
        if isinstance(value, tuple):
            return [plain(v) for v in value]
        if isinstance(value, dict):
            return {k: plain(v) for k, v in value.items()}
        return value

    return plain(dataclasses.asdict(config))


def config_from_dict(data: dict[str, Any], *, source: Path | None = None) -> TrainConfig:
    """The TrainConfig a checkpoint was trained with. A stage-2 config without its recorded init is given
    `source` (the checkpoint it was read from) so that it validates."""
    from train.config import AutoencoderConfig, DataConfig, LossConfig, ModelConfig, OptimConfig

    optional_paths = ("dataset", "init", "vae_path", "text_encoder", "deepspeed")

    def build(cls: Any, values: dict[str, Any]) -> Any:
        fields = {f.name: f for f in dataclasses.fields(cls)}
        kwargs = {}
        for name, value in values.items():
            if name not in fields:
                continue  # a field a later version removed: ignore rather than refuse an old checkpoint
            default = getattr(cls(), name) if name not in optional_paths else None
            if isinstance(default, tuple) and isinstance(value, list):
                value = tuple(tuple(v) if isinstance(v, list) else v for v in value)
            if name in (*optional_paths, "out") and value is not None:
                value = Path(value)
            kwargs[name] = value
        return cls(**kwargs)

    sub = {
        "model": ModelConfig,
        "data": DataConfig,
        "optim": OptimConfig,
        "loss": LossConfig,
        "autoencoder": AutoencoderConfig,
    }
    top = {k: v for k, v in data.items() if k not in sub}
    parts = {k: build(cls, data.get(k, {})) for k, cls in sub.items()}
    if top.get("stage") == 2 and not top.get("init"):
        top["init"] = str(source) if source is not None else "."
    top["resume"] = False  # a read config describes a run; it does not resume one
    return build(TrainConfig, top | parts)


# ---- checkpoints ------------------------------------------------------------------------------------------


def save_checkpoint(
    run: Path,
    step: int,
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    scheduler: Any,
    config: TrainConfig,
    normalizer: dict[str, Any],
    *,
    keep: int = 3,
    ema: dict[str, torch.Tensor] | None = None,
) -> Path:
    """Write checkpoints/step_NNNNNN atomically (a temp folder renamed into place) and point `latest` at it.

    `ema`: the moving average of the trained weights (by state-dict key), saved beside the weights."""
    root = run / CHECKPOINTS
    root.mkdir(parents=True, exist_ok=True)
    final = root / f"step_{step:06d}"
    # a fresh name each time: an earlier writer's temp folder may be what a kill left `latest` naming
    tmp = root / f".tmp_step_{step:06d}_{os.getpid()}_{time.time_ns()}"
    tmp.mkdir()
    state = {k: v.detach().contiguous().cpu() for k, v in model.state_dict().items()}
    save_file(state, str(tmp / "model.safetensors"))
    if ema:
        save_file({k: v.detach().contiguous().cpu() for k, v in ema.items()}, str(tmp / "ema.safetensors"))
    if config.model.vae == "learned" and config.vae_path is not None:
        # the policy needs the very VAE its latents came from, wherever the checkpoint goes (hard links: free)
        shutil.copytree(
            config.vae_path,
            tmp / VAE_FOLDER,
            copy_function=_link_or_copy,
            ignore=shutil.ignore_patterns("*.png"),
        )
    description = {
        "config": config_to_dict(config),
        "normalizer": normalizer,
        "stage": config.stage,
        "step": step,
        "preset": config.preset,
        "saved_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    (tmp / "config.json").write_text(json.dumps(description, indent=2))
    torch.save(
        {
            "step": step,
            "optimizer": optimizer.state_dict(),
            "scheduler": scheduler.state_dict(),
            "rng": _rng_state(),
        },
        tmp / "state.pt",
    )
    if final.exists():
        # a step saved before (a run started again in this folder): `latest` may name it, so the old one goes
        # only once `latest` names a complete copy of the new one, and the new one is in place before it moves
        _point_latest(root, tmp.name)
        shutil.rmtree(final)
        shutil.copytree(tmp, final, copy_function=_link_or_copy)
        _point_latest(root, final.name)
        shutil.rmtree(tmp)
    else:
        os.replace(tmp, final)
        _point_latest(root, final.name)
    older = sorted(p for p in root.glob("step_*") if p.is_dir() and p != final)
    for old in older[: max(0, len(older) - (keep - 1))]:
        shutil.rmtree(old, ignore_errors=True)
    for stale in root.glob(".tmp_step_*"):  # what a writer killed mid-checkpoint left
        shutil.rmtree(stale, ignore_errors=True)
    return final


def _point_latest(root: Path, name: str) -> None:
    """Name the newest checkpoint atomically: a reader (or a resume after a kill) sees the old name or the new."""
    pointer = root / f".{LATEST}.tmp"
    pointer.write_text(name + "\n")
    os.replace(pointer, root / LATEST)


def _link_or_copy(source: str, target: str) -> None:
    try:
        os.link(source, target)  # the same file system: no second copy of the weights
    except OSError:
        shutil.copy2(source, target)


def read_checkpoint(path: Path, *, ema: bool = False) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """(weights, description) of a checkpoint folder (safetensors + JSON: nothing is unpickled).

    `ema`: the moving-average weights where the run kept them (what a policy or a next stage uses); the raw
    weights are what `--resume` continues from."""
    folder = resolve_checkpoint(path)
    weights = load_file(str(folder / "model.safetensors"))
    if ema and (folder / "ema.safetensors").is_file():
        weights.update(load_file(str(folder / "ema.safetensors")))
    return weights, json.loads((folder / "config.json").read_text())


def checkpoint_vae(path: Path) -> Path | None:
    """The learned VAE a checkpoint carries (its `vae/` folder), or None."""
    folder = resolve_checkpoint(path) / VAE_FOLDER
    return folder if (folder / "config.json").is_file() else None


# ---- the loop ---------------------------------------------------------------------------------------------


def _lr_lambda(warmup: int) -> Any:
    return lambda step: min(1.0, (step + 1) / warmup) if warmup > 0 else 1.0


def _batches(loader: Any, epoch_seed: int, skip: int, device: Any) -> Iterator[Any]:
    """Endless batches on `device`. Each epoch's order is drawn from its own generator seeded with
    (seed, epoch), not from the global RNG, so a resumed run sees exactly the batches the original would."""
    from torch.utils.data import RandomSampler

    epoch = skip // max(1, len(loader))
    skip %= max(1, len(loader))
    while True:
        # the loader draws its workers' base seed and the sampler its permutation: both from this generator,
        # never from the global RNG (whose state a resumed run restores *before* making its iterator)
        generator = torch.Generator().manual_seed(epoch_seed * 100_003 + epoch)
        loader.generator = generator
        if isinstance(loader.sampler, RandomSampler):
            loader.sampler.generator = generator
        for i, batch in enumerate(loader):
            if i < skip:
                continue
            yield {k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}
        skip = 0
        epoch += 1


def train(config: TrainConfig, *, log: Any = print) -> Path:
    """Run (or resume) one stage; returns the last checkpoint folder."""
    from accelerate import Accelerator
    from tqdm import tqdm

    from train.data import build_dataloader, check_dataset
    from train.model import VTAM

    if config.dataset is None:
        raise ValueError("name the training dataset: --dataset PATH (made by `vtam convert`)")
    check_dataset(config, config.dataset)
    if config.text_encoder is not None:
        from train.text import inspect_text_encoder

        inspect_text_encoder(config.text_encoder, channels=config.model.caption_channels)
    if config.threads:
        torch.set_num_threads(config.threads)
    run = config.out
    run.mkdir(parents=True, exist_ok=True)
    plugin = None
    if config.deepspeed is not None:
        # the paper's ZeRO-2 (train/deepspeed_zero2.json); launch with `accelerate launch -m vtam train ...`
        if not torch.cuda.is_available():
            raise ValueError("--deepspeed needs GPUs; on this machine train without it")
        from accelerate.utils import DeepSpeedPlugin

        plugin = DeepSpeedPlugin(hf_ds_config=str(config.deepspeed))
    accelerator = Accelerator(
        mixed_precision=config.mixed_precision if torch.cuda.is_available() else "no",
        cpu=not torch.cuda.is_available(),
        deepspeed_plugin=plugin,
    )
    torch.manual_seed(config.seed)
    np.random.seed(config.seed)
    random.seed(config.seed)

    config = _with_learned_vae(config, log)
    assert config.dataset is not None
    loader, normalizer = build_dataloader(
        config, config.dataset, cache_folder(config), shuffle=True, device=accelerator.device
    )
    model = VTAM(config)
    start_step = 0
    resumed_from = run
    if config.resume:
        folder = resolve_checkpoint(run)
        weights, description = read_checkpoint(folder)
        model.load_state_dict(weights)
        start_step = int(description["step"])
        resumed_from = folder
        log(f"resuming {folder} at step {start_step}")
    elif config.init is not None and Path(config.init).suffix == ".safetensors":
        # a GE-base / LTX-Video style backbone checkpoint (local file): load what matches, report the rest
        from train.model import load_backbone_checkpoint

        log(load_backbone_checkpoint(model, Path(config.init)).summary())
    elif config.init is not None:
        weights, description = read_checkpoint(config.init, ema=True)  # a stage built on the averaged weights
        missing, unexpected = model.load_state_dict(weights, strict=False)
        log(
            f"initialised from {resolve_checkpoint(config.init)} (stage {description.get('stage')}): "
            f"{len(missing)} missing, {len(unexpected)} unexpected keys"
        )
    model.freeze_for(config.stage)
    groups = model.parameter_groups(config.stage)
    params = [p for group in groups for p in group["params"]]
    ema = _start_ema(model, config, run if config.resume else None)
    optimizer = torch.optim.AdamW(
        groups, lr=config.optim.lr, betas=config.optim.betas, weight_decay=config.optim.weight_decay
    )
    # accelerate scales a DeepSpeed warm-up by the process count; this LambdaLR counts optimizer steps itself
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, _lr_lambda(config.optim.warmup_steps))
    if config.resume:
        state = torch.load(resolve_checkpoint(run) / "state.pt", weights_only=True)
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        _restore_rng(state["rng"])
    model, optimizer = accelerator.prepare(model, optimizer)
    if accelerator.num_processes > 1:  # shard the data across processes; one process keeps its own sampler
        loader = accelerator.prepare_data_loader(loader)
    ema_sources = dict(accelerator.unwrap_model(model).named_parameters())
    loss_fn = model.stage1_loss if config.stage == 1 else model.stage2_loss
    batches = _batches(loader, config.seed, start_step, accelerator.device)
    metrics = _open_metrics(run / "metrics.jsonl")
    norm = normalizer.to_dict()
    last = resumed_from  # the checkpoint this run stands on, if any
    step = start_step
    bar = tqdm(total=config.steps, initial=start_step, desc=f"stage {config.stage}", disable=None)
    stop = _StopRequest()
    try:
        while step < config.steps:
            if stop.requested:
                raise KeyboardInterrupt
            t0 = time.perf_counter()
            batch = next(batches)
            model.train()
            with accelerator.autocast():
                losses = loss_fn(batch)
            accelerator.backward(losses["loss"])
            if accelerator.sync_gradients:
                accelerator.clip_grad_norm_(params, config.optim.grad_clip)
            optimizer.step()
            scheduler.step()
            optimizer.zero_grad(set_to_none=True)
            if ema:
                with torch.no_grad():
                    for name, param in ema.items():
                        param.lerp_(ema_sources[name].detach(), 1.0 - config.optim.ema_decay)
            step += 1
            dt = time.perf_counter() - t0
            bar.update(1)
            losses = {k: v.detach() for k, v in losses.items()}
            if not math.isfinite(float(losses["loss"])):
                raise FloatingPointError(
                    f"the loss is {float(losses['loss'])} at step {step}; lower --optim.lr"
                )
            if step % config.log_every == 0 or step == config.steps:
                size = int(next(iter(batch.values())).shape[0]) * accelerator.num_processes
                record = {
                    "step": step,
                    "stage": config.stage,
                    **{
                        ("loss" if k == "loss" else f"loss/{k}"): float(v.detach()) for k, v in losses.items()
                    },
                    "lr": scheduler.get_last_lr()[0],
                    "step_time_s": dt,
                    "samples_per_s": size / dt if dt > 0 else None,
                    "time": time.time(),
                }
                if accelerator.is_main_process:
                    metrics.write(json.dumps(record) + "\n")
                    metrics.flush()
                bar.set_postfix(loss=f"{record['loss']:.4f}")
            if step % config.checkpoint_every == 0 or step == config.steps:
                last = _save(accelerator, run, step, model, optimizer, scheduler, config, norm, ema)
    except KeyboardInterrupt:
        if not stop.requested or stop.forced:
            # out of the middle of a step (a second Ctrl-C): its weights may be half updated; keep the last save
            log(
                f"\ninterrupted during step {step + 1}: nothing saved; --resume continues from the last checkpoint"
            )
            raise
        log(f"\ninterrupted after step {step}: saving a checkpoint")
        if step != _step_of(last):  # the step may just have been saved, and the same state need not be again
            last = _save(accelerator, run, step, model, optimizer, scheduler, config, norm, ema)
        raise
    finally:
        stop.close()
        bar.close()
        metrics.close()
    return last


def _open_metrics(path: Path) -> Any:
    """metrics.jsonl for appending. A record a killed run left half-written stays a line of its own (which
    readers skip) rather than swallowing the first record of the resumed run."""
    with path.open("ab+") as f:
        if f.seek(0, os.SEEK_END) > 0:
            f.seek(-1, os.SEEK_END)
            if f.read(1) != b"\n":
                f.write(b"\n")
    return path.open("a")


def _step_of(checkpoint: Path) -> int | None:
    name = checkpoint.name
    return int(name.removeprefix("step_")) if name.startswith("step_") and name[5:].isdigit() else None


class _StopRequest:
    """Ctrl-C asks the loop to stop after the step in progress (a checkpoint between an optimizer update's
    parameters, or after this step's noise was drawn, would not resume exactly); a second one stops at once.
    Only the main thread receives signals; elsewhere Ctrl-C is not this loop's to handle."""

    def __init__(self) -> None:
        self.requested = False
        self.forced = False
        self._installed = threading.current_thread() is threading.main_thread()
        if self._installed:
            self._previous = signal.signal(signal.SIGINT, self._on_sigint)

    def _on_sigint(self, signum: int, frame: Any) -> None:
        if self.requested:
            self.forced = True
            raise KeyboardInterrupt
        self.requested = True

    def close(self) -> None:
        if self._installed:
            # None: a handler not set from Python; Python's own then stands in for it
            signal.signal(
                signal.SIGINT, self._previous if self._previous is not None else signal.default_int_handler
            )
            self._installed = False


def _save(
    accelerator: Any,
    run: Path,
    step: int,
    model: Any,
    optimizer: Any,
    scheduler: Any,
    config: TrainConfig,
    norm: dict[str, Any],
    ema: dict[str, torch.Tensor],
) -> Path:
    accelerator.wait_for_everyone()
    if not accelerator.is_main_process:
        return run
    unwrapped = accelerator.unwrap_model(model)
    return save_checkpoint(run, step, unwrapped, optimizer, scheduler, config, norm, ema=ema)


def _start_ema(model: torch.nn.Module, config: TrainConfig, resume: Path | None) -> dict[str, torch.Tensor]:
    """The moving average of the trainable weights, by state-dict key ({} without optim.ema_decay): a copy of
    them at the start, or what the checkpoint being resumed kept."""
    if config.optim.ema_decay <= 0:
        return {}
    ema = {name: p.detach().clone().float() for name, p in model.named_parameters() if p.requires_grad}
    saved = resolve_checkpoint(resume) / "ema.safetensors" if resume is not None else None
    if saved is not None and saved.is_file():
        ema.update({k: v for k, v in load_file(str(saved)).items() if k in ema})
    return ema


def _with_learned_vae(config: TrainConfig, log: Any) -> TrainConfig:
    """`config` with `vae_path` naming its learned VAE (model.vae = "learned"): the one the run stands on carries
    (a stage-II --init or a --resume: the latents must stay those its backbone saw), else the dataset's,
    trained now unless cached (train/autoencoder.py)."""
    if config.model.vae != "learned" or config.vae_path is not None:
        return config
    from train.autoencoder import train_autoencoder
    from train.data import check_dataset

    stands_on = config.out if config.resume else config.init
    if stands_on is not None and Path(stands_on).suffix != ".safetensors":
        carried = checkpoint_vae(Path(stands_on))
        if carried is not None:
            log(f"learned VAE: the one {resolve_checkpoint(Path(stands_on))} was trained with")
            return dataclasses.replace(config, vae_path=_own_vae(carried, Path(config.out)))
    assert config.dataset is not None
    report = train_autoencoder(config, check_dataset(config, config.dataset), cache_folder(config), log=log)
    log(report.summary())
    return dataclasses.replace(config, vae_path=report.folder)


def _own_vae(carried: Path, run: Path) -> Path:
    """The run's own copy of the learned VAE a checkpoint carries (<run>/vae, hard links): every checkpoint it
    saves copies the VAE from there, never from the checkpoint it stood on, which the run's own retention (keep
    the last 3) or a rerun of the run it came from may delete (a resumed stage I failed its next save so)."""
    own = run / VAE_FOLDER
    if carried.resolve() == own.resolve():
        return own
    staged = run / f".{VAE_FOLDER}.tmp-{os.getpid()}"
    shutil.rmtree(staged, ignore_errors=True)
    run.mkdir(parents=True, exist_ok=True)
    shutil.copytree(carried, staged, copy_function=_link_or_copy, ignore=shutil.ignore_patterns("*.png"))
    shutil.rmtree(own, ignore_errors=True)
    os.replace(staged, own)
    return own


def _rng_state() -> dict[str, Any]:
    """Every random state the loop draws from, as tensors and numbers (loadable with weights_only)."""
    _, keys, pos, has_gauss, cached = np.random.get_state()
    _, values, gauss = random.getstate()
    return {
        "torch": torch.get_rng_state(),
        "numpy": torch.from_numpy(np.asarray(keys, dtype=np.int64)),
        "numpy_pos": int(pos),
        "numpy_gauss": [int(has_gauss), float(cached)],
        "python": torch.tensor(values, dtype=torch.int64),
        "python_gauss": None if gauss is None else float(gauss),
        # each GPU's generator draws the noise of a step on that GPU (an empty list on a CPU-only machine)
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
    }


def _restore_rng(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    has_gauss, cached = state["numpy_gauss"]
    np.random.set_state(
        ("MT19937", state["numpy"].numpy().astype(np.uint32), state["numpy_pos"], has_gauss, cached)
    )
    random.setstate((3, tuple(int(v) for v in state["python"].tolist()), state["python_gauss"]))
    cuda = state.get("cuda") or []  # absent from a checkpoint saved before it was kept
    if cuda and torch.cuda.is_available() and len(cuda) == torch.cuda.device_count():
        torch.cuda.set_rng_state_all(cuda)

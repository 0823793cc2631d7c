"""`vtam train` end to end on the tiny preset: both stages, checkpoints, exact resume, metrics, bad input."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from train.config import ConfigError, TrainConfig, preset
from train.loop import read_checkpoint, resolve_checkpoint, train


@pytest.fixture
def dataset(tiny_dataset: Path) -> Path:
    return tiny_dataset


def tiny(dataset: Path, out: Path, **overrides: object) -> TrainConfig:
    return dataclasses.replace(preset("tiny"), dataset=dataset, out=out, **overrides)  # type: ignore[arg-type]


def test_stage1_then_stage2_writes_checkpoints_and_metrics(dataset: Path, tmp_path: Path) -> None:
    s1 = train(tiny(dataset, tmp_path / "s1", steps=4, checkpoint_every=2), log=lambda line: None)
    assert (s1 / "model.safetensors").is_file() and (s1 / "state.pt").is_file()
    description = json.loads((s1 / "config.json").read_text())
    assert description["stage"] == 1 and description["step"] == 4 and description["preset"] == "tiny"
    assert set(description["normalizer"]) >= {"observation.state", "action", "observation.virtual_force"}
    lines = [json.loads(line) for line in (tmp_path / "s1" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in lines] == [1, 2, 3, 4]
    assert all({"loss", "lr", "step_time_s", "samples_per_s"} <= set(r) for r in lines)
    assert resolve_checkpoint(tmp_path / "s1") == s1

    cache = dataset.resolve().parent / ".vtam-cache" / "latents"
    built = {p: p.stat().st_mtime_ns for p in cache.rglob("*") if p.is_file()}
    assert built, "stage 1 caches the latents beside the dataset, outside its run folder"
    s2 = train(tiny(dataset, tmp_path / "s2", stage=2, init=tmp_path / "s1", steps=3), log=lambda line: None)
    assert {p: p.stat().st_mtime_ns for p in cache.rglob("*") if p.is_file()} == built  # reused, not rebuilt
    w1, w2 = load_file(str(s1 / "model.safetensors")), load_file(str(s2 / "model.safetensors"))
    backbone = [k for k in w1 if k.startswith("backbone.")]
    expert = [k for k in w1 if k.startswith("expert.")]
    assert backbone and expert
    assert all(torch.equal(w1[k], w2[k]) for k in backbone), "stage 2 must leave the backbone unchanged"
    assert any(not torch.equal(w1[k], w2[k]) for k in expert), "stage 2 trains the expert"
    terms = json.loads((tmp_path / "s2" / "metrics.jsonl").read_text().splitlines()[-1])
    assert {"loss/action", "loss/state", "loss/force"} <= set(terms)


def test_resume_gives_the_same_next_steps(dataset: Path, tmp_path: Path) -> None:
    straight = train(tiny(dataset, tmp_path / "a", steps=6, checkpoint_every=3), log=lambda line: None)
    train(tiny(dataset, tmp_path / "b", steps=3, checkpoint_every=3), log=lambda line: None)
    resumed = train(
        tiny(dataset, tmp_path / "b", steps=6, checkpoint_every=3, resume=True), log=lambda line: None
    )
    a, b = load_file(str(straight / "model.safetensors")), load_file(str(resumed / "model.safetensors"))
    assert a.keys() == b.keys()
    for key in a:
        torch.testing.assert_close(a[key], b[key], rtol=1e-5, atol=1e-6, msg=key)
    losses_a = [json.loads(x)["loss"] for x in (tmp_path / "a" / "metrics.jsonl").read_text().splitlines()]
    losses_b = [json.loads(x)["loss"] for x in (tmp_path / "b" / "metrics.jsonl").read_text().splitlines()]
    assert losses_b == pytest.approx(losses_a, rel=1e-5)
    _, description = read_checkpoint(tmp_path / "b")
    assert description["step"] == 6


def test_the_command_line_contract(dataset: Path, tmp_path: Path) -> None:
    vtam = [sys.executable, "-m", "vtam", "train", "--preset", "tiny", "--dataset", str(dataset)]
    one = subprocess.run(
        [*vtam, "--stage", "1", "--steps", "2", "--out", str(tmp_path / "r1")],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert one.returncode == 0, one.stderr
    two = subprocess.run(
        [
            *vtam,
            "--stage",
            "2",
            "--init",
            str(tmp_path / "r1"),
            "--steps",
            "2",
            "--out",
            str(tmp_path / "r2"),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert two.returncode == 0, two.stderr
    assert (resolve_checkpoint(tmp_path / "r2") / "model.safetensors").is_file()


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--data.height", "50"], "data.height"),
        (["--data.future-frames", "6"], "future_frames"),
        (["--stage", "2"], "--init"),
        (["--preset", "huge"], "unknown preset"),
    ],
)
def test_impossible_configs_fail_before_any_compute(tmp_path: Path, args: list[str], needle: str) -> None:
    out = subprocess.run(
        [sys.executable, "-m", "vtam", "train", "--preset", "tiny", "--out", str(tmp_path / "x"), *args],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 2 and needle in out.stderr and "Traceback" not in out.stderr
    assert not (tmp_path / "x").exists()


def test_config_errors_name_the_field() -> None:
    with pytest.raises(ConfigError, match=r"data\.height"):
        dataclasses.replace(preset("tiny"), data=dataclasses.replace(preset("tiny").data, height=60))


def test_learning_works_in_both_stages(dataset: Path, tmp_path: Path) -> None:
    """60 steps of the tiny preset on the sim dataset. At initialisation the flow-matching loss is about what a
    zero velocity costs (~2 per normalised channel group: eps and x0 are both ~N(0, 1)); a few dozen AdamW steps
    learn the linear part of velocity = eps - x0 from x_t and the data's means, which measured 0.45x (stage I)
    and 0.77x (stage II, three loss terms) of the first steps' loss. The thresholds leave room for noise."""

    def mean_loss(run: Path, part: slice) -> float:
        losses = [json.loads(line)["loss"] for line in (run / "metrics.jsonl").read_text().splitlines()]
        return sum(losses[part]) / len(losses[part])

    base = tiny(dataset, tmp_path / "s1", steps=60, checkpoint_every=60)
    train(base, log=lambda line: None)
    stage2 = dataclasses.replace(
        base,
        out=tmp_path / "s2",
        stage=2,
        init=tmp_path / "s1",
        optim=dataclasses.replace(base.optim, lr=3e-3),
    )
    train(stage2, log=lambda line: None)
    for run, factor in ((tmp_path / "s1", 0.7), (tmp_path / "s2", 0.9)):
        first, last = mean_loss(run, slice(0, 5)), mean_loss(run, slice(-5, None))
        assert last < factor * first, f"{run.name}: loss {first:.3f} -> {last:.3f}"


def test_ctrl_c_saves_a_checkpoint_that_resumes(dataset: Path, tmp_path: Path) -> None:
    import signal
    import time

    out = tmp_path / "run"
    cmd = [
        sys.executable,
        "-m",
        "vtam",
        "train",
        "--preset",
        "tiny",
        "--dataset",
        str(dataset),
        "--out",
        str(out),
    ]
    proc = subprocess.Popen(
        [*cmd, "--steps", "100000", "--checkpoint-every", "100000"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    try:
        deadline = time.monotonic() + 120
        metrics = out / "metrics.jsonl"
        while time.monotonic() < deadline and (
            not metrics.exists() or len(metrics.read_text().splitlines()) < 3
        ):
            time.sleep(0.1)
        proc.send_signal(signal.SIGINT)
        _, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, stderr.decode()[-2000:]
    assert "--resume" in stderr.decode()
    _, description = read_checkpoint(out)
    stopped = description["step"]
    assert stopped >= 3
    done = subprocess.run(
        [*cmd, "--steps", str(stopped + 2), "--resume"], capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 0, done.stderr
    assert read_checkpoint(out)[1]["step"] == stopped + 2

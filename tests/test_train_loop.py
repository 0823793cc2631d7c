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


def test_an_interrupted_stage_two_resumes_without_init(dataset: Path, tmp_path: Path) -> None:
    # --resume continues a stage-II run from its own checkpoint (backbone and expert); --init starts one
    s1 = train(tiny(dataset, tmp_path / "s1", steps=1), log=lambda line: None)
    stage2 = tiny(dataset, tmp_path / "s2", stage=2, init=s1, steps=2, checkpoint_every=2)
    first = train(stage2, log=lambda line: None)
    resumed = dataclasses.replace(stage2, init=None, resume=True, steps=4)
    last = train(resumed, log=lambda line: None)
    _, description = read_checkpoint(last)
    assert description["step"] == 4 and description["stage"] == 2
    before, after = load_file(str(first / "model.safetensors")), load_file(str(last / "model.safetensors"))
    backbone = [k for k in before if k.startswith("backbone.")]
    assert backbone and all(torch.equal(before[k], after[k]) for k in backbone)  # still stage I's, frozen
    assert any(not torch.equal(before[k], after[k]) for k in before if k.startswith("expert."))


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
    resumed, description = read_checkpoint(out)
    assert description["step"] == stopped + 2
    # Ctrl-C lets the step in progress finish before it saves: the resumed run is the uninterrupted one
    straight = train(tiny(dataset, tmp_path / "straight", steps=stopped + 2), log=lambda line: None)
    reference = load_file(str(straight / "model.safetensors"))
    for key in reference:
        torch.testing.assert_close(resumed[key], reference[key], rtol=1e-5, atol=1e-6, msg=key)


def test_a_run_killed_outright_resumes_from_its_last_checkpoint_with_the_same_results(
    dataset: Path, tmp_path: Path
) -> None:
    """SIGKILL (no handler, no last save) some steps after a checkpoint: `--resume` redoes those steps and ends
    where an uninterrupted run of the same seed ends, to float noise."""
    import signal
    import time

    steps, every = 12, 4
    straight = train(
        tiny(dataset, tmp_path / "a", steps=steps, checkpoint_every=every), log=lambda line: None
    )
    cmd = [sys.executable, "-m", "vtam", "train", "--preset", "tiny", "--dataset", str(dataset)]
    cmd += ["--out", str(tmp_path / "b"), "--checkpoint-every", str(every)]
    metrics = tmp_path / "b" / "metrics.jsonl"
    # it would run on and on: only the kill stops it, never the end of its steps
    log = tmp_path / "killed.log"
    with log.open("wb") as output:
        proc = subprocess.Popen([*cmd, "--steps", "100000"], stdout=output, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None:
            # the first checkpoint is on disk and the run is two steps past it
            latest = tmp_path / "b" / "checkpoints" / "latest"
            if latest.exists() and len(metrics.read_bytes().splitlines()) >= every + 2:
                break
            time.sleep(0.02)
        assert proc.poll() is None, log.read_text()[-2000:]
        proc.send_signal(signal.SIGKILL)  # Popen signals its own child by pid
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL
    killed_at = len(metrics.read_bytes().splitlines())
    _, description = read_checkpoint(tmp_path / "b")  # what `latest` names is whole
    saved = description["step"]
    assert saved % every == 0 and every <= saved < killed_at < steps, (saved, killed_at)

    done = subprocess.run(
        [*cmd, "--steps", str(steps), "--resume"], capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert f"resuming {tmp_path / 'b' / 'checkpoints' / f'step_{saved:06d}'} at step {saved}" in done.stdout

    reference = [json.loads(x) for x in (tmp_path / "a" / "metrics.jsonl").read_text().splitlines()]
    logged = [
        json.loads(x) for x in metrics.read_text().splitlines()
    ]  # every line whole: none torn by the kill
    # the killed run's steps, then the resumed run's: the steps between the checkpoint and the kill come twice
    assert [r["step"] for r in logged] == [*range(1, killed_at + 1), *range(saved + 1, steps + 1)]
    again = logged[killed_at:]
    assert [r["loss"] for r in again] == pytest.approx(
        [r["loss"] for r in reference[saved:]], rel=1e-5, abs=1e-7
    )
    for key in ("loss/video", "lr"):
        assert [r[key] for r in again] == pytest.approx(
            [r[key] for r in reference[saved:]], rel=1e-5, abs=1e-7
        )
    first = logged[saved:killed_at]  # what the killed run did past its checkpoint, redone the same
    assert [r["loss"] for r in first] == pytest.approx(
        [r["loss"] for r in again[: killed_at - saved]], rel=1e-5
    )

    a = load_file(str(straight / "model.safetensors"))
    b = load_file(str(resolve_checkpoint(tmp_path / "b") / "model.safetensors"))
    assert a.keys() == b.keys() and read_checkpoint(tmp_path / "b")[1]["step"] == steps
    for key in a:
        torch.testing.assert_close(a[key], b[key], rtol=1e-5, atol=1e-6, msg=key)
    assert not list((tmp_path / "b" / "checkpoints").glob(".tmp*")), (
        "the resumed run cleared what the kill left"
    )


# file operations a checkpoint writer makes (each an audit event raised just before the operation happens)
WRITES = {
    "os.mkdir",
    "open",
    "os.rename",
    "os.link",
    "os.remove",
    "os.rmdir",
    "shutil.rmtree",
    "shutil.copytree",
}


def test_a_kill_at_any_point_of_a_checkpoint_write_leaves_latest_whole(tmp_path: Path) -> None:
    """SIGKILL the writer just before each of its file operations in turn, for a new step and for a step saved
    before (a run started again in its folder): `latest` always names a whole checkpoint, the old or the new,
    and the next save clears what the kill left."""
    import os
    import shutil
    import signal
    import time
    import warnings

    from train.loop import save_checkpoint

    torch.manual_seed(0)
    model = torch.nn.Linear(3, 2)
    optimizer = torch.optim.AdamW(model.parameters(), lr=0.1)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda step: 1.0)
    config = preset("tiny")

    def save(run: Path, step: int, lr: float) -> None:
        """A checkpoint whose weights and optimizer both say which save it was (`lr`)."""
        with torch.no_grad():
            model.weight.fill_(lr)
        optimizer.param_groups[0]["lr"] = lr
        save_checkpoint(run, step, model, optimizer, scheduler, config, {})

    def killed_at(event: int, run: Path, step: int, lr: float) -> bool:
        """Save in a child process that SIGKILLs itself at its `event`-th file operation; False if it finished."""
        with warnings.catch_warnings():
            warnings.simplefilter(
                "ignore", DeprecationWarning
            )  # fork with threads: the child only writes files
            pid = os.fork()
        if pid == 0:  # the child: never returns into pytest
            seen = 0

            def hook(name: str, args: tuple[object, ...]) -> None:
                nonlocal seen
                if name in WRITES:
                    seen += 1
                    if seen == event:
                        os.kill(os.getpid(), signal.SIGKILL)

            try:
                sys.addaudithook(hook)
                save(run, step, lr)
            finally:
                os._exit(0)
        deadline = time.monotonic() + 30
        while (status := os.waitpid(pid, os.WNOHANG))[0] == 0:
            if time.monotonic() > deadline:
                os.kill(pid, signal.SIGKILL)
                os.waitpid(pid, 0)
                pytest.fail(f"the writer killed at operation {event} hung")
            time.sleep(0.005)
        code = os.waitstatus_to_exitcode(status[1])
        assert code in (0, -signal.SIGKILL), code
        return code == -signal.SIGKILL

    for before, step, lr in (((1, 0.1),), 2, 0.2), (((1, 0.1), (2, 0.2)), 2, 0.3):
        start = tmp_path / f"start-{lr}"
        for earlier_step, earlier_lr in before:
            save(start, earlier_step, earlier_lr)
        expected = {before[-1][1], lr}  # the last save before, or this one: nothing else
        for event in range(1, 200):
            run = tmp_path / f"run-{lr}-{event}"
            shutil.copytree(start, run)
            if not killed_at(event, run, step, lr):
                assert event > 3, "the writer was never killed"
                break
            folder = resolve_checkpoint(run)
            state = torch.load(folder / "state.pt", weights_only=True)
            saved_lr = state["optimizer"]["param_groups"][0]["lr"]
            assert saved_lr in expected, (event, folder)
            loaded, description = read_checkpoint(run)
            assert description["step"] == state["step"] == {0.1: 1}.get(saved_lr, 2)
            torch.testing.assert_close(loaded["weight"], torch.full((2, 3), saved_lr))  # from the same save
            save(run, 3, 0.4)  # the restarted run's next checkpoint
            assert resolve_checkpoint(run) == run / "checkpoints" / "step_000003"
            assert not list((run / "checkpoints").glob(".tmp*")), f"killed at {event}: left {os.listdir(run)}"
        else:
            pytest.fail("the writer never finished")

"""The Train view's session without a browser: real `vtam train` jobs on the tiny preset, launched, followed,
cancelled and seen again by a restarted app; bad input refused before any process starts."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

import web.train
from collect.files import write_json_atomic
from tests.waiting import wait_for
from web.paths import DataRoot, PathError
from web.train import JobError, TrainJobs


@pytest.fixture
def data(tmp_path: Path) -> Iterator[DataRoot]:
    """An empty data root; any job a failing test leaves behind is killed."""
    root = DataRoot(tmp_path / "DATA").ensure()
    yield root
    for job in root.area("runs").glob("*/job.json"):
        record = json.loads(job.read_text())
        if web.train._process_start(record["pid"]) == record["pid_start"]:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(record["pid"], signal.SIGKILL)


def test_preset_names_are_the_trainers() -> None:
    from train.config import PRESETS

    assert tuple(PRESETS) == web.train.PRESETS


def test_importing_web_train_leaves_the_ml_stack_out() -> None:
    # of the trainer's package only the torch-free checkpoint layout (train/checkpoints.py) comes in
    code = (
        "import sys, web.train\n"
        "print(','.join(sorted(m for m in sys.modules if m.split('.')[0] in ('torch', 'lerobot', 'train'))))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "train,train.checkpoints"


@pytest.mark.timeout(600)  # two real trainer processes: about 30 s on an idle 2-core machine
def test_jobs_run_report_progress_cancel_and_survive_an_app_restart(
    data: DataRoot, tiny_dataset: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("OMP_NUM_THREADS", "1")  # the jobs inherit it: the tiny model gains nothing from more
    shutil.copytree(tiny_dataset, data.resolve("datasets", "sim"))
    jobs = TrainJobs(data)
    s1 = jobs.launch("s1", "sim", "tiny", 1, 4)
    assert s1.status == "running" and s1.steps == 4 and s1.argv[-2:] == ("--out", str(s1.run))
    assert TrainJobs(data).job("s1").status == "running"  # an app restarted now sees it running
    with pytest.raises(JobError, match="already exists"):
        jobs.launch("s1", "sim", "tiny", 1, 10)

    done = wait_for(lambda: (p := jobs.progress("s1")).status != "running" and p, 240, what="s1 to finish")
    assert (done.status, done.exit_code, done.step, done.steps) == ("finished", 0, 4, 4), jobs.log_tail("s1")
    assert done.eta_s is None and done.losses.keys() == {"loss", "loss/video"}
    curves = jobs.curves("s1")
    assert {term: [s for s, _ in points] for term, points in curves.items()} == {
        "loss": [1, 2, 3, 4],
        "loss/video": [1, 2, 3, 4],
    }
    [checkpoint] = jobs.checkpoints("s1")
    assert (checkpoint.name, checkpoint.step, checkpoint.latest) == ("step_000004", 4, True)
    assert checkpoint.size_bytes > 0 and "done:" in jobs.log_tail("s1")
    record = json.loads((s1.run / "job.json").read_text())
    assert record["status"] == "finished" and record["exit_code"] == 0 and record["pid"] == s1.pid

    # stage 2 from it, long enough to be cancelled; only the interrupted checkpoint is saved
    s2 = jobs.launch("s2", "sim", "tiny", 2, 100_000, init="s1", extra_args=["--checkpoint-every", "100000"])
    assert s2.init == str(checkpoint.path) and s2.argv[-4:-2] == ("--init", str(checkpoint.path))
    running = wait_for(lambda: (p := jobs.progress("s2")).step >= 2 and p, 240, what="two logged steps")
    assert running.status == "running" and running.eta_s is not None and running.eta_s > 0
    assert running.samples_per_s is not None and running.samples_per_s > 0
    assert {"loss", "loss/action", "loss/state", "loss/force"} <= jobs.curves("s2").keys()

    restarted = TrainJobs(data)  # the app restarted: the same jobs, in the same states, from the disk
    assert {job.name: job.status for job in restarted.jobs()} == {"s1": "finished", "s2": "running"}
    assert restarted.cancel("s2").status == "cancelling"
    stopped = wait_for(
        lambda: (p := restarted.progress("s2")).status != "cancelling" and p, 240, what="s2 to stop"
    )
    assert (stopped.status, stopped.exit_code) == ("cancelled", 130), restarted.log_tail("s2")
    [saved] = restarted.checkpoints("s2")
    assert saved.latest and saved.step >= 2
    assert "interrupted" in restarted.log_tail("s2")
    with pytest.raises(JobError, match="not running"):
        restarted.cancel("s2")
    again = TrainJobs(data).jobs()
    assert [(job.name, job.status, job.exit_code) for job in again] == [
        ("s2", "cancelled", 130),
        ("s1", "finished", 0),
    ]


@pytest.fixture
def fake_root(data: DataRoot, monkeypatch: pytest.MonkeyPatch) -> DataRoot:
    """A dataset and two finished runs on disk (stage 1 and 2); starting any process fails the test."""
    (data.resolve("datasets", "sim") / "meta").mkdir(parents=True)
    (data.resolve("datasets", "sim") / "meta" / "info.json").write_text("{}")
    for name, stage in (("s1", 1), ("s2", 2)):
        folder = data.resolve("runs", name) / "checkpoints" / "step_000002"
        folder.mkdir(parents=True)
        (folder / "model.safetensors").write_bytes(b"weights")
        (folder / "config.json").write_text(json.dumps({"stage": stage, "step": 2}))
        (folder.parent / "latest").write_text("step_000002\n")

    def no_process(*args: object, **kwargs: object) -> None:
        raise AssertionError("a process was started")

    monkeypatch.setattr(web.train.subprocess, "Popen", no_process)
    return data


@pytest.mark.parametrize(
    ("arguments", "needle"),
    [
        ({"preset": "huge"}, "unknown preset 'huge'; choose one of tiny, cpu, small, paper"),
        ({"dataset": "nothing"}, "no dataset named 'nothing'"),
        ({"dataset": "../sim"}, "not allowed"),
        ({"name": "../x"}, "not allowed"),
        ({"name": "/tmp/x"}, "not allowed"),
        ({"name": "s1"}, "a run named 's1' already exists"),
        ({"stage": 2}, "stage 2 trains on a stage-1 backbone"),
        ({"stage": 3}, "stage must be 1"),
        ({"steps": 0}, "steps must be"),
        ({"init": "s1"}, "stage 1 trains the backbone from scratch"),
        ({"stage": 2, "init": "missing"}, "init: no run named 'missing'"),
        ({"stage": 2, "init": "s2"}, "stage-2 checkpoint, not stage 1"),
        ({"stage": 2, "init": "s1/step_000009"}, "no checkpoint 'step_000009'"),
        ({"stage": 2, "init": "s1/../s2"}, "not allowed"),
        ({"extra_args": ["--out=/tmp/elsewhere"]}, "--out is set by the job itself"),
    ],
)
def test_bad_input_is_refused_before_anything_starts(
    fake_root: DataRoot, arguments: dict[str, Any], needle: str
) -> None:
    launch: dict[str, Any] = {"name": "new", "dataset": "sim", "preset": "tiny", "stage": 1, "steps": 5}
    with pytest.raises((JobError, PathError), match=needle.replace("(", r"\(")):
        TrainJobs(fake_root).launch(**(launch | arguments))
    assert fake_root.names("runs") == ["s1", "s2"]


def test_stage_2_init_resolves_to_a_checkpoint_folder(fake_root: DataRoot) -> None:
    jobs = TrainJobs(fake_root)
    for init in ("s1", "s1/step_000002"):
        assert jobs._init_checkpoint(init) == fake_root.resolve("runs", "s1") / "checkpoints" / "step_000002"


def test_metrics_are_read_incrementally_and_a_half_written_line_waits(data: DataRoot) -> None:
    run = data.resolve("runs", "cli-run")  # made by `vtam train` outside the app
    run.mkdir()
    line = {"step": 1, "loss": 2.0, "loss/video": 2.0, "lr": 1e-3, "samples_per_s": 4.0, "time": 100.0}
    second = json.dumps(line | {"step": 2, "loss": 1.5, "loss/video": 1.5, "time": 101.0})
    (run / "metrics.jsonl").write_text(json.dumps(line) + "\n" + second[:20])
    jobs = TrainJobs(data)
    assert jobs.curves("cli-run") == {"loss": [(1, 2.0)], "loss/video": [(1, 2.0)]}
    with (run / "metrics.jsonl").open("a") as f:
        f.write(second[20:] + "\n")
    assert jobs.curves("cli-run")["loss"] == [(1, 2.0), (2, 1.5)]
    progress = jobs.progress("cli-run")
    assert (progress.status, progress.step, progress.losses) == (
        "external",
        2,
        {"loss": 1.5, "loss/video": 1.5},
    )
    assert jobs.log_tail("cli-run") == "" and jobs.checkpoints("cli-run") == []
    (run / "train.log").write_text("".join(f"line {i}\n" for i in range(100_000)) + "10%\r50%\r90%")
    assert jobs.log_tail("cli-run", lines=3) == "line 99998\nline 99999\n90%"


# A stand-in trainer that ignores SIGINT (and maybe SIGTERM) and sleeps: `python -c CODE --preset ...`.
STUBBORN = "import signal, sys, time\n{ignore}\nprint('started', flush=True)\ntime.sleep(60)\n"


@pytest.mark.parametrize(
    ("ignored", "exit_code", "signals"),
    [
        (("SIGINT",), -signal.SIGTERM, ["SIGINT", "SIGTERM"]),
        (("SIGINT", "SIGTERM"), None, ["SIGINT", "SIGTERM", "SIGKILL"]),
    ],
)
def test_cancel_escalates_to_sigterm_then_sigkill(
    data: DataRoot, ignored: tuple[str, ...], exit_code: int | None, signals: list[str]
) -> None:
    (data.resolve("datasets", "sim") / "meta").mkdir(parents=True)
    (data.resolve("datasets", "sim") / "meta" / "info.json").write_text("{}")
    code = STUBBORN.format(ignore="\n".join(f"signal.signal(signal.{s}, signal.SIG_IGN)" for s in ignored))
    jobs = TrainJobs(data, trainer=(sys.executable, "-c", code), term_after_s=0.5, kill_after_s=0.5)
    jobs.launch("stubborn", "sim", "tiny", 1, 10)
    wait_for(lambda: "started" in jobs.log_tail("stubborn"), 120, what="the stand-in to start")
    jobs.cancel("stubborn")
    # no polling from here on: the watch timer escalates and records the end by itself
    job = wait_for(
        lambda: (
            (j := json.loads((data.resolve("runs", "stubborn") / "job.json").read_text()))["status"]
            == "cancelled"
            and j
        ),
        120,
        what="the cancelled job's record",
    )
    assert job["signals"] == signals and job["exit_code"] == exit_code
    assert jobs.job("stubborn").status == "cancelled"


def test_a_pid_that_is_no_longer_ours_is_never_signalled(data: DataRoot) -> None:
    stranger = subprocess.Popen(["sleep", "30"], start_new_session=True)
    try:
        run = data.resolve("runs", "old")
        run.mkdir()
        # a job whose process ended while the app was down, its pid since reused by an unrelated process
        write_json_atomic(
            run / "job.json",
            {"pid": stranger.pid, "pid_start": 1, "status": "running", "steps": 10, "started_at": 1.0},
        )
        jobs = TrainJobs(data)
        job = jobs.job("old")
        assert job.status == "failed" and "without recording an exit code" in job.message
        with pytest.raises(JobError, match="not running"):
            jobs.cancel("old")
        assert stranger.poll() is None
    finally:
        stranger.kill()
        stranger.wait()

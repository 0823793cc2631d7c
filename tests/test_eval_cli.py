"""`vtam eval` as a user runs it: a policy served elsewhere, trials on the sim rig, the table; and bad input."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from collect.eval.results import trials_from_folders
from tests.policies import Still
from train.policy import PolicyServer


def vtam(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "vtam", *args], capture_output=True, text=True, timeout=300, check=False
    )


def test_vtam_eval_runs_a_served_policy_on_the_sim_rig_and_prints_the_table(tmp_path: Path) -> None:
    server = PolicyServer(Still(checkpoint="still/step_000003"), port=0).start()
    try:
        out = tmp_path / "eval"
        url = f"ws://127.0.0.1:{server.port}"
        run = vtam(
            "eval",
            "--policy-url",
            url,
            "--trials",
            "2",
            "--seconds",
            "1.5",
            "--out",
            str(out),
            "--label",
            "hold",
        )
    finally:
        server.stop()
    assert run.returncode == 0, run.stderr
    assert "evaluating still/step_000003: 2 trials of pick_place_chip" in run.stdout
    assert run.stdout.count("failure (sim: ") == 0 and run.stdout.count(": failure;") == 2  # never placed
    assert "| pick_place_chip | 0/2 (0%, 95% CI 0-66%) |" in run.stdout
    assert [t.checkpoint for t in trials_from_folders([out])] == ["still/step_000003 (hold)"] * 2
    again = vtam("eval", "--results", str(out))
    assert again.returncode == 0 and "0/2" in again.stdout


@pytest.mark.parametrize(
    ("args", "message"),
    [
        ((), "name one policy: --checkpoint RUN, --lerobot-policy PATH or --policy-url"),
        (("--checkpoint", "nowhere"), "no checkpoint at nowhere"),
        (("--policy-url", "ws://127.0.0.1:9"), "cannot reach the policy server at ws://127.0.0.1:9"),
        (("--policy-url", "ws://127.0.0.1:9", "--trials", "0"), "--trials must be >= 1"),
        (("--policy-url", "ws://127.0.0.1:9", "--noise", "1.5"), "--noise from 0 to 1"),
        (("--results", "no-such-folder"), "no such folder: no-such-folder"),
    ],
)
def test_vtam_eval_refuses_bad_input_with_a_clear_error(
    args: tuple[str, ...], message: str, tmp_path: Path
) -> None:
    run = subprocess.run(
        [sys.executable, "-m", "vtam", "eval", "--out", str(tmp_path / "eval"), *args],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
        cwd=tmp_path,
    )
    assert run.returncode == 2, run.stdout + run.stderr
    assert message in run.stderr
    assert "Traceback" not in run.stderr
    assert not (tmp_path / "eval").exists()  # nothing was recorded


def test_a_stage_1_checkpoint_is_refused_before_the_rig_opens(
    tiny_checkpoints: tuple[Path, Path], tmp_path: Path
) -> None:
    run = vtam("eval", "--checkpoint", str(tiny_checkpoints[0]), "--out", str(tmp_path / "eval"))
    assert run.returncode == 2 and "stage-1 checkpoint; a policy needs stage 2" in run.stderr
    assert not (tmp_path / "eval").exists()


def test_vtam_eval_runs_a_checkpoint_in_a_policy_server_child_that_ends_with_it(
    tiny_checkpoints: tuple[Path, Path], tmp_path: Path
) -> None:
    out = tmp_path / "eval"
    run = vtam(
        "eval", "--checkpoint", str(tiny_checkpoints[1]), "--trials", "1", "--seconds", "3", "--out", str(out)
    )
    assert run.returncode == 0, run.stdout + run.stderr
    # the policy ran out of the rig's process, in a `vtam serve-policy` child of its own, as in the app
    served = re.search(r"the policy is served by pid (\d+) at ws://127\.0\.0\.1:\d+", run.stdout)
    assert served is not None, run.stdout
    with pytest.raises(ProcessLookupError):  # and it ended with the evaluation
        os.kill(int(served.group(1)), 0)
    # the trial's line carries the policy's figures, the share of ticks held among them
    assert re.search(r"trial seed \d+: .*actions sent, \d+ ticks held \(\d+\.\d%\)", run.stdout), run.stdout
    (trial,) = trials_from_folders([out])
    assert trial.checkpoint.startswith("s2/step_")


RIG_WITHOUT_JUDGE = """
name = "bench"
[devices.front]
type = "sim-camera"
[devices.wrist]
type = "sim-camera"
[devices.tactile]
type = "sim-gelsight"
[devices.arm]
type = "sim-xarm6"
[devices.gripper]
type = "sim-gripper"
[devices.teleop]
type = "target"
autopilot = false
"""


def test_with_a_rig_the_operator_resets_and_labels_each_trial_at_the_console(tmp_path: Path) -> None:
    rig = tmp_path / "rig.toml"
    rig.write_text(RIG_WITHOUT_JUDGE)  # sim devices, but nothing that knows the truth: as on a real rig
    server = PolicyServer(Still(checkpoint="still/step_000003"), port=0).start()
    try:
        url = f"ws://127.0.0.1:{server.port}"
        out = tmp_path / "eval"
        args = [
            "eval",
            "--rig",
            str(rig),
            "--policy-url",
            url,
            "--trials",
            "3",
            "--seconds",
            "1.0",
            "--out",
            str(out),
        ]
        # Enter to start each trial, then its label: success, failure, and one left unlabelled
        run = subprocess.run(
            [sys.executable, "-m", "vtam", *args],
            input="\ny\n\nn\n\n\n",
            capture_output=True,
            text=True,
            timeout=300,
            check=False,
        )
    finally:
        server.stop()
    assert run.returncode == 0, run.stderr
    assert run.stdout.count("reset the scene") == 3 and run.stdout.count("did it succeed?") == 3
    assert [t.success for t in trials_from_folders([out])] == [True, False, None]
    assert "| pick_place_chip | 1/2 (50%, 95% CI 9-91%), 1 pending |" in run.stdout


SMALL_SIM_RIG = RIG_WITHOUT_JUDGE.replace(
    'type = "sim-camera"', 'type = "sim-camera"\nwidth = 160\nheight = 120'
)
SMALL_SIM_RIG = SMALL_SIM_RIG.replace("autopilot = false", "autopilot = true")


def test_a_sim_rig_toml_with_the_autopilot_is_judged_by_the_sim_at_its_own_camera_size(
    tmp_path: Path,
) -> None:
    rig = tmp_path / "rig.toml"
    rig.write_text(SMALL_SIM_RIG)  # what bench.closed_loop writes: sim devices, smaller cameras
    server = PolicyServer(Still(checkpoint="still/step_000003"), port=0).start()
    try:
        out = tmp_path / "eval"
        url = f"ws://127.0.0.1:{server.port}"
        args = ("--rig", str(rig), "--policy-url", url, "--trials", "1", "--seconds", "1.0", "--seed", "42")
        run = vtam("eval", *args, "--out", str(out))  # no stdin: a console prompt would fail the run
    finally:
        server.stop()
    assert run.returncode == 0, run.stdout + run.stderr
    assert "reset the scene" not in run.stdout and ": failure;" in run.stdout  # the sim judged the trial
    (trial,) = trials_from_folders([out])
    assert trial.success is False
    (sidecar,) = out.glob("*.json")
    episode = json.loads(sidecar.read_text())["episode"]
    sizes = {s["name"]: (s.get("width"), s.get("height")) for s in episode["streams"]}
    assert sizes["front"] == sizes["wrist"] == (160, 120)
    assert episode["extra"]["seed"] == "42" and episode["rig"]["devices"]["front"]["width"] == 160

"""`vtam record` end to end on the sim rig: kill -9 then recover, a disk that fills, the command line itself."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
from mcap.reader import make_reader

from collect.recorder.episode import CHUNK_SIZE
from collect.recorder.recorder import RecorderSettings
from collect.recorder.recover import is_complete, scan
from collect.session import SessionPlan, record_episodes
from tests.waiting import wait_for

VTAM = [sys.executable, "-m", "vtam"]


def run_vtam(*args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*VTAM, *args], capture_output=True, text=True, timeout=timeout)


def messages(path: Path) -> list[tuple[str, int]]:
    with path.open("rb") as f:
        return [(c.topic, m.log_time) for _, c, m in make_reader(f).iter_messages(log_time_order=False)]


def test_record_command_writes_episodes_and_prints_diagnostics(tmp_path: Path) -> None:
    out = tmp_path / "rec"
    proc = run_vtam("record", "--out", str(out), "--episodes", "2", "--seconds", "1.5", "--task", "pick chip")
    assert proc.returncode == 0, proc.stderr
    files = sorted(out.glob("*.mcap"))
    assert len(files) == 2 and all(f.name.startswith("pick-chip_") for f in files)
    for f in files:
        assert is_complete(f)
        sidecar = json.loads(f.with_suffix(".json").read_text())
        assert sidecar["status"] == "complete" and sidecar["episode"]["task"] == "pick chip"
        topics = {t for t, _ in messages(f)}
        assert {
            "/front/image",
            "/wrist/image",
            "/tactile/image",
            "/arm/state",
            "/tf",
            "/gripper/state",
        } <= topics
        assert "/teleop/command" in topics
    # the diagnostics table, once per episode
    assert proc.stdout.count("rate/nominal Hz") == 2
    for stream in ("front", "wrist", "tactile", "arm", "gripper", "teleop"):
        assert f"\n{stream} " in proc.stdout
    assert "recorded 2/2 episodes" in proc.stdout


def test_record_rejects_a_bad_rig_file(tmp_path: Path) -> None:
    rig = tmp_path / "rig.toml"
    rig.write_text('[devices.front]\ntype = "sim-camera"\nfps = 30\n')
    proc = run_vtam("record", "--out", str(tmp_path / "rec"), "--rig", str(rig), "--seconds", "1")
    assert proc.returncode == 2
    assert "devices.front.fps" in proc.stderr and "Traceback" not in proc.stderr
    assert not list((tmp_path / "rec").glob("*.mcap")) if (tmp_path / "rec").exists() else True


def test_kill_9_mid_episode_then_recover_loses_at_most_the_last_second(tmp_path: Path) -> None:
    out = tmp_path / "rec"
    proc = subprocess.Popen(
        [*VTAM, "record", "--out", str(out), "--episodes", "1", "--seconds", "60"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
    )
    try:
        # killed mid-episode, some MiB in (a few seconds of recording at whatever speed this machine runs)
        wait_for(
            lambda: out.exists() and any(f.stat().st_size > 6 << 20 for f in out.glob("*.mcap")),
            120,
            what="a recording of 6 MiB",
        )
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    (path,) = out.glob("*.mcap")
    truncated = path.read_bytes()
    assert not is_complete(path)
    assert json.loads(path.with_suffix(".json").read_text())["status"] == "recording"
    held = scan(path)  # what the killed file holds: its valid prefix

    result = run_vtam("record", "--recover", str(path))
    assert result.returncode == 0, result.stderr
    assert is_complete(path)
    kept = sorted(path.parent.glob("*.truncated"))
    assert len(kept) == 1 and kept[0].read_bytes() == truncated  # the original is kept aside untouched
    recovered = messages(path)
    # every stream is there, every message of the valid prefix was kept, and what was lost on disk is the chunk
    # the kill cut (~1 MiB: under half a second of this rig's ~2.2 MB/s)
    assert {t for t, _ in recovered} >= {"/front/image", "/wrist/image", "/tactile/image", "/arm/state"}
    assert len(recovered) == held.messages > 0
    lost = len(truncated) - held.data_end_offset
    assert 0 <= lost < 2 * CHUNK_SIZE, f"lost {lost} bytes after the last complete record"
    sidecar = json.loads(path.with_suffix(".json").read_text())
    assert sidecar["status"] == "recovered" and sidecar["outcome"]["stop_reason"] == "interrupted"
    assert "repaired" in result.stdout or "kept" in result.stdout


def test_next_session_recovers_an_interrupted_episode_first(tmp_path: Path) -> None:
    out = tmp_path / "rec"
    (result,) = record_episodes(
        SessionPlan(out=out, seconds=1.5), settings=RecorderSettings(min_free_bytes=1 << 26)
    )
    data = result.path.read_bytes()
    result.path.write_bytes(data[: len(data) * 2 // 3])  # as if the recorder died there
    sidecar = json.loads(result.sidecar.read_text())
    sidecar["status"] = "recording"
    result.sidecar.write_text(json.dumps(sidecar))
    logs: list[str] = []
    record_episodes(
        SessionPlan(out=out, seconds=1.0), settings=RecorderSettings(min_free_bytes=1 << 26), log=logs.append
    )
    assert any("recovered interrupted episode" in line for line in logs)
    assert is_complete(result.path)
    assert len(list(out.glob("*.mcap"))) == 2


@pytest.fixture
def small_disk(tmp_path: Path) -> Iterator[Path]:
    """A 12 MiB tmpfs: a real filesystem that really fills (needs root, as in CI)."""
    mount = tmp_path / "small"
    mount.mkdir()
    done = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=12m", "tmpfs", str(mount)], capture_output=True
    )
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({done.stderr.decode().strip()}); CI runs this as root")
    try:
        yield mount
    finally:
        subprocess.run(["umount", "-l", str(mount)], check=False)


@pytest.mark.parametrize("reserve_mib", [0, 4])
def test_disk_full_stops_cleanly_and_keeps_a_valid_file(small_disk: Path, reserve_mib: int) -> None:
    other = small_disk / "earlier-episode.mcap"
    other.write_bytes(b"x" * 1024)  # something recorded before must survive untouched
    settings = RecorderSettings(min_free_bytes=1 << 20, planned_margin=0, reserve_bytes=reserve_mib << 20)
    logs: list[str] = []
    results = record_episodes(
        SessionPlan(out=small_disk / "rec", episodes=3, seconds=20), settings=settings, log=logs.append
    )
    assert len(results) == 1, "the session stops at the full disk instead of starting more episodes"
    result = results[0]
    assert result.outcome.stop_reason == "disk_full"
    assert "full" in result.outcome.notes
    assert result.duration_s < 15  # it stopped when the disk filled, not at the planned end
    check = scan(result.path)
    if reserve_mib:  # stopped above the reserve: finished normally, with its summary and outcome
        assert check.complete and "nearly full" in result.outcome.notes
        with result.path.open("rb") as f:
            outcome = {m.name: dict(m.metadata) for m in make_reader(f).iter_metadata()}["outcome"]
        assert outcome["stop_reason"] == "disk_full" and "nearly full" in outcome["notes"]
    else:  # the write itself failed: cut back to the last whole chunk and sealed (no summary)
        assert check.error is not None and "summary" in check.error
    assert len(messages(result.path)) > 100
    assert other.read_bytes() == b"x" * 1024
    assert any("stopping the session" in line for line in logs)


def test_a_second_recorder_in_the_same_folder_is_refused(tmp_path: Path) -> None:
    from collect.files import folder_lock

    out = tmp_path / "rec"
    with folder_lock(out, what="recording"):
        second = run_vtam("record", "--out", str(out), "--seconds", "1")
        recover = run_vtam("record", "--recover", str(out / "some.mcap"))
    assert second.returncode == 2 and "in use by pid" in second.stderr and "Traceback" not in second.stderr
    assert recover.returncode == 2 and "in use by pid" in recover.stderr
    assert not list(out.glob("*.mcap"))

"""`vtam convert` on episodes recorded on the sim rig: real MCAP in, a real LeRobot dataset out."""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from collect.config import RigConfig, SimCameraConfig
from collect.recorder.recorder import RecorderSettings
from collect.session import SessionPlan, record_episodes
from dataset.convert import ConvertOptions, convert, read_index
from dataset.episode import EpisodeError
from tests.waiting import wait_for

SETTINGS = RecorderSettings(min_free_bytes=1 << 26)
FAST = ConvertOptions(workers=1, on_gap="drop-span", min_span_s=0.5)


@pytest.fixture(scope="module")
def recordings(tmp_path_factory: pytest.TempPathFactory) -> dict[str, list[Path]]:
    root = tmp_path_factory.mktemp("recordings")
    # 6 s reaches the grasp (~3 s in): contact-free frames first, then the gel pressed
    main = record_episodes(SessionPlan(out=root / "a", episodes=2, seconds=6.0, seed=11), settings=SETTINGS)
    more = record_episodes(
        SessionPlan(out=root / "b", episodes=1, seconds=2.0, seed=12, calibrate_tactile=True),
        settings=SETTINGS,
    )
    small_rig = RigConfig(devices={**RigConfig().devices, "front": SimCameraConfig(width=320, height=240)})
    other = record_episodes(
        SessionPlan(out=root / "c", episodes=1, seconds=2.0, seed=13), small_rig, settings=SETTINGS
    )
    return {
        "main": [r.path for r in main],
        "more": [r.path for r in more],
        "other_rig": [r.path for r in other],
    }


def tree_digest(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def load(root: Path, **kwargs: Any) -> Any:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset(f"local/{root.name}", root=root, **kwargs)


@pytest.fixture(scope="module")
def converted(recordings: dict[str, list[Path]], tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("datasets") / "chip"
    report = convert(recordings["main"], root, FAST)
    assert len(report.converted) == 2, report.summary()
    return root


def test_dataset_loads_in_lerobot_with_features_shapes_and_names(converted: Path) -> None:
    ds = load(converted)
    features = ds.meta.features
    assert features["observation.images.front"]["shape"] == (480, 640, 3)
    assert features["observation.images.wrist"]["shape"] == (480, 640, 3)
    assert features["observation.images.tactile"]["shape"] == (240, 320, 3)
    assert features["observation.state"]["shape"] == (16,)
    assert features["observation.state"]["names"][:7] == [*(f"joint{i}" for i in range(1, 7)), "gripper"]
    assert features["action"]["shape"] == (7,)
    assert features["observation.virtual_force"]["names"] == ["fx", "fy", "fz"]
    item = ds[10]
    assert tuple(item["observation.images.front"].shape) == (3, 480, 640)
    assert tuple(item["observation.images.tactile"].shape) == (3, 240, 320)
    records = read_index(converted)
    total = 0
    for record in records:
        start, stop = record["span"]
        total += stop - start
        assert record["task"] == "pick_place_chip" and len(record["sha256"]) == 64
        assert record["virtual_force"]["reference"]["source"]
    # one frame per tick of the 30 Hz grid over the episode: ~6 s each
    assert ds.num_frames == total
    assert 2 * 5.5 * 30 <= ds.num_frames <= 2 * 6.0 * 30


def test_delta_timestamps_windows(converted: Path) -> None:
    fps = 30
    delta = {
        "observation.images.front": [-3 / fps, 0.0],
        "observation.images.tactile": [-3 / fps, 0.0],
        "action": [k / fps for k in range(54)],
    }
    ds = load(converted, delta_timestamps=delta)
    item = ds[40]
    assert tuple(item["observation.images.front"].shape) == (2, 3, 480, 640)
    assert tuple(item["action"].shape) == (54, 7)
    assert "action_is_pad" in item and item["action_is_pad"].shape == (54,)


def test_virtual_force_is_zero_free_and_presses_when_gripping(converted: Path) -> None:
    table = load(converted).hf_dataset
    force = np.stack([np.asarray(v) for v in table["observation.virtual_force"]])
    grip = np.stack([np.asarray(v) for v in table["observation.state"]])[:, 6]
    early = np.asarray(table["frame_index"]) < 30
    free = force[early & (grip > 0.99)]  # the first second of an episode: gripper open, far from the chip
    pressed = force[grip < 0.5]  # the gripper closed on the chip
    assert len(free) > 20 and len(pressed) > 10
    assert np.abs(free).max() < 0.01
    assert np.median(pressed[:, 2]) > 0.01 > np.abs(free[:, 2]).max()


def test_success_and_done_on_the_last_frame(converted: Path) -> None:
    ds = load(converted)
    done = np.array([bool(ds.hf_dataset[i]["next.done"]) for i in range(ds.num_frames)])
    assert done.sum() == ds.num_episodes
    ends = np.flatnonzero(done)
    episodes = np.array([int(ds.hf_dataset[int(i)]["episode_index"]) for i in ends])
    assert sorted(episodes.tolist()) == list(range(ds.num_episodes))


def test_converting_again_does_not_duplicate_and_sessions_append(
    recordings: dict[str, list[Path]], converted: Path, tmp_path: Path
) -> None:
    # on a copy: the module's dataset stays the two episodes its other tests (in any order) read
    converted = Path(shutil.copytree(converted, tmp_path / converted.name))
    before = load(converted).num_episodes
    report = convert(recordings["main"], converted, FAST)
    assert [e.status for e in report.episodes] == ["skipped", "skipped"]
    assert load(converted).num_episodes == before
    report = convert(recordings["more"], converted, FAST)
    assert len(report.converted) == 1
    # that session stored a calibration frame, and the converter used it as the reference
    assert read_index(converted)[-1]["virtual_force"]["reference"]["source"] == "calibration"
    ds = load(converted)
    assert ds.num_episodes > before
    assert len(read_index(converted)) == ds.num_episodes


def test_a_mismatched_rig_is_refused_and_the_dataset_untouched(
    recordings: dict[str, list[Path]], converted: Path
) -> None:
    digest = tree_digest(converted)
    with pytest.raises(ValueError, match=r"observation\.images\.front"):
        convert(recordings["other_rig"], converted, FAST)
    assert tree_digest(converted) == digest


def test_bad_files_name_the_file_and_leave_the_dataset_untouched(
    recordings: dict[str, list[Path]], converted: Path, tmp_path: Path
) -> None:
    digest = tree_digest(converted)
    not_mcap = tmp_path / "notes.mcap"
    not_mcap.write_text("this is not an episode")
    missing = tmp_path / "no_tactile.mcap"
    _copy_without(recordings["more"][0], missing, "/tactile/image")
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    for bad, needle in [(not_mcap, "not an MCAP"), (missing, "/tactile/image"), (empty, "not an MCAP")]:
        with pytest.raises(EpisodeError) as err:
            convert([bad], converted, FAST)
        assert str(bad) in str(err.value) and needle in str(err.value)
        assert tree_digest(converted) == digest


def test_a_truncated_episode_is_recovered_and_converted(
    recordings: dict[str, list[Path]], tmp_path: Path
) -> None:
    source = recordings["more"][0]
    cut = tmp_path / source.name
    data = source.read_bytes()
    cut.write_bytes(data[: int(len(data) * 0.7)])
    report = convert([cut], tmp_path / "ds", FAST)
    assert len(report.converted) == 1
    assert "recovered" in report.converted[0].message
    assert (tmp_path / f"{source.name}.truncated").exists()


def files_under(folder: Path) -> set[Path]:
    """The files below `folder`, relative to it (a file a writer removes meanwhile is left out)."""
    found = set()
    with contextlib.suppress(OSError):
        for path in folder.rglob("*"):
            if path.is_file():
                found.add(path.relative_to(folder))
    return found


def test_killing_a_conversion_leaves_the_previous_dataset_unchanged(
    recordings: dict[str, list[Path]], tmp_path: Path
) -> None:
    root = tmp_path / "ds"
    convert(recordings["more"], root, FAST)
    digest = tree_digest(root)
    proc = subprocess.Popen(
        [sys.executable, "-m", "vtam", "convert", *map(str, recordings["main"]), "--dataset", str(root)],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        start_new_session=True,  # so that its worker processes die with it
    )
    try:
        # killed once the new episodes' writing has begun: a file the published dataset does not have appears in
        # the staging copy (whatever this machine's speed, the kill lands mid-conversion, before the publish)
        published = files_under(root)
        staging = f".{root.name}.staging-"

        def writing() -> bool:
            stagings = [p for p in tmp_path.iterdir() if p.name.startswith(staging)]
            return any(files_under(s) - published for s in stagings)

        wait_for(writing, 120, what="the conversion writing into its staging copy")
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert tree_digest(root) == digest
    assert load(root).num_episodes == len(read_index(root))
    # the next conversion cleans up after the killed one and succeeds
    report = convert(recordings["main"], root, FAST)
    assert len(report.converted) == 2
    assert not any(p.name.startswith(f".{root.name}.staging-") for p in tmp_path.iterdir())


def test_two_conversions_at_once_on_one_dataset_one_converts_the_other_is_refused(
    recordings: dict[str, list[Path]], tmp_path: Path
) -> None:
    root = tmp_path / "ds"
    # both take the lock once their first (short) episode is ready; the winner holds it through the long one
    sources = [recordings["more"][0], recordings["main"][0]]
    command = [sys.executable, "-m", "vtam", "convert", *map(str, sources), "--dataset", str(root)]
    command += ["--workers", "1", "--on-gap", "drop-span", "--min-span-s", "0.5"]
    procs = [
        subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(2)
    ]
    try:
        outputs = [proc.communicate(timeout=300) for proc in procs]
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
                proc.wait(timeout=10)
    runs = [(proc.pid, proc.returncode, out, err) for proc, (out, err) in zip(procs, outputs, strict=True)]
    converted = [r for r in runs if r[1] == 0]
    refused = [r for r in runs if r[1] != 0]
    assert len(converted) == 1 and len(refused) == 1, runs
    (winner, _, out, _), (_, code, _, err) = converted[0], refused[0]
    assert "2 episode(s) converted" in out
    assert code == 2 and "Traceback" not in err
    assert f"error: dataset {root} is being written by another conversion (pid {winner})" in err
    assert f"the dataset at {root} was left as it was" in err
    # a gap on a loaded machine may split an episode into spans, each a dataset episode with its record
    records = read_index(root)
    assert {Path(r["source"]).name for r in records} == {p.name for p in sources}
    assert load(root).num_episodes == len(records) >= 2
    assert sorted(p.name for p in tmp_path.iterdir()) == [".ds.lock", "ds"]  # no staging copy left behind


def test_convert_command_line(recordings: dict[str, list[Path]], tmp_path: Path) -> None:
    root = tmp_path / "cli"
    folder = recordings["more"][0].parent
    # a sim recording made on a loaded machine misses ticks; the CLI's tolerance option bridges them
    options = ["--dataset", str(root), "--workers", "1", "--tolerance-ms", "250"]
    out = subprocess.run(
        [sys.executable, "-m", "vtam", "convert", str(folder), *options],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stdout + out.stderr
    assert "1 episode(s) converted" in out.stdout
    records = [json.loads(line) for line in (root / "vtam_episodes.jsonl").read_text().splitlines()]
    assert records[0]["source"].endswith(".mcap")
    bad = subprocess.run(
        [sys.executable, "-m", "vtam", "convert", str(tmp_path / "nope.mcap"), "--dataset", str(root)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert bad.returncode == 2 and "nope.mcap" in bad.stderr and "Traceback" not in bad.stderr


def _copy_without(source: Path, target: Path, topic: str) -> None:
    """A real, complete MCAP holding every channel of `source` but `topic` (an episode missing a stream)."""
    with source.open("rb") as f, target.open("wb") as out:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        writer = Writer(out)
        writer.start()
        schema_ids = {
            sid: writer.register_schema(s.name, s.encoding, s.data) for sid, s in summary.schemas.items()
        }
        channel_ids = {
            cid: writer.register_channel(c.topic, c.message_encoding, schema_ids[c.schema_id])
            for cid, c in summary.channels.items()
            if c.topic != topic
        }
        for meta in reader.iter_metadata():
            writer.add_metadata(meta.name, dict(meta.metadata))
        for _, channel, message in reader.iter_messages():
            if channel.topic != topic:
                writer.add_message(
                    channel_ids[channel.id],
                    message.log_time,
                    message.data,
                    message.publish_time,
                    message.sequence,
                )
        writer.finish()


def test_a_conversion_that_commits_while_another_prepares_keeps_its_records(
    recordings: dict[str, list[Path]], tmp_path: Path
) -> None:
    root = tmp_path / "ds"
    first, second = recordings["main"]
    convert([first], root, FAST)
    inside: list[object] = []

    def progress(name: str, done: int, total: int) -> None:
        # the outer conversion has read the index and skipped `first`, and holds no lock yet: another one
        # converts `more` and commits in between
        if not inside:
            inside.append(convert(recordings["more"], root, FAST))

    convert([first, second], root, FAST, progress=progress)
    records = read_index(root)  # one per dataset episode: a gap may split a recording into spans
    assert {Path(r["source"]).name for r in records} == {p.name for p in [first, second, *recordings["more"]]}
    assert load(root).meta.total_episodes == len(records) >= 3

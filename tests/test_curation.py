"""Curation on real inputs: episodes recorded on the sim rig, converted by `vtam convert`, then listed,
relabelled, annotated, deleted and restored, split and merged, and read back through lerobot."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from collect.recorder.episode import read_sidecar, sidecar_path
from collect.recorder.recorder import RecorderSettings
from collect.session import SessionPlan, record_episodes
from dataset import curation
from dataset.convert import ConvertOptions, convert, read_index
from dataset.episode import read_episode
from dataset.lerobot_writer import DatasetLockedError, DatasetWriter, features

# these tests curate, they do not align: a tolerance of half a recording bridges any gap a busy host leaves in
# the sim's streams (hundreds of ms on a loaded 2-core machine), so each recording is one dataset episode
FAST = ConvertOptions(workers=1, on_gap="drop-span", min_span_s=0.5, tolerance_ms=1000.0)


@pytest.fixture(scope="module")
def recordings(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("recordings") / "session"
    record_episodes(
        SessionPlan(out=out, episodes=3, seconds=2.0),
        settings=RecorderSettings(min_free_bytes=1 << 26),
        log=lambda _: None,
    )
    return out


@pytest.fixture(scope="module")
def converted(recordings: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Never changed by a test: tests that edit a dataset take a copy (`dataset`)."""
    root = tmp_path_factory.mktemp("datasets") / "chip"
    report = convert(sorted(recordings.glob("*.mcap")), root, FAST)
    assert len(report.converted) == 3, report.summary()
    return root


@pytest.fixture
def dataset(converted: Path, tmp_path: Path) -> Path:
    root = tmp_path / "chip"
    shutil.copytree(converted, root)
    return root


@pytest.fixture
def folder(recordings: Path, tmp_path: Path) -> Path:
    out = tmp_path / "recordings"
    shutil.copytree(recordings, out)
    return out


def load(root: Path) -> Any:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset(f"local/{root.name.strip('.')}", root=root)


def digests(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def first_capture(root: Path) -> list[int]:
    """Per episode, the front camera's capture time of its first frame: who the episode is, whatever its index."""
    import pyarrow.parquet as pq

    out: dict[int, int] = {}
    for path in sorted((root / "data").glob("*/*.parquet")):
        table = pq.read_table(path, columns=["episode_index", "frame_index", "capture_ns"]).to_pydict()
        for ep, frame, capture in zip(
            table["episode_index"], table["frame_index"], table["capture_ns"], strict=True
        ):
            if frame == 0:
                out[ep] = capture[0]
    return [out[i] for i in range(len(out))]


def assert_consistent(root: Path, identity: dict[str, int]) -> list[dict[str, Any]]:
    """lerobot loads the dataset; the jsonl has one record per episode, in order, each naming the episode
    that really sits at its index (`identity`: source -> first capture time, from the original dataset)."""
    ds = load(root)
    records = read_index(root)
    assert [r["episode_index"] for r in records] == list(range(ds.num_episodes))
    assert [identity[r["source"]] for r in records] == first_capture(root)
    assert ds.meta.stats["next.success"]["count"][0] == ds.num_frames  # stats cover the edited dataset
    success = np.asarray(ds.hf_dataset["next.success"], dtype=bool).reshape(-1)
    done = np.asarray(ds.hf_dataset["next.done"], dtype=bool).reshape(-1)
    episode = np.asarray(ds.hf_dataset["episode_index"])
    for r in records:
        assert (
            success[episode == r["episode_index"]].tolist()
            == (done[episode == r["episode_index"]] & bool(r["success"])).tolist()
        )
    return records


@pytest.fixture(scope="module")
def identity(converted: Path) -> dict[str, int]:
    return {r["source"]: c for r, c in zip(read_index(converted), first_capture(converted), strict=True)}


# ---- inspecting ----------------------------------------------------------------------------------------


def test_module_imports_without_torch() -> None:
    code = "import sys, dataset.curation; sys.exit(1 if {'torch', 'lerobot'} & set(sys.modules) else 0)"
    assert subprocess.run([sys.executable, "-c", code], check=False).returncode == 0


def test_list_inspect_and_stats_of_a_dataset(converted: Path, recordings: Path) -> None:
    episodes = curation.list_episodes(converted)
    records = read_index(converted)
    assert [e.index for e in episodes] == [0, 1, 2]
    lengths = [r["span"][1] - r["span"][0] for r in records]
    assert [e.frames for e in episodes] == lengths
    assert [e.duration_s for e in episodes] == pytest.approx([n / 30 for n in lengths])
    for e, r in zip(episodes, records, strict=True):
        sidecar = read_sidecar(Path(r["source"]))
        assert sidecar is not None
        assert (e.task, e.operator, e.success) == (
            "pick_place_chip",
            sidecar["episode"]["operator"],
            r["success"],
        )
        assert (e.sync_ok, e.problems) == (sidecar["sync"]["ok"], sidecar["sync"]["problems"])
        assert e.source == r["source"] and Path(str(e.source)).parent == recordings
        assert not e.deleted and e.file is None
    assert curation.episode_summary(converted, 2) == episodes[2]
    stats = curation.dataset_stats(converted)
    assert stats["kind"] == "dataset"
    assert stats["episodes"] == 3 and stats["frames"] == sum(lengths) and stats["deleted"] == 0
    assert stats["duration_s"] == pytest.approx(sum(lengths) / 30)
    assert stats["tasks"]["pick_place_chip"]["episodes"] == 3
    succeeded = sum(bool(r["success"]) for r in records)
    assert stats["success_rate"] == pytest.approx(succeeded / 3)
    assert json.loads(json.dumps(stats)) == stats


def test_thumbnails_from_the_video_and_from_the_mcap(converted: Path, recordings: Path) -> None:
    front = curation.thumbnail(converted, 0)
    assert front.shape == (120, 160, 3) and front.dtype == np.uint8 and front.std() > 5
    source = Path(read_index(converted)[0]["source"])
    raw = curation.thumbnail(recordings, source.name)
    assert raw.shape == (120, 160, 3) and raw.dtype == np.uint8
    # the same moment of the same camera: only compression and a frame of alignment apart
    assert np.abs(front.astype(float) - raw).mean() < 8
    wrist = curation.thumbnail(converted, 0, camera="wrist")
    assert np.abs(front.astype(float) - wrist).mean() > 20
    assert curation.thumbnail(converted, 2, camera="tactile", at=1.0, size=(32, 24)).shape == (24, 32, 3)
    with pytest.raises(ValueError, match="camera"):
        curation.thumbnail(converted, 0, camera="depth")
    with pytest.raises(ValueError, match="between 0 and 1"):
        curation.thumbnail(converted, 0, at=1.5)


# ---- editing a dataset ---------------------------------------------------------------------------------


def test_relabel_rewrites_jsonl_and_next_success_in_a_new_version(
    dataset: Path, tmp_path: Path, identity: dict[str, int]
) -> None:
    # keep the published version's files alive under a second name: a write in place would show there
    snapshot = tmp_path / "snapshot"
    for path in dataset.rglob("*"):
        if path.is_file():
            (snapshot / path.relative_to(dataset)).parent.mkdir(parents=True, exist_ok=True)
            os.link(path, snapshot / path.relative_to(dataset))
    before = digests(snapshot)
    video = next((dataset / "videos").rglob("*.mp4"))
    data = next((dataset / "data").rglob("*.parquet"))
    labels = [r["success"] for r in read_index(dataset)]

    summary = curation.relabel(dataset, 1, True)

    assert summary.success is True and summary.index == 1
    assert [r["success"] for r in read_index(dataset)] == [labels[0], True, labels[2]]
    records = assert_consistent(dataset, identity)
    ds = load(dataset)
    success = np.asarray(ds.hf_dataset["next.success"], dtype=bool).reshape(-1)
    last_of_1 = int(ds.meta.episodes["dataset_to_index"][1]) - 1
    assert last_of_1 in np.flatnonzero(success).tolist()
    assert bool(success[last_of_1 - 1]) is False
    assert float(ds.meta.stats["next.success"]["max"][0]) == 1.0
    assert digests(snapshot) == before  # nothing written into the shared files
    # untouched files are shared with the previous version, rewritten ones are new files
    assert video.stat().st_ino == (snapshot / video.relative_to(dataset)).stat().st_ino
    assert data.stat().st_ino != (snapshot / data.relative_to(dataset)).stat().st_ino

    curation.relabel(dataset, 1, None)
    records = assert_consistent(dataset, identity)
    assert records[1]["success"] is None
    assert not np.asarray(load(dataset).hf_dataset["next.success"], dtype=bool).any()
    assert not any(p.name.startswith(".chip.") and p.is_dir() for p in dataset.parent.iterdir())


def test_annotate_notes_tags_and_events(dataset: Path) -> None:
    curation.annotate(dataset, 0, notes="chip slid", tags_add=["slip", "review"], event=(1.2, "slip"))
    summary = curation.annotate(dataset, 0, tags_remove=["review"], event=(0.4, "contact"))
    assert summary.notes == "chip slid" and summary.tags == ["slip"]
    assert summary.events == [(0.4, "contact"), (1.2, "slip")]
    record = read_index(dataset)[0]
    assert record["events"] == [{"t_s": 0.4, "label": "contact"}, {"t_s": 1.2, "label": "slip"}]
    assert curation.list_episodes(dataset)[0] == summary
    with pytest.raises(ValueError, match="after the episode's end"):
        curation.annotate(dataset, 0, event=(60.0, "late"))
    with pytest.raises(ValueError, match="label"):
        curation.annotate(dataset, 0, event=(0.5, " "))
    with pytest.raises(ValueError, match="seconds"):
        curation.annotate(dataset, 0, event=(-1.0, "early"))


def test_delete_to_the_trash_and_restore(dataset: Path, identity: dict[str, int]) -> None:
    sources = [r["source"] for r in read_index(dataset)]
    curation.relabel(dataset, 2, True)  # follows episode 2 through the renumbering

    assert curation.delete(dataset, [0, 1]) == [0, 1]
    records = assert_consistent(dataset, identity)
    assert load(dataset).num_episodes == 1
    assert [(r["source"], r["success"]) for r in records] == [(sources[2], True)]
    trash = curation.trash_of(dataset)
    assert trash == dataset.parent / ".chip.trash"
    trashed = assert_consistent(trash, identity)
    assert [(r["source"], r["deleted_from"]) for r in trashed] == [(sources[0], 0), (sources[1], 1)]
    listed = curation.list_episodes(dataset, include_deleted=True)
    assert [(e.index, e.deleted, e.source) for e in listed] == [
        (0, False, sources[2]),
        (0, True, sources[0]),
        (1, True, sources[1]),
    ]
    assert curation.dataset_stats(dataset)["deleted"] == 2
    with pytest.raises(ValueError, match="cannot delete all"):
        curation.delete(dataset, 0)

    assert curation.restore(dataset, [1]) == [1]  # appended after the dataset's episodes
    records = assert_consistent(dataset, identity)
    assert [r["source"] for r in records] == [sources[2], sources[1]]
    assert "deleted_from" not in records[1]
    assert [r["source"] for r in assert_consistent(trash, identity)] == [sources[0]]
    with pytest.raises(ValueError, match="out of range"):
        curation.restore(dataset, 1)

    assert curation.restore(dataset, 0) == [2]
    records = assert_consistent(dataset, identity)
    assert [r["source"] for r in records] == [sources[2], sources[1], sources[0]]
    assert load(dataset).num_episodes == 3
    assert not trash.exists()
    assert sorted(p.name for p in dataset.parent.iterdir()) == [".chip.lock", "chip"]
    with pytest.raises(ValueError, match="no deleted episodes"):
        curation.restore(dataset, 0)


def test_split_and_merge(converted: Path, tmp_path: Path, identity: dict[str, int]) -> None:
    parts = curation.split(converted, tmp_path / "split", val_fraction=0.34, seed=0)
    assert set(parts) == {"train", "val"}
    train, val = (assert_consistent(parts[name], identity) for name in ("train", "val"))
    assert (len(train), len(val)) == (2, 1)
    sources = {r["source"] for r in read_index(converted)}
    assert {r["source"] for r in train} | {r["source"] for r in val} == sources
    assert load(parts["train"]).num_frames + load(parts["val"]).num_frames == load(converted).num_frames

    merged = curation.merge([parts["train"], parts["val"]], tmp_path / "merged")
    records = assert_consistent(merged, identity)
    assert [r["source"] for r in records] == [r["source"] for r in [*train, *val]]
    assert load(merged).num_frames == load(converted).num_frames

    # by source: every span of a recording on one side (here one span each)
    by_source = curation.split(converted, tmp_path / "by_source", val_fraction=0.5, by="source", seed=3)
    assert len(read_index(by_source["val"])) == 2 and len(read_index(by_source["train"])) == 1

    with pytest.raises(ValueError, match="would duplicate"):
        curation.merge([parts["train"], merged], tmp_path / "twice")
    with pytest.raises(ValueError, match="not an empty folder"):
        curation.merge([parts["train"], parts["val"]], merged)
    other = tmp_path / "other"
    shutil.copytree(parts["val"], other)
    info = json.loads((other / "meta" / "info.json").read_text())
    info["features"]["observation.virtual_force"]["names"] = ["a", "b", "c"]
    (other / "meta" / "info.json").write_text(json.dumps(info))
    with pytest.raises(ValueError, match=r"feature 'observation.virtual_force': names"):
        curation.merge([parts["train"], other], tmp_path / "mismatched")
    assert not (tmp_path / "mismatched").exists()


def test_bad_inputs_name_the_problem_and_change_nothing(
    converted: Path, folder: Path, tmp_path: Path
) -> None:
    before = digests(converted)
    with pytest.raises(ValueError, match=r"episode 3 is out of range: .* episodes 0..2"):
        curation.relabel(converted, 3, True)
    with pytest.raises(ValueError, match="out of range"):
        curation.delete(converted, [0, -1])
    with pytest.raises(ValueError, match="not an episode index"):
        curation.annotate(converted, "0", notes="x")
    with pytest.raises(ValueError, match="at least one"):
        curation.delete(converted, [])
    with pytest.raises(ValueError, match=r"unknown dataset: .* does not exist"):
        curation.list_episodes(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match=r"unknown dataset: .* neither"):
        curation.dataset_stats(tmp_path / "empty")
    with pytest.raises(ValueError, match="val_fraction"):
        curation.split(converted, tmp_path / "split", val_fraction=1.0)
    with pytest.raises(ValueError, match="at least two"):
        curation.merge([converted], tmp_path / "merged")
    with pytest.raises(ValueError, match="outside the input"):
        curation.split(converted, converted / "split")
    with pytest.raises(ValueError, match="not a dataset"):
        curation.split(folder, tmp_path / "split")
    assert digests(converted) == before
    with pytest.raises(ValueError, match="not a path"):
        curation.relabel(folder, "../session/x", True)
    with pytest.raises(ValueError, match="not a path"):
        curation.annotate(folder, str(next(folder.glob("*.mcap"))), notes="x")
    with pytest.raises(ValueError, match="no recording named"):
        curation.delete(folder, "missing")
    with pytest.raises(ValueError, match="out of range"):
        curation.relabel(folder, 3, True)


def test_a_conversion_and_a_curation_exclude_each_other(dataset: Path) -> None:
    # the records as recorded: their notes may carry what the rig noted (a sim camera on a busy host says so),
    # which is not this test's to decide; the test decides only that the refused edits left them as they were
    before = read_index(dataset)
    with DatasetWriter(dataset, features()):
        for edit in (
            lambda: curation.relabel(dataset, 0, True),
            lambda: curation.annotate(dataset, 0, notes="x"),
            lambda: curation.delete(dataset, 0),
        ):
            with pytest.raises(DatasetLockedError, match="another"):
                edit()
    with curation.dataset_lock(dataset), pytest.raises(DatasetLockedError, match="another conversion"):
        DatasetWriter(dataset, features()).open()
    assert read_index(dataset) == before  # no edit went through: labels, notes and episodes as they were


# ---- a folder of recordings ----------------------------------------------------------------------------


def test_recordings_folder_list_relabel_annotate_delete_restore(folder: Path) -> None:
    names = sorted(p.name for p in folder.glob("*.mcap"))
    episodes = curation.list_episodes(folder)
    assert [(e.index, e.file, e.deleted) for e in episodes] == [(i, n, False) for i, n in enumerate(names)]
    for e in episodes:
        sidecar = read_sidecar(folder / str(e.file))
        assert sidecar is not None
        assert e.duration_s == pytest.approx(2.0, abs=0.3) and e.frames == sidecar["counts"]["front"]
        assert (e.task, e.sync_ok) == ("pick_place_chip", sidecar["sync"]["ok"])
    assert curation.dataset_stats(folder)["episodes"] == 3

    assert curation.relabel(folder, names[1].removesuffix(".mcap"), True).success is True
    curation.annotate(folder, 1, notes="good grasp", tags_add=["demo"], event=(1.5, "contact"))
    outcome = read_episode(folder / names[1]).outcome  # what `vtam convert` will carry into the dataset
    assert outcome["success"] is True and outcome["notes"] == "good grasp"
    assert outcome["tags"] == ["demo"] and outcome["events"] == [{"t_s": 1.5, "label": "contact"}]
    assert outcome["stop_reason"] == "completed"  # the rest of the sidecar is kept
    with pytest.raises(ValueError, match="after the episode's end"):
        curation.annotate(folder, 1, event=(9.0, "late"))

    assert curation.delete(folder, [names[0], 2]) == [names[0], names[2]]
    live = {names[1], sidecar_path(Path(names[1])).name}
    assert {
        p.name for p in folder.iterdir() if p.is_file() and p.name != ".lock"
    } == live  # the recording lock stays
    assert (folder / ".trash" / names[0]).is_file() and (
        folder / ".trash" / sidecar_path(Path(names[0]))
    ).is_file()
    listed = curation.list_episodes(folder, include_deleted=True)
    assert [(e.file, e.deleted) for e in listed] == [(names[1], False), (names[0], True), (names[2], True)]
    assert curation.thumbnail(folder, names[0], deleted=True).shape == (120, 160, 3)
    assert curation.restore(folder, [names[0], names[2]]) == [names[0], names[2]]
    assert [e.file for e in curation.list_episodes(folder, include_deleted=True)] == names


def test_a_recording_without_sidecar_is_listed_and_labelled_from_its_mcap(folder: Path) -> None:
    mcap = sorted(folder.glob("*.mcap"))[0]
    expected = curation.episode_summary(folder, mcap.name)
    sidecar_path(mcap).unlink()
    summary = curation.episode_summary(folder, mcap.name)
    assert (summary.task, summary.operator, summary.success) == (
        expected.task,
        expected.operator,
        expected.success,
    )
    assert summary.frames == expected.frames and summary.duration_s == pytest.approx(
        expected.duration_s, abs=0.1
    )
    curation.relabel(folder, mcap.name, True)
    episode = read_episode(mcap)
    assert episode.outcome["success"] is True
    assert episode.info["task"] == "pick_place_chip"  # still from the MCAP's own metadata


@pytest.mark.parametrize(
    "content", [b"", b"\x89MC", b"\x89MCAP0\r\n\x01\x02"], ids=["empty", "4 bytes", "a header"]
)
def test_a_stub_mcap_without_sidecar_is_listed_as_unreadable_and_hides_nothing(
    folder: Path, content: bytes
) -> None:
    """A file cut within its first bytes (a recorder killed as it opened the file) must not break the list."""
    before = [str(e.file) for e in curation.list_episodes(folder)]
    (folder / "zz_stub.mcap").write_bytes(content)
    listed = curation.list_episodes(folder)
    assert [e.file for e in listed] == sorted([*before, "zz_stub.mcap"])
    stub = next(e for e in listed if e.file == "zz_stub.mcap")
    assert (stub.frames, stub.task, stub.success) == (0, "", None)

"""The Curate view's session on real data: sim episodes recorded into a data root, converted by the session's
own background conversion, then browsed, played back and edited; and the app process stays free of torch.

One session and one conversion are shared by the module (the worker's and the conversion's lerobot imports
cost seconds each); tests that edit take copies of the recording set or the dataset."""

from __future__ import annotations

import json
import multiprocessing
import os
import shutil
import signal
import subprocess
import sys
import threading
from collections.abc import Iterator
from typing import Any

import cv2
import numpy as np
import pytest

from collect.recorder.recorder import RecorderSettings
from collect.session import SessionPlan, record_episodes
from dataset import curation
from dataset.convert import ConvertOptions, read_index
from dataset.lerobot_writer import DatasetLockedError
from tests.waiting import wait_for
from web import curate
from web.curate import Curation
from web.curate_worker import WorkerError
from web.paths import DataRoot, PathError

# a generous alignment tolerance: on a busy test machine the sim rig drops frames, and a gap must not drop
# the episode these tests go on to curate
FAST = ConvertOptions(workers=1, on_gap="drop-span", min_span_s=0.5, tolerance_ms=250.0)
FINISHED = ("done", "failed", "cancelled")


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> DataRoot:
    """A data root with one recording set, `sim`: three 2 s episodes from the sim rig."""
    data = DataRoot(tmp_path_factory.mktemp("curate") / "DATA").ensure()
    record_episodes(
        SessionPlan(out=data.resolve("recordings", "sim"), episodes=3, seconds=2.0, seed=11),
        settings=RecorderSettings(min_free_bytes=1 << 26),
        log=lambda _: None,
    )
    return data


@pytest.fixture(scope="module")
def names(data: DataRoot) -> list[str]:
    return sorted(p.name for p in data.resolve("recordings", "sim").glob("*.mcap"))


@pytest.fixture(scope="module")
def session(data: DataRoot) -> Iterator[Curation]:
    with Curation(data) as session:
        yield session


def decode(jpeg: bytes) -> np.ndarray:
    image = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    assert jpeg[:2] == b"\xff\xd8" and image is not None  # a JPEG that decodes
    return np.asarray(image, dtype=float)


def wait(session: Curation, job: str, timeout_s: float = 240.0) -> list[dict[str, Any]]:
    """Every state the job was seen in, polled like a progress bar would, up to its end."""
    seen = [session.conversion(job)]

    def finished() -> bool:
        seen.append(session.conversion(job))
        return seen[-1]["state"] in FINISHED

    if seen[0]["state"] not in FINISHED:
        wait_for(finished, timeout_s, what=f"conversion {job} to finish")
    return seen


@pytest.fixture(scope="module")
def converted(session: Curation, names: list[str]) -> dict[str, Any]:
    """Two of the three recordings converted into the dataset `chip`, with what was seen on the way: the
    progress, and what a second conversion and an edit attempted during it got."""
    before = session.sources()
    job = session.start_conversion("sim", [names[0], 2], "chip", options=FAST)
    # as the app does at start: the worker imports lerobot while the conversion runs
    warm = threading.Thread(target=session.warm_up)
    warm.start()
    seen = [session.conversion(job)]
    with pytest.raises(DatasetLockedError) as second:
        session.start_conversion("sim", [names[1]], "chip", options=FAST)
    with pytest.raises(DatasetLockedError) as edit:
        session.delete("recordings", "sim", [names[0]])
    seen += wait(session, job)
    warm.join()
    assert seen[-1]["state"] == "done" and len(seen[-1]["episodes"]) == 2, seen[-1]
    return {"job": job, "seen": seen, "before": before, "second": str(second.value), "edit": str(edit.value)}


# ---- recordings ----------------------------------------------------------------------------------------


def test_sources_and_recordings_with_filters(session: Curation, names: list[str]) -> None:
    assert {"kind": "recordings", "name": "sim", "episodes": 3, "deleted": 0} in session.sources()
    rows = session.episodes("recordings", "sim")
    assert [(r["ref"], r["index"], r["file"], r["deleted"]) for r in rows] == [
        (n, i, n, False) for i, n in enumerate(names)
    ]
    for row in rows:
        assert row["task"] == "pick_place_chip" and row["instruction"].startswith("pick up")
        assert 1.5 < row["duration_s"] < 5.0 and row["frames"] > 0  # 2 s, or longer on a busy machine
        assert row["sync"] in ("ok", "bad") and (row["sync"] == "bad") == bool(row["problems"])
        assert row["label"] == {True: "success", False: "failure", None: "unlabelled"}[row["success"]]
    json.dumps(rows)  # plain data

    operator = rows[0]["operator"]
    assert len(session.episodes("recordings", "sim", task="pick_place_chip", operator=operator)) == 3
    assert session.episodes("recordings", "sim", task="other") == []
    assert session.episodes("recordings", "sim", operator="nobody") == []
    for label in ("success", "failure", "unlabelled"):
        expected = [r["ref"] for r in rows if r["label"] == label]
        assert [r["ref"] for r in session.episodes("recordings", "sim", success=label)] == expected
    assert [r["ref"] for r in session.episodes("recordings", "sim", text=names[1][-12:].upper())] == [
        names[1]
    ]
    assert len(session.episodes("recordings", "sim", text="CHIP")) == 3  # task and file names
    assert session.episode("recordings", "sim", 1) == rows[1]  # a position means the file there
    stats = session.stats("recordings", "sim")
    assert stats["episodes"] == 3 and stats["tasks"]["pick_place_chip"]["episodes"] == 3
    assert stats["duration_s"] == pytest.approx(sum(r["duration_s"] for r in rows))


def test_recording_thumbnails_and_frames(session: Curation, names: list[str]) -> None:
    jpeg = session.thumbnail("recordings", "sim", names[0])
    image = decode(jpeg)
    assert image.shape == (120, 160, 3) and image.std() > 5
    assert session.thumbnail("recordings", "sim", names[0]) is jpeg  # from the cache
    tactile = decode(session.thumbnail("recordings", "sim", 0, camera="tactile", width=100))
    assert tactile.shape == (75, 100, 3)  # the tactile camera's 4:3 too
    frame = session.frame("recordings", "sim", names[0], t_s=1.0)
    assert frame.shape == (480, 640, 3) and frame.dtype == np.uint8
    assert session.frame("recordings", "sim", names[0], t_s=1.0, camera="wrist", width=320).shape == (
        240,
        320,
        3,
    )
    # past the end: the last frame, not an error (a scrubber may overshoot)
    assert session.frame("recordings", "sim", names[0], t_s=99.0).shape == (480, 640, 3)


def test_recording_relabel_annotate_delete_restore(
    session: Curation, data: DataRoot, names: list[str]
) -> None:
    shutil.copytree(data.resolve("recordings", "sim"), data.resolve("recordings", "sim-edit"))
    old = session.thumbnail("recordings", "sim-edit", names[1])

    row = session.relabel("recordings", "sim-edit", names[1], True)
    assert (row["ref"], row["success"], row["label"]) == (names[1], True, "success")
    assert [r["ref"] for r in session.episodes("recordings", "sim-edit", success="success")] == [names[1]]
    session.relabel("recordings", "sim-edit", names[1], None)
    assert session.episode("recordings", "sim-edit", names[1])["label"] == "unlabelled"

    session.annotate("recordings", "sim-edit", names[1], notes="chip slid", tags_add=["slip", "review"])
    row = session.annotate("recordings", "sim-edit", names[1], tags_remove=["review"], event=(1.0, "contact"))
    assert (row["notes"], row["tags"], row["events"]) == ("chip slid", ["slip"], [(1.0, "contact")])
    assert [r["ref"] for r in session.episodes("recordings", "sim-edit", text="slip")] == [names[1]]
    with pytest.raises(ValueError, match="after the episode's end"):
        session.annotate("recordings", "sim-edit", names[1], event=(60.0, "late"))

    assert session.delete("recordings", "sim-edit", [names[0], names[1]]) == [names[0], names[1]]
    assert [r["ref"] for r in session.episodes("recordings", "sim-edit")] == [names[2]]
    listed = session.episodes("recordings", "sim-edit", include_deleted=True)
    assert [(r["ref"], r["deleted"]) for r in listed] == [
        (names[2], False),
        (names[0], True),
        (names[1], True),
    ]
    assert {"kind": "recordings", "name": "sim-edit", "episodes": 1, "deleted": 2} in session.sources()
    assert session.thumbnail("recordings", "sim-edit", names[1], deleted=True) == old  # same pixels
    with pytest.raises(ValueError, match="no recording named"):
        session.relabel("recordings", "sim-edit", names[0], True)  # it is in the trash

    assert session.restore("recordings", "sim-edit", [names[1], names[0]]) == [names[1], names[0]]
    rows = session.episodes("recordings", "sim-edit", include_deleted=True)
    assert [(r["ref"], r["deleted"]) for r in rows] == [(n, False) for n in names]
    assert (rows[1]["notes"], rows[1]["tags"]) == ("chip slid", ["slip"])  # annotations travel with the file


# ---- converting ----------------------------------------------------------------------------------------


def test_conversion_of_two_selected_recordings(
    session: Curation, converted: dict[str, Any], names: list[str]
) -> None:
    seen = converted["seen"]
    final = seen[-1]
    assert final["state"] == "done", final
    assert final["files"] == [names[0], names[2]] and final["dataset"] == "chip"
    done = [s["done"] for s in seen]
    assert done == sorted(done) and done[0] == 0 and done[-1] == 2
    assert {s["total"] for s in seen} == {2}
    assert seen[0]["state"] in ("starting", "running")
    outcomes = final["episodes"]
    assert [(e["file"], e["status"]) for e in outcomes] == [(names[0], "converted"), (names[2], "converted")]
    # a recording with a gap (a busy machine drops frames) becomes one dataset episode per span
    spans = [(e["file"], i) for e in outcomes for i in e["dataset_episodes"]]
    count = len(spans)
    assert [i for _, i in spans] == list(range(count))
    assert f"{count} episode(s) converted" in final["summary"] and final["error"] is None
    assert session.conversions()[-1]["id"] == converted["job"]

    # the new dataset appears, with what its recordings said about themselves
    assert not any(s["kind"] == "datasets" for s in converted["before"])
    assert {"kind": "datasets", "name": "chip", "episodes": count, "deleted": 0} in session.sources()
    rows = session.episodes("datasets", "chip")
    recordings = {r["file"]: r for r in session.episodes("recordings", "sim")}
    assert [(r["file"], r["ref"]) for r in rows] == spans
    for row in rows:
        source = recordings[row["file"]]
        assert (row["task"], row["operator"]) == (source["task"], source["operator"])
        assert row["success"] in (source["success"], None)  # None: a span cut off before the end
    for file in (names[0], names[2]):
        duration = sum(r["duration_s"] for r in rows if r["file"] == file)
        assert 0.5 < duration < recordings[file]["duration_s"] + 0.2
    stats = session.stats("datasets", "chip")
    assert stats["episodes"] == count and stats["tasks"]["pick_place_chip"]["episodes"] == count
    assert stats["duration_s"] == pytest.approx(sum(r["duration_s"] for r in rows))
    labelled = [r["success"] for r in rows if r["success"] is not None]
    assert stats["success_rate"] == (sum(labelled) / len(labelled) if labelled else None)


def test_a_second_conversion_into_the_same_dataset_is_refused(
    session: Curation, data: DataRoot, converted: dict[str, Any], names: list[str]
) -> None:
    assert "already being converted" in converted["second"] and converted["job"] in converted["second"]
    assert "being converted" in converted["edit"]  # a recording the conversion reads is not moved away
    root = data.resolve("datasets", "chip")
    # consistent: the index and lerobot's episodes agree (list_episodes checks), the video decodes
    assert len(read_index(root)) == len(curation.list_episodes(root)) >= 2
    assert session.thumbnail("datasets", "chip", 1, width=32)[:2] == b"\xff\xd8"
    # no staging or old copy of this dataset left (the module's other datasets lie beside it)
    assert not [p.name for p in root.parent.iterdir() if p.name.startswith((".chip.staging-", ".chip.old-"))]
    assert (root.parent / ".chip.lock").is_file()

    # another process holds the lock: refused at once, before any process starts
    with curation.dataset_lock(root), pytest.raises(DatasetLockedError, match="another process"):
        session.start_conversion("sim", [names[1]], "chip", options=FAST)


def test_a_lock_taken_during_the_conversion_fails_the_job_clearly(
    session: Curation,
    data: DataRoot,
    converted: dict[str, Any],
    names: list[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    root = data.resolve("datasets", "chip")
    before = session.episodes("datasets", "chip")
    monkeypatch.setattr(
        curate, "_check_unlocked", lambda root: None
    )  # as if the lock came just after the check
    with curation.dataset_lock(root):
        job = session.start_conversion("sim", [names[1]], "chip", options=FAST)
        final = session.wait_conversion(job, timeout_s=240)
    assert final["state"] == "failed" and final["error_type"] == "DatasetLockedError"
    assert "another" in final["error"] and str(root) in final["error"]
    assert session.episodes("datasets", "chip") == before  # unchanged


def test_cancel_a_conversion(data: DataRoot, names: list[str]) -> None:
    # the conversion is held after its first recording until the gate opens: the cancel lands midway on any
    # machine, however fast or loaded (it used to race the conversion, which sometimes finished first)
    gate = multiprocessing.get_context("spawn").Event()
    with Curation(data, conversion_gate=gate) as session:
        try:
            job = session.start_conversion("sim", names, "cancelled", options=FAST)
            wait_for(lambda: session.conversion(job)["done"] == 1, 240.0)
            held = session.conversion(job)
            assert (held["state"], held["done"], held["total"]) == ("running", 1, 3), held
            assert session.cancel_conversion(job)
            final = session.wait_conversion(
                job, timeout_s=120
            )  # the gate stays shut: only the cancel ends it
        finally:
            gate.set()  # a cancel that failed must not leave the conversion waiting for ever
        assert final["state"] == "cancelled", final
        assert final["error"].startswith("cancelled: the dataset at"), final  # convert rolled back
        assert not data.resolve("datasets", "cancelled").exists()
        assert not session.cancel_conversion(job)  # already over
        assert not any(s["name"] == "cancelled" for s in session.sources())


# ---- a dataset ---------------------------------------------------------------------------------------


def test_dataset_thumbnails_and_frames(
    session: Curation, converted: dict[str, Any], names: list[str]
) -> None:
    jpeg = session.thumbnail("datasets", "chip", 0, width=200)
    image = decode(jpeg)
    assert image.shape == (150, 200, 3) and image.std() > 5
    assert session.thumbnail("datasets", "chip", 0, width=200) is jpeg
    duration = session.episode("datasets", "chip", 0)["duration_s"]
    frame = session.frame("datasets", "chip", 0, t_s=duration / 2)
    assert frame.shape == (480, 640, 3) and frame.dtype == np.uint8
    # the same moment of the same camera as the recording it came from: only compression and alignment apart
    raw = session.frame("recordings", "sim", names[0], t_s=duration / 2)
    assert np.abs(frame.astype(float) - raw).mean() < 12
    wrist = session.frame("datasets", "chip", 0, t_s=duration / 2, camera="wrist")
    assert np.abs(frame.astype(float) - wrist).mean() > 20


def test_dataset_relabel_annotate_delete_restore(
    session: Curation, data: DataRoot, converted: dict[str, Any]
) -> None:
    shutil.copytree(data.resolve("datasets", "chip"), data.resolve("datasets", "chip-edit"))
    before = session.episodes("datasets", "chip-edit")
    count, files = len(before), [r["file"] for r in before]
    succeeded = session.stats("datasets", "chip-edit")["succeeded"]

    row = session.relabel("datasets", "chip-edit", 1, True)
    assert (row["ref"], row["label"]) == (1, "success")
    assert 1 in [r["ref"] for r in session.episodes("datasets", "chip-edit", success="success")]
    assert session.stats("datasets", "chip-edit")["succeeded"] == succeeded + (
        before[1]["success"] is not True
    )
    with pytest.raises(
        ValueError, match=r"episode 9 is out of range"
    ):  # the worker's message, as raised there
        session.relabel("datasets", "chip-edit", 9, True)

    row = session.annotate(
        "datasets", "chip-edit", 0, notes="regrasp", tags_add=["review"], event=(0.5, "contact")
    )
    assert (row["notes"], row["tags"], row["events"]) == ("regrasp", ["review"], [(0.5, "contact")])
    assert [r["ref"] for r in session.episodes("datasets", "chip-edit", text="REVIEW")] == [0]

    cached = session.thumbnail("datasets", "chip-edit", 0)
    assert session.thumbnail("datasets", "chip-edit", 0) is cached
    assert session.delete("datasets", "chip-edit", [0]) == [0]
    rows = session.episodes("datasets", "chip-edit", include_deleted=True)
    assert [(r["ref"], r["file"], r["deleted"]) for r in rows] == [
        *((i, f, False) for i, f in enumerate(files[1:])),
        (0, files[0], True),
    ]
    assert session.stats("datasets", "chip-edit")["episodes"] == count - 1
    assert {"kind": "datasets", "name": "chip-edit", "episodes": count - 1, "deleted": 1} in session.sources()
    # the cache follows the dataset's new version: episode 0 is now the former episode 1
    assert session.thumbnail("datasets", "chip-edit", 0) is not cached
    assert decode(session.thumbnail("datasets", "chip-edit", 0, deleted=True)).shape == (120, 160, 3)

    assert session.restore("datasets", "chip-edit", [0]) == [count - 1]  # appended at the end
    rows = session.episodes("datasets", "chip-edit", include_deleted=True)
    assert [(r["file"], r["deleted"]) for r in rows] == [(f, False) for f in [*files[1:], files[0]]]
    assert (rows[0]["label"], rows[-1]["notes"], rows[-1]["tags"]) == ("success", "regrasp", ["review"])


# ---- refusals and robustness ---------------------------------------------------------------------------


def test_bad_names_are_refused_before_touching_the_disk(
    session: Curation, data: DataRoot, converted: dict[str, Any], names: list[str]
) -> None:
    before = sorted(str(p) for p in data.root.rglob("*"))
    for bad in ("..", "../sim", "/etc", "sim/../sim", ".hidden", "", "a/b"):
        with pytest.raises(PathError):
            session.episodes("recordings", bad)
        with pytest.raises(PathError):
            session.start_conversion("sim", [names[0]], bad)
    with pytest.raises(PathError, match="unknown kind"):
        session.episodes("runs", "sim")  # type: ignore[arg-type]
    for ref in ("../sim/" + names[0], "/etc/passwd", "..", ".trash"):
        with pytest.raises(PathError, match="not a path"):
            session.relabel("recordings", "sim", ref, True)
    with pytest.raises(ValueError, match="no recording named"):
        session.delete("recordings", "sim", ["missing.mcap"])
    with pytest.raises(ValueError, match="by their index"):
        session.relabel("datasets", "chip", "0", True)
    with pytest.raises(ValueError, match="by their index"):
        session.thumbnail("datasets", "chip", -1)
    with pytest.raises(ValueError, match="no dataset named"):
        session.stats("datasets", "nothing")
    with pytest.raises(ValueError, match="no recording set named"):
        session.episodes("recordings", "nothing")
    with pytest.raises(ValueError, match="camera"):
        session.thumbnail("recordings", "sim", 0, camera="depth")
    with pytest.raises(ValueError, match="width"):
        session.thumbnail("recordings", "sim", 0, width=0)
    with pytest.raises(ValueError, match="success must be"):
        session.episodes("recordings", "sim", success="yes")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="at least one"):
        session.start_conversion("sim", [], "new")
    with pytest.raises(ValueError, match="no conversion"):
        session.conversion("convert-999")
    assert sorted(str(p) for p in data.root.rglob("*")) == before


def test_the_worker_is_restarted_after_it_dies(session: Curation, converted: dict[str, Any]) -> None:
    worker = session._worker
    first = worker.call("pid")
    os.kill(first, signal.SIGKILL)
    assert worker.call("pid") != first  # a fresh worker, whether or not the death was noticed before
    second = worker.call("pid")
    os.kill(second, signal.SIGKILL)
    wait_for(lambda: worker.pid is None, 60.0)  # the kill has landed
    assert worker.call("pid") not in (first, second)
    with pytest.raises(WorkerError, match="KeyError"):
        worker.call("no-such-task")


def test_the_app_side_stays_free_of_torch(
    data: DataRoot, converted: dict[str, Any], names: list[str]
) -> None:
    # it annotates a copy: the module's other tests (in any order) read `chip` as converted
    shutil.copytree(data.resolve("datasets", "chip"), data.resolve("datasets", "chip-imports"))
    code = f"""
import sys
from web.curate import Curation
from web.paths import DataRoot

session = Curation(DataRoot({str(data.root)!r}))
session.sources()
session.episodes("recordings", "sim", text="chip")
session.thumbnail("recordings", "sim", {names[0]!r})
session.frame("recordings", "sim", 0, t_s=0.5)
session.stats("recordings", "sim")
session.episodes("datasets", "chip", include_deleted=True)
session.stats("datasets", "chip")
session.annotate("datasets", "chip-imports", 0, tags_add=["seen"])
heavy = sorted({{"torch", "lerobot", "torchvision", "torchcodec"}} & set(sys.modules))
session.close()
sys.exit(f"imported {{heavy}}" if heavy else 0)
"""
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False)
    assert result.returncode == 0, result.stderr[-2000:]

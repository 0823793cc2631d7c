"""`vtam view`: an episode recorded on the sim rig, and the dataset converted from it, exported to Rerun and
read back with rerun's own chunk reader (`rerun.chunk.RrdReader`)."""

from __future__ import annotations

import contextlib
import json
import re
import socket
import subprocess
import sys
import time
import urllib.request
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import rerun as rr
from rerun.chunk import RrdReader

from collect.recorder.recorder import RecorderSettings
from collect.session import SessionPlan, record_episodes
from dataset.convert import ConvertOptions, convert
from dataset.episode import Episode, EpisodeError, read_episode
from dataset.lerobot_writer import ACTION_NAMES, FORCE_NAMES, JOINT_NAMES, STATE_NAMES, TCP_NAMES
from dataset.view import (
    CAMERAS,
    CAPTURE_TIMELINE,
    FORCE_ENTITY,
    FRAME_TIMELINE,
    SHEAR_ENTITY,
    TIMESTAMP_TIMELINE,
    export_dataset,
    export_mcap,
    image_entity,
    raw_images,
    view,
)


@dataclass
class Entity:
    rows: int = 0  # temporal rows, summed over the entity's chunks
    timelines: set[str] = field(default_factory=set)
    components: set[str] = field(default_factory=set)
    names: list[str] | None = None  # the static SeriesLines names of a plotted entity


def read_rrd(path: Path) -> dict[str, Entity]:
    """What a viewer would find in the recording: per entity path, its rows, timelines and series names."""
    entities: dict[str, Entity] = defaultdict(Entity)
    for chunk in RrdReader(path).stream().to_chunks():
        entity = entities[chunk.entity_path.removeprefix("/")]  # rerun roots every path at "/"
        batch = chunk.to_record_batch()
        entity.components |= {n for n in batch.schema.names if ":" in n}
        if chunk.is_static:
            if "SeriesLines:names" in batch.schema.names:
                entity.names = batch.column("SeriesLines:names").to_pylist()[0]
        else:
            entity.rows += chunk.num_rows
            entity.timelines |= set(chunk.timeline_names)
    return dict(entities)


def columns(path: Path, entity: str, component: str, timeline: str) -> tuple[np.ndarray, list[Any]]:
    """(times (N,), values) of one component of `entity`, sorted by `timeline` (ns for time, else the index)."""
    times: list[int] = []
    values: list[Any] = []
    for chunk in RrdReader(path).stream().filter(content=f"/{entity}").to_chunks():
        batch = chunk.to_record_batch()
        if chunk.is_static or component not in batch.schema.names:
            continue
        times += batch.column(timeline).cast(pa.int64()).to_pylist()
        values += batch.column(component).to_pylist()
    order = np.argsort(times, kind="stable")
    return np.asarray(times, np.int64)[order], [values[i] for i in order]


def blueprint_views(path: Path) -> list[dict[str, Any]]:
    """The views of the recording's blueprint: kind, name, origin and contents queries."""
    reader = RrdReader(path)
    (store,) = reader.blueprints()
    views: dict[str, dict[str, Any]] = defaultdict(dict)
    timeline = None
    for chunk in reader.stream(store=store).to_chunks():
        batch = chunk.to_record_batch()
        # each cell is a component batch (a list); single values are unwrapped
        row = {n: batch.column(n).to_pylist()[0] for n in batch.schema.names if ":" in n}
        row = {
            n: v[0] if isinstance(v, list) and len(v) == 1 and n != "ViewContents:query" else v
            for n, v in row.items()
        }
        if chunk.entity_path.startswith("/view/"):
            key = chunk.entity_path.split("/")[2]
            if "ViewBlueprint:class_identifier" in row:
                views[key].update(
                    kind=row["ViewBlueprint:class_identifier"],
                    name=row.get("ViewBlueprint:display_name"),
                    origin=row.get("ViewBlueprint:space_origin"),
                )
            if "ViewContents:query" in row:
                views[key]["contents"] = row["ViewContents:query"]
        elif "TimePanelBlueprint:timeline" in row:
            timeline = row["TimePanelBlueprint:timeline"]
    return [dict(v, timeline=timeline) for v in views.values()]


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Episode]:
    root = tmp_path_factory.mktemp("recordings")
    (result,) = record_episodes(
        SessionPlan(out=root, episodes=1, seconds=2.5), settings=RecorderSettings(min_free_bytes=1 << 26)
    )
    return result.path, read_episode(result.path)


@pytest.fixture(scope="module")
def dataset(recorded: tuple[Path, Episode], tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("datasets") / "chip"
    report = convert([recorded[0]], root, ConvertOptions(workers=1, on_gap="drop-span", min_span_s=0.5))
    assert len(report.converted) == 1, report.summary()
    return root


@pytest.fixture(scope="module")
def mcap_rrd(recorded: tuple[Path, Episode], tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("rrd")
    out = export_mcap(recorded[0], folder / "episode.rrd")
    assert out == folder / "episode.rrd"
    return out


@pytest.fixture(scope="module")
def dataset_rrd(dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Through `view`, given a folder: the default name goes inside it."""
    folder = tmp_path_factory.mktemp("rrd")
    messages: list[str] = []
    out = view(dataset, episode=0, out=folder, log=messages.append)
    assert out == folder / "chip_episode_0.rrd"
    assert f"open it with `rerun {out}`" in messages[0]
    assert sorted(p.name for p in folder.iterdir()) == [out.name]  # no partial file left behind
    return out


def episode_rows(root: Path, index: int = 0) -> pa.Table:
    return pq.read_table(root / "data/chunk-000/file-000.parquet", filters=[("episode_index", "=", index)])


def test_mcap_export_logs_every_frame_and_sample_on_one_capture_timeline(
    recorded: tuple[Path, Episode], mcap_rrd: Path
) -> None:
    _, episode = recorded
    entities = read_rrd(mcap_rrd)
    counts = {name: len(stream.capture_ns) for name, stream in episode.streams.items()}
    for camera in CAMERAS:
        image = entities[image_entity(camera)]
        assert image.rows == counts[camera], camera
        assert {"EncodedImage:blob", "EncodedImage:media_type"} <= image.components
    assert entities[SHEAR_ENTITY].rows == counts["tactile"]
    assert "Arrows2D:vectors" in entities[SHEAR_ENTITY].components
    expected = {
        FORCE_ENTITY: (counts["tactile"], FORCE_NAMES),
        "arm/joints": (counts["arm"], JOINT_NAMES),
        "arm/tcp": (counts["arm"], TCP_NAMES),
        "gripper": (counts["gripper"], ["gripper", "gripper target"]),
        "teleop/joints": (counts["teleop"], [f"cmd {n}" for n in JOINT_NAMES]),
        "teleop/tcp": (counts["teleop"], [f"cmd {n}" for n in TCP_NAMES]),
        "teleop/gripper": (counts["teleop"], ["cmd gripper"]),
    }
    for path, (rows, names) in expected.items():
        assert entities[path].rows == rows, path
        assert entities[path].names == names, path
        assert "Scalars:scalars" in entities[path].components
    # one timeline, the capture time: not the wall clock of the export
    assert {t for e in entities.values() for t in e.timelines} == {CAPTURE_TIMELINE}
    for camera in CAMERAS:
        times, _ = columns(mcap_rrd, image_entity(camera), "EncodedImage:media_type", CAPTURE_TIMELINE)
        np.testing.assert_array_equal(times, episode.streams[camera].capture_ns)
    times, joints = columns(mcap_rrd, "arm/joints", "Scalars:scalars", CAPTURE_TIMELINE)
    np.testing.assert_array_equal(times, episode.streams["arm"].capture_ns)
    np.testing.assert_allclose(np.array(joints), episode.arm["joints"])
    assert rr.get_global_data_recording() is None  # the export used a stream of its own


def test_mcap_images_are_the_recorded_jpeg_bytes(recorded: tuple[Path, Episode], mcap_rrd: Path) -> None:
    path, episode = recorded
    first = int(np.argmin(episode.streams["front"].capture_ns))
    _, blobs = columns(mcap_rrd, image_entity("front"), "EncodedImage:blob", CAPTURE_TIMELINE)
    _, media = columns(mcap_rrd, image_entity("front"), "EncodedImage:media_type", CAPTURE_TIMELINE)
    raw = [data for _, data, _ in raw_images(path, "/front/image")]
    assert bytes(blobs[0][0]) == raw[first]
    assert bytes(blobs[0][0])[:2] == b"\xff\xd8"  # a JPEG, not raw pixels
    assert set(m[0] for m in media) == {"image/jpeg"}


def test_mcap_virtual_force_is_the_one_the_dataset_stores(
    recorded: tuple[Path, Episode], dataset: Path, mcap_rrd: Path
) -> None:
    times, values = columns(mcap_rrd, FORCE_ENTITY, "Scalars:scalars", CAPTURE_TIMELINE)
    per_frame = dict(zip(times.tolist(), np.array(values), strict=True))
    rows = episode_rows(dataset)
    tactile_ns = np.array(rows.column("capture_ns").to_pylist())[:, 2]  # the tactile frame each tick took
    stored = np.array(rows.column("observation.virtual_force").to_pylist())
    mapped = np.array([per_frame[int(t)] for t in tactile_ns])
    np.testing.assert_allclose(mapped, stored, rtol=1e-5, atol=1e-6)
    assert np.ptp(stored[:, 2]) > 0  # not trivially zero


def test_dataset_export_logs_the_features_by_name_on_the_dataset_timelines(
    dataset: Path, dataset_rrd: Path
) -> None:
    rows = episode_rows(dataset)
    length = rows.num_rows
    entities = read_rrd(dataset_rrd)
    for camera in CAMERAS:
        assert entities[image_entity(camera)].rows == length, camera
        assert "EncodedImage:blob" in entities[image_entity(camera)].components
    assert entities[SHEAR_ENTITY].rows == length
    for path, names in {
        "state": STATE_NAMES,
        "action": ACTION_NAMES["joint"],
        FORCE_ENTITY: FORCE_NAMES,
    }.items():
        assert entities[path].rows == length, path
        assert entities[path].names == names, path
    timelines = {CAPTURE_TIMELINE, TIMESTAMP_TIMELINE, FRAME_TIMELINE}
    for path, entity in entities.items():
        if entity.rows:
            assert entity.timelines == timelines, path
    frames, state = columns(dataset_rrd, "state", "Scalars:scalars", FRAME_TIMELINE)
    np.testing.assert_array_equal(frames, np.arange(length))
    np.testing.assert_allclose(
        np.array(state), np.array(rows.column("observation.state").to_pylist()), rtol=1e-6
    )
    ticks, _ = columns(dataset_rrd, image_entity("tactile"), "EncodedImage:media_type", CAPTURE_TIMELINE)
    np.testing.assert_array_equal(ticks, np.array(rows.column("capture_ns").to_pylist())[:, 3])


def _decode(blob: Any) -> np.ndarray:
    image = cv2.imdecode(np.frombuffer(bytes(blob), np.uint8), cv2.IMREAD_COLOR)
    assert image is not None, "not a decodable JPEG"
    return image.astype(np.float64)


def assert_the_frames_are_the_recorded_ones(rrd: Path, rows: pa.Table, mcap: Path) -> None:
    """The wrist camera moves with the arm, so a frame off by one tick differs clearly (MAE ~7 vs ~2.5)."""
    recorded = {t: data for t, data, _ in raw_images(mcap, "/wrist/image")}
    capture = np.array(rows.column("capture_ns").to_pylist())[:, 1]  # the wrist frame each tick took
    _, blobs = columns(rrd, image_entity("wrist"), "EncodedImage:blob", FRAME_TIMELINE)
    assert len(blobs) == rows.num_rows
    row = len(blobs) // 2
    exported = _decode(blobs[row][0])
    error = [
        float(np.abs(exported - _decode(recorded[int(capture[k])])).mean()) for k in (row - 1, row, row + 1)
    ]
    assert error[1] < min(error[0], error[2]) and error[1] < 5.0, error


def test_dataset_frames_are_decoded_at_their_rows(
    recorded: tuple[Path, Episode], dataset: Path, dataset_rrd: Path, tmp_path: Path
) -> None:
    assert_the_frames_are_the_recorded_ones(dataset_rrd, episode_rows(dataset), recorded[0])
    total = json.loads((dataset / "meta" / "info.json").read_text())["total_episodes"]
    if total > 1:  # drop-span cut the recording: the last episode starts part-way into the video files
        last = export_dataset(dataset, total - 1, tmp_path / "last.rrd")
        assert_the_frames_are_the_recorded_ones(last, episode_rows(dataset, total - 1), recorded[0])


def test_blueprints_put_the_images_in_a_row_and_the_plots_below(mcap_rrd: Path, dataset_rrd: Path) -> None:
    for path, timeline, plotted in [
        (mcap_rrd, CAPTURE_TIMELINE, {"/arm/joints", "/arm/tcp", "/gripper", "/force"}),
        (dataset_rrd, TIMESTAMP_TIMELINE, {"/state", "/action", "/force"}),
    ]:
        views = blueprint_views(path)
        assert {v["origin"] for v in views if v["kind"] == "2D"} == {image_entity(c) for c in CAMERAS}
        queries = {q.removeprefix("+ ") for v in views if v["kind"] == "TimeSeries" for q in v["contents"]}
        assert plotted <= queries, path
        assert {v["timeline"] for v in views} == {timeline}


def test_view_writes_to_the_current_directory_by_default(
    recorded: tuple[Path, Episode], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    messages: list[str] = []
    path = view(recorded[0], log=messages.append)
    assert path == tmp_path / f"{recorded[0].stem}.rrd"
    assert read_rrd(path)[FORCE_ENTITY].rows == len(recorded[1].streams["tactile"].capture_ns)
    assert f"rerun {path}" in messages[0]
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]


def test_bad_input_is_named(recorded: tuple[Path, Episode], dataset: Path, tmp_path: Path) -> None:
    out = tmp_path / "out.rrd"
    with pytest.raises(EpisodeError, match="no such episode file or dataset folder"):
        view(tmp_path / "missing.mcap", out=out)
    not_mcap = tmp_path / "notes.mcap"
    not_mcap.write_text("hello")
    with pytest.raises(EpisodeError, match=r"notes\.mcap: not an MCAP file"):
        view(not_mcap, out=out)
    with pytest.raises(ValueError, match="not a LeRobot dataset"):
        view(tmp_path, episode=0, out=out)
    # drop-span may have cut the recording into more than one dataset episode
    total = json.loads((dataset / "meta" / "info.json").read_text())["total_episodes"]
    episodes = f"{total} episode(s)"
    with pytest.raises(
        ValueError, match=re.escape(f"dataset of {episodes}: choose one with --episode (0..{total - 1})")
    ):
        view(dataset, out=out)
    with pytest.raises(
        ValueError, match=re.escape(f"no episode {total}; the dataset has {episodes} (0..{total - 1})")
    ):
        view(dataset, episode=total, out=out)
    with pytest.raises(ValueError, match="no episode -1"):
        export_dataset(dataset, -1, out)
    with pytest.raises(ValueError, match="--episode selects an episode of a dataset"):
        view(recorded[0], episode=0, out=out)
    with pytest.raises(ValueError, match=r"must end in \.rrd"):
        view(recorded[0], out=tmp_path / "out.txt")
    with pytest.raises(ValueError, match="unknown virtual-force method 'magic'"):
        export_mcap(recorded[0], out, force_method="magic")
    (tmp_path / "meta").mkdir()
    (tmp_path / "meta" / "info.json").write_text(json.dumps({"total_episodes": 1}))
    with pytest.raises(ValueError, match="has no features"):
        export_dataset(tmp_path, 0, out)
    assert not out.exists() and not list(tmp_path.glob(".*.partial"))


def test_a_truncated_episode_is_refused_and_left_as_it_was(
    recorded: tuple[Path, Episode], tmp_path: Path
) -> None:
    truncated = tmp_path / "cut.mcap"
    data = recorded[0].read_bytes()
    truncated.write_bytes(data[: len(data) // 2])
    out = tmp_path / "cut.rrd"
    with pytest.raises(EpisodeError, match=r"incomplete.*vtam record --recover"):
        export_mcap(truncated, out)
    assert truncated.read_bytes() == data[: len(data) // 2]  # viewing never repairs in place
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cut.mcap"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _listening_addresses(port: int) -> set[str]:
    """Local addresses (hex, as /proc/net/tcp writes them) with a listening socket on `port`."""
    found = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        with contextlib.suppress(OSError), open(table) as f:
            for line in f.readlines()[1:]:
                local, state = line.split()[1], line.split()[3]
                address, hex_port = local.split(":")
                if state == "0A" and int(hex_port, 16) == port:  # 0A: LISTEN
                    found.add(address)
    return found


SERVE = """
import sys
from pathlib import Path
from dataset.view import view
view(Path(sys.argv[1]), out=Path(sys.argv[2]), serve=True, port=int(sys.argv[3]), web_port=int(sys.argv[4]))
"""


@pytest.mark.skipif(
    not Path("/proc/net/tcp").exists(), reason="reads the listening sockets from Linux's /proc"
)
def test_serve_hosts_a_web_viewer_on_loopback_only_until_stopped(
    recorded: tuple[Path, Episode], tmp_path: Path
) -> None:
    port, web_port = _free_port(), _free_port()
    args = [str(recorded[0]), str(tmp_path / "served.rrd"), str(port), str(web_port)]
    process = subprocess.Popen(
        [sys.executable, "-u", "-c", SERVE, *args], stdout=subprocess.PIPE, text=True, start_new_session=True
    )
    try:
        assert process.stdout is not None
        lines = [process.stdout.readline() for _ in range(2)]  # "wrote ...", then "serving it at ..."
        assert lines[1].startswith(f"serving it at http://127.0.0.1:{web_port}/"), lines
        with urllib.request.urlopen(f"http://127.0.0.1:{web_port}/", timeout=5) as response:
            assert response.status == 200
        assert _listening_addresses(web_port) == {"0100007F"}  # 127.0.0.1, nothing else
        assert _listening_addresses(port) == {"0100007F"}
        process.terminate()  # SIGTERM, as a supervisor would: the server must not outlive it
        assert process.wait(timeout=15) == 0
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
    # the server is in a session of its own: only `view` stopping it frees the ports
    deadline = time.monotonic() + 5.0
    while (_listening_addresses(web_port) or _listening_addresses(port)) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not _listening_addresses(web_port) and not _listening_addresses(port)


def test_a_failed_export_leaves_no_file(
    recorded: tuple[Path, Episode], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def broken(*args: Any) -> None:
        raise EpisodeError("a damaged frame")

    monkeypatch.setattr("dataset.view._log_tactile", broken)
    with pytest.raises(EpisodeError, match="a damaged frame"):
        export_mcap(recorded[0], tmp_path / "episode.rrd")
    assert list(tmp_path.iterdir()) == []


def test_an_unknown_force_clears_the_shear_arrow(tmp_path: Path) -> None:
    from dataset.view import _shear

    recording = rr.RecordingStream("test")
    recording.save(tmp_path / "shear.rrd")
    recording.set_time(CAPTURE_TIMELINE, timestamp=np.datetime64(1, "ns"))
    _shear(recording, np.array([1.0, -2.0, 0.1]), 320, 240)
    recording.set_time(CAPTURE_TIMELINE, timestamp=np.datetime64(2, "ns"))
    _shear(recording, np.array([np.nan, np.nan, np.nan]), 320, 240)
    recording.disconnect()
    times, vectors = columns(tmp_path / "shear.rrd", SHEAR_ENTITY, "Arrows2D:vectors", CAPTURE_TIMELINE)
    assert times.tolist() == [1] and vectors == [[[10.0, -20.0]]]  # drawn at SHEAR_SCALE
    _, origins = columns(tmp_path / "shear.rrd", SHEAR_ENTITY, "Arrows2D:origins", CAPTURE_TIMELINE)
    assert origins == [[[160.0, 120.0]]]  # from the image's centre
    # cleared at the unknown force, not the previous arrow left standing
    times, _ = columns(tmp_path / "shear.rrd", SHEAR_ENTITY, "Clear:is_recursive", CAPTURE_TIMELINE)
    assert times.tolist() == [2]

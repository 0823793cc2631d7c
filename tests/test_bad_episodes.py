"""Damaged episode files through `vtam convert`: each one converts or is refused with a message naming it.

A corpus of damaged MCAP files is generated here from a real episode recorded on the sim rig (small images, so
that the many conversions stay quick): empty and foreign files, truncations at many offsets, single bit flips,
wrong schemas and encodings, missing and duplicate channels, timestamps out of order, fields of the wrong length
or value, undecodable and wrongly sized images, a missing or corrupt sidecar. The contract under test:

* a file either converts (its damage was recoverable, or hit a part that does not matter) or is refused with an
  `EpisodeError` / a report entry that names the file and says why; never another exception, and on the command
  line never a traceback;
* the target dataset is either absent or byte for byte as it was: no partial dataset, even when a bad file comes
  after good ones in the same conversion.

Tallies per damage kind are printed (`pytest -s`). Truncation recovery itself and a fuzz of `recover()` live in
`test_recover.py`; here the fuzz is of the whole reading path, `read_episode`.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import random
import shutil
import signal
import subprocess
import sys
import tempfile
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from collect.config import RigConfig, SimCameraConfig, SimTactileConfig
from collect.recorder.messages import ArmStateMsg
from collect.recorder.recorder import RecorderSettings
from collect.session import SessionPlan, record_episodes
from dataset.convert import ConvertOptions, convert, prepare
from dataset.episode import EpisodeError, read_episode

OPTIONS = ConvertOptions(workers=1, on_gap="drop-span", min_span_s=1.0, tolerance_ms=250.0)
SIZE = (120, 160)  # height, width of every image stream: the corpus converts in seconds, not minutes
SMALL_RIG = RigConfig(
    seed=21,
    devices={
        **RigConfig().devices,
        "front": SimCameraConfig(width=SIZE[1], height=SIZE[0]),
        "wrist": SimCameraConfig(width=SIZE[1], height=SIZE[0]),
        "tactile": SimTactileConfig(width=SIZE[1], height=SIZE[0]),
    },
)


# ---- the source episodes -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Layout:
    """Where the records of a complete MCAP lie (from its own summary)."""

    size: int
    header_end: int
    chunks: list[tuple[int, int]]  # (start, end) of each chunk record, in file order
    metadata: list[tuple[int, int]]  # (start, end) of each metadata record
    summary_start: int

    @classmethod
    def of(cls, data: bytes) -> Layout:
        summary = make_reader(io.BytesIO(data)).get_summary()
        assert summary is not None
        chunks = sorted(
            (c.chunk_start_offset, c.chunk_start_offset + c.chunk_length) for c in summary.chunk_indexes
        )
        metadata = sorted((m.offset, m.offset + m.length) for m in summary.metadata_indexes)
        return cls(
            size=len(data),
            header_end=8 + 9 + int.from_bytes(data[9:17], "little"),
            chunks=chunks,
            metadata=metadata,
            summary_start=int.from_bytes(data[-28:-20], "little"),  # the footer's first field
        )


@dataclass(frozen=True)
class Sources:
    episode: Path  # the corpus is made from this one
    other: Path  # a second good episode, to mix with bad ones
    dataset: Path  # a dataset converted from `episode`, to extend


@pytest.fixture(scope="module")
def sources(tmp_path_factory: pytest.TempPathFactory) -> Sources:
    root = tmp_path_factory.mktemp("bad-episodes")
    results = record_episodes(
        SessionPlan(out=root / "rec", episodes=2, seconds=2.0, seed=21),
        SMALL_RIG,
        settings=RecorderSettings(min_free_bytes=1 << 26),
        log=lambda line: None,
    )
    episode, other = (r.path for r in results)
    report = convert([episode], root / "dataset", OPTIONS)
    assert len(report.converted) == 1, report.summary()
    return Sources(episode=episode, other=other, dataset=root / "dataset")


def tree_digest(root: Path) -> dict[str, str]:
    """Every file of a dataset and its sha256: equal digests mean an untouched dataset."""
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


# ---- rewriting an episode with mcap's own reader and writer ------------------------------------------------


@dataclass
class ChannelSpec:
    topic: str
    schema_name: str
    schema_encoding: str
    schema_data: bytes
    message_encoding: str


@dataclass
class Msg:
    channel: str  # key into Contents.channels (the topic, unless a test adds a second channel for it)
    log_time: int
    publish_time: int
    sequence: int
    data: bytes


@dataclass
class Contents:
    """An episode's channels, metadata and messages (file order), free to edit and write back."""

    channels: dict[str, ChannelSpec]
    metadata: list[tuple[str, dict[str, str]]]
    messages: list[Msg]

    @classmethod
    def read(cls, data: bytes) -> Contents:
        reader = make_reader(io.BytesIO(data))
        summary = reader.get_summary()
        assert summary is not None
        channels = {}
        for c in summary.channels.values():
            s = summary.schemas[c.schema_id]
            channels[c.topic] = ChannelSpec(c.topic, s.name, s.encoding, s.data, c.message_encoding)
        metadata = [(m.name, dict(m.metadata)) for m in reader.iter_metadata()]
        messages = [
            Msg(ch.topic, m.log_time, m.publish_time, m.sequence, m.data)
            for _, ch, m in reader.iter_messages(log_time_order=False)
        ]
        return cls(channels, metadata, messages)

    def copy(self) -> Contents:
        return Contents(
            {k: replace(v) for k, v in self.channels.items()},
            [(n, dict(m)) for n, m in self.metadata],
            [replace(m) for m in self.messages],
        )

    def on(self, topic: str) -> list[Msg]:
        return [m for m in self.messages if self.channels[m.channel].topic == topic]

    def write(self) -> bytes:
        out = io.BytesIO()
        writer = Writer(out, chunk_size=1 << 20, compression=CompressionType.ZSTD)
        writer.start(profile="vtam-episode", library="test_bad_episodes")
        schemas: dict[tuple[str, str, bytes], int] = {}
        ids = {}
        for key, c in self.channels.items():
            sid = schemas.get((c.schema_name, c.schema_encoding, c.schema_data))
            if sid is None:
                sid = writer.register_schema(c.schema_name, c.schema_encoding, c.schema_data)
                schemas[(c.schema_name, c.schema_encoding, c.schema_data)] = sid
            ids[key] = writer.register_channel(c.topic, c.message_encoding, sid)
        for name, values in self.metadata:
            writer.add_metadata(name, values)
        for m in self.messages:
            writer.add_message(ids[m.channel], m.log_time, m.data, m.publish_time, m.sequence)
        writer.finish()
        return out.getvalue()


def _image(msg: bytes, *, payload: bytes) -> bytes:
    image = CompressedImage()
    image.ParseFromString(msg)
    image.data = payload
    return bytes(image.SerializeToString())


def _jpeg(height: int, width: int) -> bytes:
    ok, data = cv2.imencode(".jpg", np.full((height, width, 3), 128, np.uint8))
    assert ok
    return data.tobytes()


def _arm(msg: bytes, edit: Callable[[Any], None]) -> bytes:
    state = ArmStateMsg()
    state.ParseFromString(msg)
    edit(state)
    return bytes(state.SerializeToString())


# ---- the corpus --------------------------------------------------------------------------------------------


@dataclass
class Damaged:
    kind: str  # the damage kind, for the tally
    name: str  # file stem, unique
    data: bytes
    expect: str | None = None  # "converted" or "refused" where the damage decides it; None: either is fine
    needle: str = ""  # what a refusal's message, or a conversion's note in the report, must say
    sidecar: str | None = "copy"  # "copy" the source's sidecar beside it, write this text instead, or None


def _rewritten(contents: Contents, edit: Callable[[Contents], None]) -> bytes:
    changed = contents.copy()
    edit(changed)
    return changed.write()


def corpus(source: Path) -> list[Damaged]:
    """Damaged variants of the complete episode `source`, seeded: the same corpus on every run."""
    data = source.read_bytes()
    layout = Layout.of(data)
    rng = random.Random(8)
    items = [
        Damaged("empty", "empty", b"", "refused", "not an MCAP"),
        Damaged("not mcap", "random_bytes", rng.randbytes(4096), "refused", "not an MCAP"),
        Damaged("not mcap", "text", b"task = 'pick'\nthis is a notes file\n" * 20, "refused", "not an MCAP"),
        Damaged("not mcap", "magic_only", data[:8], "refused", "could not be recovered"),
    ]

    # truncations: evenly spaced, and inside the header, the first chunk, the summary and the footer
    cuts = {layout.size * i // 13 for i in range(1, 13)}
    cuts |= {9, layout.header_end - 1, layout.chunks[0][0] + 100, layout.summary_start + 20, layout.size - 1}
    for cut in sorted(cuts):
        expect, needle = None, ""
        if cut < layout.header_end:
            expect, needle = "refused", "could not be recovered"
        elif cut >= layout.summary_start:
            expect = "converted"  # only the summary or footer is lost: every message is there
        items.append(Damaged("truncated", f"cut_{cut}", data[:cut], expect, needle))

    # single bit flips: in the chunks' compressed data, and in the summary and footer
    def flip(at: int, bit: int) -> bytes:
        damaged = bytearray(data)
        damaged[at] ^= 1 << bit
        return bytes(damaged)

    for i in range(12):  # every chunk in turn: from the first (nothing survives) to the last (little is lost)
        start, end = layout.chunks[i % len(layout.chunks)]
        at = rng.randrange(start, end)
        items.append(Damaged("bit flip (chunk)", f"flip_chunk_{at}", flip(at, rng.randrange(8))))
    for _ in range(5):
        at = rng.randrange(layout.summary_start, layout.size)
        items.append(Damaged("bit flip (summary)", f"flip_summary_{at}", flip(at, rng.randrange(8))))
    for at in (10, 30, layout.metadata[0][0] + 40):  # header length and profile, the "episode" metadata
        items.append(Damaged("bit flip (header)", f"flip_head_{at}", flip(at, rng.randrange(8))))

    # rewritten through mcap's writer: well-formed files whose contents are wrong
    contents = Contents.read(data)

    def rewrite(
        kind: str, name: str, edit: Callable[[Contents], None], expect: str | None, needle: str
    ) -> None:
        items.append(Damaged(kind, name, _rewritten(contents, edit), expect, needle))

    def schema_name(c: Contents) -> None:
        c.channels["/arm/state"].schema_name = "vtam.ArmStateV2"

    def raw_image(c: Contents) -> None:
        c.channels["/wrist/image"].schema_name = "foxglove.RawImage"

    def json_encoding(c: Contents) -> None:
        c.channels["/teleop/command"].message_encoding = "json"
        c.channels["/teleop/command"].schema_encoding = "jsonschema"
        for m in c.on("/teleop/command"):
            m.data = json.dumps({"tcp_position": [0.3, 0.0, 0.2], "gripper": 850.0}).encode()

    def empty_schema(c: Contents) -> None:
        c.channels["/gripper/state"].schema_data = b""

    rewrite("wrong schema", "schema_name", schema_name, "refused", "/arm/state has schema vtam.ArmStateV2")
    rewrite(
        "wrong schema", "schema_raw_image", raw_image, "refused", "/wrist/image has schema foxglove.RawImage"
    )
    rewrite("wrong schema", "schema_json", json_encoding, "refused", "/teleop/command is encoded as 'json'")
    rewrite("wrong schema", "schema_empty", empty_schema, None, "")  # the reader brings its own schemas

    def drop(topic: str) -> Callable[[Contents], None]:
        def edit(c: Contents) -> None:
            del c.channels[topic]
            c.messages = [m for m in c.messages if m.channel != topic]

        return edit

    def silent(c: Contents) -> None:
        c.messages = [m for m in c.messages if m.channel != "/gripper/state"]

    rewrite("missing channel", "no_arm", drop("/arm/state"), "refused", "missing stream /arm/state")
    rewrite(
        "missing channel", "no_teleop", drop("/teleop/command"), "refused", "missing stream /teleop/command"
    )
    rewrite("missing channel", "no_front", drop("/front/image"), "refused", "missing stream /front/image")
    rewrite("missing channel", "gripper_silent", silent, "refused", "gripper has no samples")

    def duplicate(c: Contents) -> None:
        c.channels["/arm/state#2"] = replace(c.channels["/arm/state"])
        for i, m in enumerate(c.on("/arm/state")):
            if i % 2:
                m.channel = "/arm/state#2"

    def duplicate_messages(c: Contents) -> None:
        c.messages = [
            m2 for m in c.messages for m2 in ([m, replace(m)] if m.channel == "/front/image" else [m])
        ]

    def second_schema(c: Contents) -> None:
        duplicate(c)
        gripper = c.channels["/gripper/state"]
        c.channels["/arm/state#2"].schema_name = gripper.schema_name
        c.channels["/arm/state#2"].schema_data = gripper.schema_data

    # two channels on one topic with the right schema: merged, as every sample on them is right
    rewrite("duplicate channel", "arm_split_in_two", duplicate, "converted", "")
    rewrite(
        "duplicate channel", "arm_second_schema", second_schema, "refused", "/arm/state has schema vtam.Grip"
    )
    rewrite("duplicate channel", "front_twice", duplicate_messages, "converted", "")

    def reversed_front(c: Contents) -> None:
        front = c.on("/front/image")
        times = [m.publish_time for m in front][::-1]
        for m, t in zip(front, times, strict=True):
            m.publish_time = t

    def file_order_backwards(c: Contents) -> None:
        c.messages.reverse()

    def shuffled_arm(c: Contents) -> None:
        arm = c.on("/arm/state")
        times = [m.publish_time for m in arm]
        random.Random(3).shuffle(times)
        for m, t in zip(arm, times, strict=True):
            m.publish_time = t

    def frozen_gripper(c: Contents) -> None:
        for m in c.on("/gripper/state"):
            m.publish_time = c.on("/gripper/state")[0].publish_time

    def tactile_jump(c: Contents) -> None:
        c.on("/tactile/image")[10].publish_time -= 10**10  # one frame 10 s in the past

    def far_future(c: Contents) -> None:
        for topic in ("/front/image", "/wrist/image", "/tactile/image", "/arm/state", "/gripper/state"):
            c.on(topic)[-1].publish_time += 10**15  # a clock glitch of ~11 days on every stream's last sample
        c.on("/teleop/command")[-1].publish_time += 10**15

    rewrite("timestamps", "front_reversed", reversed_front, "converted", "capture times went backwards")
    rewrite("timestamps", "file_order_backwards", file_order_backwards, "converted", "")
    rewrite("timestamps", "arm_shuffled", shuffled_arm, "converted", "arm: ")
    rewrite("timestamps", "gripper_frozen", frozen_gripper, "refused", "overlap for less than one frame")
    rewrite(
        "timestamps",
        "tactile_jump_back",
        tactile_jump,
        "converted",
        "tactile: 1 capture times went backwards",
    )
    rewrite("timestamps", "far_future", far_future, "refused", "a clock jumped")

    def arm_edit(edit: Callable[[Any], None], which: int = 5) -> Callable[[Contents], None]:
        def apply(c: Contents) -> None:
            m = c.on("/arm/state")[which]
            m.data = _arm(m.data, edit)

        return apply

    def five_joints(state: Any) -> None:
        del state.joints[-1]

    def nan_joint(state: Any) -> None:
        state.joints[2] = float("nan")

    def inf_position(state: Any) -> None:
        state.tcp_position[0] = float("inf")

    def garbage_arm(c: Contents) -> None:
        c.on("/arm/state")[7].data = b"\xff\xff\xff\xff\xff"

    def long_sent_joints(c: Contents) -> None:
        from collect.recorder.messages import TeleopCommandMsg

        m = c.on("/teleop/command")[3]
        cmd = TeleopCommandMsg()
        cmd.ParseFromString(m.data)
        cmd.sent_joints.extend([0.0] * 7 if not len(cmd.sent_joints) else [0.0])
        m.data = bytes(cmd.SerializeToString())

    rewrite("field values", "five_joints", arm_edit(five_joints), "refused", "has 5 values where 6 belong")
    rewrite("field values", "nan_joint", arm_edit(nan_joint), "converted", "arm: 1 sample(s) holding NaN")
    rewrite(
        "field values", "inf_tcp", arm_edit(inf_position, 40), "converted", "arm: 1 sample(s) holding NaN"
    )
    rewrite("field values", "garbage_arm", garbage_arm, "refused", "/arm/state")
    rewrite("field values", "long_sent_joints", long_sent_joints, "refused", "/teleop/command")

    def image_payload(topic: str, index: int, payload: bytes) -> Callable[[Contents], None]:
        def apply(c: Contents) -> None:
            m = c.on(topic)[index]
            m.data = _image(m.data, payload=payload)

        return apply

    tiny = _jpeg(SIZE[0] // 2, SIZE[1] // 2)
    rewrite(
        "images", "front_undecodable", image_payload("/front/image", 20, b"\xff\xd8junk"), "refused", "/front"
    )
    rewrite(
        "images", "tactile_undecodable", image_payload("/tactile/image", 20, b"junk"), "refused", "/tactile"
    )
    rewrite(
        "images", "front_wrong_size", image_payload("/front/image", 20, tiny), "refused", "differ in size"
    )
    rewrite(
        "images", "tactile_wrong_size", image_payload("/tactile/image", 20, tiny), "refused", "differ in size"
    )
    rewrite(
        "images",
        "front_not_protobuf",
        lambda c: setattr(c.on("/front/image")[5], "data", b"\xff" * 9),
        "refused",
        "/front",
    )

    # the sidecar: missing (the metadata in the MCAP must do), corrupt, or naming other image sizes
    items.append(Damaged("sidecar", "sidecar_missing", data, "converted", sidecar=None))
    items.append(Damaged("sidecar", "sidecar_corrupt", data, "converted", sidecar='{"status": "compl'))
    sidecar = json.loads(source.with_suffix(".json").read_text())
    for stream in sidecar["episode"]["streams"]:
        if stream.get("name") == "front":
            stream["height"], stream["width"] = 480, 640
    wrong = json.dumps(sidecar)
    items.append(
        Damaged("sidecar", "sidecar_wrong_size", data, "converted", "frames are 160x120", sidecar=wrong)
    )
    return items


def place(directory: Path, item: Damaged, source: Path) -> Path:
    """Write a damaged file (and its sidecar) into `directory` under its own name."""
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / f"{item.name}.mcap"
    path.write_bytes(item.data)
    if item.sidecar == "copy":
        shutil.copy(source.with_suffix(".json"), path.with_suffix(".json"))
    elif item.sidecar is not None:
        path.with_suffix(".json").write_text(item.sidecar)
    return path


# ---- running the corpus ------------------------------------------------------------------------------------


@dataclass
class Outcome:
    status: str  # converted | refused | dropped | crashed
    message: str


def through_the_converter(path: Path) -> Outcome:
    """What `convert` does with one file, in this process: `prepare` (the per-episode work its workers do) and
    every frame the writer would be fed. Any exception but the documented two is a crash."""
    from dataset.convert import _Dropped, frames_of

    try:
        prepared = prepare(path, OPTIONS)
        for span in prepared.spans:
            for _ in frames_of(prepared, span):
                pass
    except EpisodeError as e:
        return Outcome("refused", str(e))
    except _Dropped as e:
        return Outcome("dropped", str(e))
    except Exception as e:  # the defect this file exists to find
        return Outcome("crashed", f"{type(e).__name__}: {e}")
    recovered = f"recovered: {prepared.recovered}" if prepared.recovered else ""
    return Outcome("converted", "; ".join(filter(None, [recovered, *prepared.warnings])))


@pytest.fixture(scope="module")
def outcomes(
    sources: Sources, tmp_path_factory: pytest.TempPathFactory
) -> dict[str, tuple[Damaged, Outcome]]:
    folder = tmp_path_factory.mktemp("corpus")
    return {
        item.name: (item, through_the_converter(place(folder, item, sources.episode)))
        for item in corpus(sources.episode)
    }


def test_every_damaged_file_converts_or_is_refused_with_a_message(
    outcomes: dict[str, tuple[Damaged, Outcome]],
) -> None:
    tally: dict[str, Counter[str]] = {}
    wrong = []
    for item, outcome in outcomes.values():
        tally.setdefault(item.kind, Counter())[outcome.status] += 1
        expected = item.expect or outcome.status
        if outcome.status == "crashed" or outcome.status != expected:
            wrong.append(f"{item.name}: expected {expected}, {outcome.status}: {outcome.message}")
        elif outcome.status == "refused" and f"{item.name}.mcap" not in outcome.message:
            wrong.append(f"{item.name}: the refusal does not name the file: {outcome.message}")
        elif item.needle not in outcome.message:
            wrong.append(f"{item.name}: {outcome.status}, but {item.needle!r} is not in {outcome.message!r}")
    print("\ndamage kind          files converted refused dropped crashed")
    for kind, counts in tally.items():
        row = [counts[s] for s in ("converted", "refused", "dropped", "crashed")]
        print(f"{kind:20} {sum(row):5} {row[0]:9} {row[1]:7} {row[2]:7} {row[3]:7}")
    total = sum(tally.values(), Counter())
    print(
        f"{sum(total.values())} files tried, {total['converted']} converted, {total['refused']} refused with a "
        f"message, {total['dropped']} dropped with a reason, {total['crashed']} crashes"
    )
    assert not wrong, "\n".join(wrong)
    # the corpus covers both sides of every byte-level kind: the test would notice a reader that refuses all
    for kind in ("truncated", "bit flip (chunk)"):
        assert {"converted", "refused"} <= set(tally[kind]), (kind, tally[kind])


def staging_left(dataset: Path) -> list[str]:
    return [p.name for p in dataset.parent.iterdir() if p.name.startswith(f".{dataset.name}.staging-")]


def test_refused_files_leave_an_existing_dataset_exactly_as_it_was(
    sources: Sources, outcomes: dict[str, tuple[Damaged, Outcome]], tmp_path: Path
) -> None:
    """Every refused file of the corpus through `convert` itself, extending the dataset converted before."""
    before = tree_digest(sources.dataset)
    # a refused file of each damage kind (the in-process run above saw every file refused the same way)
    refused: dict[str, Damaged] = {}
    for item, outcome in outcomes.values():
        if outcome.status == "refused":
            refused.setdefault(item.kind, item)
    # and each place a refusal can come from: the workers, the frames fed to the writer, the writer itself
    for name in ("far_future", "front_undecodable", "front_not_protobuf", "tactile_wrong_size"):
        refused[name] = outcomes[name][0]
    partial, unnamed = [], []
    for item in refused.values():
        path = place(tmp_path, item, sources.episode)
        with pytest.raises(EpisodeError) as error:
            convert([path], sources.dataset, OPTIONS)
        if str(path) not in str(error.value):
            unnamed.append(f"{item.name}: {error.value}")
        if tree_digest(sources.dataset) != before or staging_left(sources.dataset):
            partial.append(item.name)
    print(
        f"\n{len(refused)} refused files through convert(), {len(partial)} partial datasets: {sorted(refused)}"
    )
    assert len(refused) >= 12 and not unnamed and not partial, (unnamed, partial)


def test_a_converted_file_of_each_kind_makes_a_complete_dataset(
    sources: Sources, outcomes: dict[str, tuple[Damaged, Outcome]], tmp_path: Path
) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from dataset.convert import read_index

    # the sidecar claiming 640x480 goes first: the dataset's image features come from its frames, not from it
    chosen = {"sidecar": outcomes["sidecar_wrong_size"][0], "field values": outcomes["nan_joint"][0]}
    for item, outcome in outcomes.values():
        if outcome.status == "converted":
            chosen.setdefault(item.kind, item)
    paths = [place(tmp_path / "in", item, sources.episode) for item in chosen.values()]
    root = tmp_path / "dataset"
    report = convert(paths, root, OPTIONS)
    # a file that recovers to the same bytes as an earlier one (the same chunks kept) is rightly skipped
    assert {e.status for e in report.episodes} <= {"converted", "skipped"}, report.summary()
    assert len(report.converted) >= len(paths) - 3, report.summary()
    for item, episode in zip(chosen.values(), report.episodes, strict=True):
        assert episode.status == "skipped" or item.needle in episode.message, (item.name, episode.message)
    print(f"\n{len(paths)} damaged but convertible files, one per kind, in one dataset: {report.summary()}")
    ds = LeRobotDataset(f"local/{root.name}", root=root)
    assert ds.num_episodes == len(read_index(root)) >= len(report.converted)
    assert ds.meta.features["observation.images.front"]["shape"] == (*SIZE, 3)
    state = np.stack([np.asarray(v) for v in ds.hf_dataset["observation.state"]])
    assert np.isfinite(state).all()  # the NaN arm sample was dropped, not carried into the dataset


def test_a_bad_file_after_good_ones_leaves_the_dataset_as_it_was(
    sources: Sources, outcomes: dict[str, tuple[Damaged, Outcome]], tmp_path: Path
) -> None:
    """The good episode is written into the staging copy first; the bad one fails halfway through its frames."""
    before = tree_digest(sources.dataset)
    bad = place(tmp_path, outcomes["front_undecodable"][0], sources.episode)
    with pytest.raises(EpisodeError, match="frame 20 is damaged") as error:
        convert([sources.other, bad], sources.dataset, OPTIONS)
    assert str(bad) in str(error.value)
    assert tree_digest(sources.dataset) == before and not staging_left(sources.dataset)


def vtam_convert(*args: Path | str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "vtam", "convert", *map(str, args), "--workers", "1", "--on-gap", "drop-span"],
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_the_command_line_names_the_file_without_a_traceback(
    sources: Sources, outcomes: dict[str, tuple[Damaged, Outcome]], tmp_path: Path
) -> None:
    before = tree_digest(sources.dataset)
    # refused by a worker (a wrong encoding), and while its frames are written (this one escaped as a protobuf
    # DecodeError, with a traceback, before)
    for name in ("schema_json", "front_not_protobuf"):
        path = place(tmp_path / name, outcomes[name][0], sources.episode)
        out = vtam_convert(path, "--dataset", sources.dataset)
        assert out.returncode == 2, (name, out.stdout, out.stderr)
        assert str(path) in out.stderr and "was left as it was" in out.stderr, (name, out.stderr)
        assert "Traceback" not in out.stderr, (name, out.stderr)
        assert tree_digest(sources.dataset) == before and not staging_left(sources.dataset), name
    # the longest cut short of the summary: recovered (the cut file kept aside) and converted
    cuts = [
        i
        for i, o in outcomes.values()
        if i.kind == "truncated" and i.expect is None and o.status == "converted"
    ]
    cut = max(cuts, key=lambda item: len(item.data))
    path = place(tmp_path / "cut", cut, sources.episode)
    out = vtam_convert(path, "--dataset", tmp_path / "new")
    assert out.returncode == 0, out.stderr
    assert "1 episode(s) converted" in out.stdout and "recovered" in out.stdout
    assert path.with_name(path.name + ".truncated").read_bytes() == cut.data


# ---- fuzzing the reading path ------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def small_episode(sources: Sources) -> bytes:
    """The episode's first second, rewritten in 64 KiB chunks: many records for the mutations to hit."""
    contents = Contents.read(sources.episode.read_bytes())
    start = min(m.log_time for m in contents.messages)
    contents.messages = [m for m in contents.messages if m.log_time < start + 1_000_000_000]
    out = io.BytesIO()
    writer = Writer(out, chunk_size=64 * 1024, compression=CompressionType.ZSTD)
    writer.start(profile="vtam-episode", library="test_bad_episodes")
    ids = {}
    for key, c in contents.channels.items():
        ids[key] = writer.register_channel(
            c.topic,
            c.message_encoding,
            writer.register_schema(c.schema_name, c.schema_encoding, c.schema_data),
        )
    for name, values in contents.metadata:
        writer.add_metadata(name, values)
    for m in contents.messages:
        writer.add_message(ids[m.channel], m.log_time, m.data, m.publish_time, m.sequence)
    writer.finish()
    data = out.getvalue()
    assert len(Layout.of(data).chunks) >= 4
    return data


class Hang(Exception):
    pass


@contextlib.contextmanager
def hang_guard(seconds: int) -> Iterator[None]:
    """Turn a read that never returns into a test failure (a generous bound, not a timing test)."""

    def hang(signum: int, frame: Any) -> None:
        raise Hang(f"reading a damaged episode did not return within {seconds} s")

    previous = signal.signal(signal.SIGALRM, hang)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)


MUTATION = st.tuples(
    st.sampled_from(["replace", "delete", "insert", "flip"]),
    st.sampled_from(
        ["anywhere"] * 3 + ["head", "tail"]
    ),  # the header and the summary are small: aim there too
    st.integers(0, 2**32 - 1),
    st.binary(min_size=1, max_size=16),
)


def mutate(data: bytes, mutations: list[tuple[str, str, int, bytes]]) -> bytes:
    out = bytearray(data)
    for op, region, where, blob in mutations:
        size = max(1, len(out))
        # past the magic: a broken magic is refused at once (covered by the corpus), and hypothesis likes 0
        lo, hi = {"anywhere": (0, size), "head": (8, min(size, 4096)), "tail": (max(0, size - 4096), size)}[
            region
        ]
        at = lo + (where * 2654435761) % max(1, hi - lo)  # scattered: hypothesis favours small numbers
        if op == "replace":
            out[at : at + len(blob)] = blob
        elif op == "delete":
            del out[at : at + len(blob)]
        elif op == "insert":
            out[at:at] = blob
        elif at < len(out):
            out[at] ^= 1 << (blob[0] % 8)
    return bytes(out)


@settings(max_examples=100, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow])
@given(mutations=st.lists(MUTATION, min_size=1, max_size=4))
def test_fuzz_read_episode_returns_an_episode_or_an_episode_error(
    small_episode: bytes, mutations: list[tuple[str, str, int, bytes]]
) -> None:
    content = mutate(small_episode, mutations)
    with tempfile.TemporaryDirectory() as directory:
        path = Path(directory) / "episode.mcap"
        path.write_bytes(content)
        with hang_guard(30):
            try:
                episode = read_episode(path)
                tactile = episode.streams["tactile"]
                frames = list(episode.frames("tactile", range(len(tactile.capture_ns))))
            except EpisodeError as e:
                assert str(path) in str(e)
                event(f"refused: {str(e).removeprefix(str(path))[2:32]}")  # --hypothesis-show-statistics
                return
    event("read, recovered" if episode.recovered else "read")
    assert all(len(s.capture_ns) for s in episode.streams.values())
    assert len(frames) == len(tactile.capture_ns) and len({f.shape for f in frames}) == 1

"""Repairing truncated and damaged MCAP episodes, on real files written by mcap's Writer."""

from __future__ import annotations

import errno
import io
import os
import random
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.data_stream import ReadDataStream
from mcap.reader import NonSeekingReader, make_reader
from mcap.records import Chunk, Message
from mcap.stream_reader import breakup_chunk
from mcap.writer import CompressionType, Writer

from collect.recorder.recover import RecoveryError, is_complete, recover, scan, seal

PROFILE = "vtam"
LIBRARY = "vtam-studio-test/0"
MessageTuple = tuple[str, int, int, int, bytes]  # topic, log_time, publish_time, sequence, data
T0_NS = 1_700_000_000_000_000_000


def _protobuf_ish(rng: random.Random, size: int) -> bytes:
    """Field tags and varints around a random payload: the shape of a serialised protobuf message."""
    return b"\x08" + bytes([rng.randrange(128)]) + b"\x12" + bytes([size % 128]) + rng.randbytes(size)


def write_episode(
    f: Any, *, steps: int, compression: CompressionType = CompressionType.ZSTD, **kw: Any
) -> None:
    """Write a teleoperation-like episode the way the recorder does: small chunks plus periodic flushes."""
    rng = random.Random(steps)
    writer = Writer(f, chunk_size=64 * 1024, compression=compression, **kw)
    writer.start(profile=PROFILE, library=LIBRARY)
    writer.add_metadata("episode", {"task": "peg-in-hole", "operator": "test"})
    state = writer.register_schema("vtam.RobotState", "protobuf", b"\x0a\x0bstate.proto" + rng.randbytes(60))
    image = writer.register_schema("foxglove.CompressedImage", "protobuf", b"\x0a\x0bimage.proto")
    channels = {
        "/robot/state": writer.register_channel("/robot/state", "protobuf", state),
        "/tactile/left": writer.register_channel("/tactile/left", "protobuf", state, {"rate_hz": "100"}),
        "/camera/wrist": writer.register_channel("/camera/wrist", "protobuf", image),
        "/events": writer.register_channel("/events", "json", 0),
    }
    tactile_pattern = rng.randbytes(64)
    for step in range(steps):
        t = T0_NS + step * 10_000_000
        writer.add_message(channels["/robot/state"], t, _protobuf_ish(rng, 90), t - 1000, step)
        tactile = tactile_pattern * 20 + rng.randbytes(200)  # compressible like a real taxel image
        writer.add_message(channels["/tactile/left"], t + 1, tactile, t - 2000, step)
        if step % 10 == 0:
            frame = _protobuf_ish(rng, rng.randrange(30_000, 100_000))
            writer.add_message(channels["/camera/wrist"], t + 2, frame, t - 30_000_000, step // 10)
        if step % 37 == 5:
            writer.add_message(channels["/events"], t + 3, b'{"event": "grasp"}', t + 3)
        if step == steps // 2:
            writer.add_attachment(t, t, "calibration.json", "application/json", b'{"fx": 600.0}' * 50)
        if step % 50 == 49:
            writer.flush()  # the recorder's once-a-second flush
    writer.add_metadata("outcome", {"success": "true"})
    writer.finish()


@dataclass(frozen=True)
class Episode:
    """A complete episode file and the layout of its data section, read with mcap's own readers."""

    data: bytes
    messages: list[MessageTuple]  # in file order
    chunks: list[tuple[int, int, int]]  # (chunk start, chunk end, messages in it), in file order
    header_end: int
    data_end: int  # offset of the DataEnd record
    metadata: list[tuple[int, str]]  # (record end, name)
    attachment_end: int

    def expected_messages(self, cut: int) -> list[MessageTuple]:
        """The messages of every chunk that lies wholly before `cut`: what recovery must keep."""
        kept = sum(count for _, end, count in self.chunks if end <= cut)
        return self.messages[:kept]


def read_messages(source: Path | bytes, *, seeking: bool = True) -> list[MessageTuple]:
    stream = io.BytesIO(source) if isinstance(source, bytes) else open(source, "rb")  # noqa: SIM115
    with stream:
        reader = make_reader(stream) if seeking else NonSeekingReader(stream)
        return [
            (channel.topic, m.log_time, m.publish_time, m.sequence, m.data)
            for _, channel, m in reader.iter_messages(log_time_order=False)
        ]


def analyse(data: bytes) -> Episode:
    """Find chunks, metadata and the attachment through the complete file's summary."""
    summary = make_reader(io.BytesIO(data)).get_summary()
    assert summary is not None
    chunks = []
    for index in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
        body = ReadDataStream(io.BytesIO(data[index.chunk_start_offset + 9 :]))
        count = sum(isinstance(record, Message) for record in breakup_chunk(Chunk.read(body)))
        chunks.append((index.chunk_start_offset, index.chunk_start_offset + index.chunk_length, count))
    (attachment,) = summary.attachment_indexes
    summary_start = int.from_bytes(data[-28:-20], "little")  # the footer's first field
    return Episode(
        data=data,
        messages=read_messages(data),
        chunks=chunks,
        header_end=8 + 9 + int.from_bytes(data[9:17], "little"),
        data_end=summary_start - 13,  # DataEnd is 13 bytes, right before the summary
        metadata=[(m.offset + m.length, m.name) for m in summary.metadata_indexes],
        attachment_end=attachment.offset + attachment.length,
    )


def build(steps: int, **kw: Any) -> Episode:
    buffer = io.BytesIO()
    write_episode(buffer, steps=steps, **kw)
    return analyse(buffer.getvalue())


@pytest.fixture(scope="module")
def episode() -> Episode:
    return build(200)


def place(directory: Path, data: bytes, name: str = "episode_0001.mcap") -> Path:
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / name
    path.write_bytes(data)
    return path


def test_fixture_is_realistic(episode: Episode) -> None:
    assert 20 <= len(episode.chunks) <= 60
    assert 1_000_000 < len(episode.data) < 3_000_000
    assert len(episode.metadata) == 2 and sum(c for *_, c in episode.chunks) == len(episode.messages)


def test_complete_file_is_left_untouched(tmp_path: Path, episode: Episode) -> None:
    path = place(tmp_path, episode.data)
    stat_before = path.stat()
    found = scan(path)
    assert found.complete and found.error is None and is_complete(path)
    assert found.messages == len(episode.messages) and found.data_end_offset == episode.data_end

    report = recover(path)

    assert report.already_complete and report.original_kept_at is None and report.bytes_dropped == 0
    assert report.messages_recovered == len(episode.messages)
    assert report.messages_per_channel["/camera/wrist"] == 20
    assert report.last_log_time_ns == max(m[1] for m in episode.messages)
    assert path.read_bytes() == episode.data and path.stat().st_mtime_ns == stat_before.st_mtime_ns
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]
    assert "is complete" in report.summary()


@pytest.mark.parametrize(
    ("compression", "options"),
    [
        (CompressionType.NONE, {}),
        (CompressionType.LZ4, {"enable_data_crcs": True}),  # the DataEnd CRC must match our running CRC
        (CompressionType.ZSTD, {"enable_crcs": False}),
    ],
)
def test_other_writer_options_are_complete(
    tmp_path: Path, compression: CompressionType, options: Any
) -> None:
    episode = build(30, compression=compression, **options)
    path = place(tmp_path, episode.data)
    assert scan(path).error is None
    cut = episode.chunks[-1][0] + 100
    path.write_bytes(episode.data[:cut])
    report = recover(path)
    assert is_complete(path) and read_messages(path) == episode.expected_messages(cut)
    assert report.messages_recovered == len(episode.expected_messages(cut)) > 0


def cut_offsets(episode: Episode) -> list[int]:
    """40 offsets spread over the file plus every interesting boundary."""
    size = len(episode.data)
    cuts = {size * i // 41 for i in range(1, 41)}
    cuts |= set(range(0, episode.header_end + 3))
    for start, end, _ in episode.chunks[:3] + episode.chunks[-2:]:
        cuts |= {start - 1, start, start + 1, start + 9, start + 40, end - 1, end, end + 1}
    for end, _ in episode.metadata:
        cuts |= {end - 1, end, end + 1}
    cuts |= {episode.attachment_end - 1, episode.attachment_end}
    data_end = episode.data_end
    cuts |= {
        data_end - 1,
        data_end,
        data_end + 1,
        data_end + 13,
        data_end + 14,
        size - 37,
        size - 8,
        size - 1,
    }
    return sorted(cuts)


def test_truncation_at_many_offsets(tmp_path: Path, episode: Episode) -> None:
    for cut in cut_offsets(episode):
        truncated = episode.data[:cut]
        path = place(tmp_path / str(cut), truncated)
        if cut < episode.header_end:
            with pytest.raises(RecoveryError, match=path.name):
                recover(path)
            assert path.read_bytes() == truncated and len(list(path.parent.iterdir())) == 1, cut
            continue

        report = recover(path)

        expected = episode.expected_messages(cut)
        assert not report.already_complete, cut
        assert report.original_kept_at == path.with_name(path.name + ".truncated"), cut
        assert report.original_kept_at.read_bytes() == truncated, cut
        assert is_complete(path), cut
        assert read_messages(path) == expected, cut
        assert read_messages(path, seeking=False) == expected, cut
        assert report.messages_recovered == len(expected) == sum(report.messages_per_channel.values()), cut
        assert report.last_log_time_ns == (max(m[1] for m in expected) if expected else None), cut
        assert 0 <= report.bytes_dropped <= cut, cut
        with open(path, "rb") as f:
            reader = make_reader(f)
            header = reader.get_header()
            assert (header.profile, header.library) == (PROFILE, LIBRARY)
            names = [m.name for m in reader.iter_metadata()]
            assert names == [name for end, name in episode.metadata if end <= cut], cut
            attachments = [a.name for a in reader.iter_attachments()]
            assert attachments == (["calibration.json"] if episode.attachment_end <= cut else []), cut


def test_scan_reports_where_a_chunk_is_cut(tmp_path: Path, episode: Episode) -> None:
    start, end, _ = episode.chunks[4]
    path = place(tmp_path, episode.data[: start + 412])
    found = scan(path)
    assert not found.complete
    assert found.data_end_offset == start
    assert found.messages == len(episode.expected_messages(start))
    length = end - start
    assert found.error == (
        f"file ends 412 bytes into a chunk record at offset {start} (the record is {length} bytes long)"
    )


def flip(data: bytes, offset: int, bit: int = 4) -> bytes:
    damaged = bytearray(data)
    damaged[offset] ^= 1 << bit
    return bytes(damaged)


# Bytes into a chunk record: prefix (9), start/end time, uncompressed size (8 each), crc (4), "zstd" (4 + 4),
# compressed size (8); past them lies the compressed payload.
CHUNK_PAYLOAD = 9 + 8 + 8 + 8 + 4 + 4 + 4 + 8
CHUNK_CRC = 9 + 8 + 8 + 8


@pytest.mark.parametrize(
    ("where", "bit", "why"),
    [
        (CHUNK_PAYLOAD + 300, 4, "damaged"),  # compressed payload
        (CHUNK_CRC, 4, "crc validation failed"),  # the uncompressed CRC field
        (1, 7, "fields need more bytes"),  # low byte of the record length: 128 bytes shorter
        (8, 0, "file ends"),  # high byte of the record length: longer than the file
    ],
)
def test_damaged_chunk_drops_it_and_everything_after(
    tmp_path: Path, episode: Episode, where: int, bit: int, why: str
) -> None:
    """Policy: the data section is kept as a prefix, so the first damaged chunk ends it."""
    index = len(episode.chunks) // 2
    start = episode.chunks[index][0]
    damaged = flip(episode.data, start + where, bit)
    path = place(tmp_path, damaged)

    found = scan(path)

    assert not found.complete and found.data_end_offset == start
    assert found.error is not None and f"at offset {start}" in found.error and why in found.error
    report = recover(path)
    assert read_messages(path) == episode.expected_messages(start)
    assert report.bytes_dropped == len(damaged) - start
    assert report.original_kept_at is not None and report.original_kept_at.read_bytes() == damaged
    assert (
        "original kept at" in report.summary() and f"{report.bytes_dropped} damaged bytes" in report.summary()
    )


def test_uncompressed_chunk_flip_fails_its_crc(tmp_path: Path) -> None:
    episode = build(30, compression=CompressionType.NONE)
    start = episode.chunks[1][0]
    path = place(tmp_path, flip(episode.data, start + 200))
    found = scan(path)
    assert (
        found.error is not None
        and "crc validation failed" in found.error
        and f"offset {start}" in found.error
    )
    recover(path)
    assert read_messages(path) == episode.expected_messages(start)


def test_damaged_summary_keeps_every_message(tmp_path: Path, episode: Episode) -> None:
    path = place(tmp_path, flip(episode.data, episode.data_end + 13 + 50))
    found = scan(path)
    assert not found.complete and found.error is not None and "summary" in found.error
    report = recover(path)
    assert report.bytes_dropped == 0 and read_messages(path) == episode.messages and is_complete(path)


@pytest.mark.parametrize(
    ("content", "match"),
    [
        (b"", "is empty"),
        (random.Random(1).randbytes(5000), "MCAP magic"),
        (b"\x89MCAP0\r\n", "before the header"),
        (b"\x89MCAP0\r\n\x01\x10\x00", "header"),
        (b"\x89MCAP0\r\n" + b"\x05" + bytes(8) + b"garbage", "not a header"),
    ],
)
def test_unrecoverable_files_are_left_alone(tmp_path: Path, content: bytes, match: str) -> None:
    path = place(tmp_path, content)
    with pytest.raises(RecoveryError, match=match) as error:
        recover(path)
    assert str(path) in str(error.value)
    assert path.read_bytes() == content and [p.name for p in tmp_path.iterdir()] == [path.name]
    assert not scan(path).complete


def test_missing_file_is_a_recovery_error(tmp_path: Path) -> None:
    with pytest.raises(RecoveryError, match="cannot read"):
        recover(tmp_path / "nope.mcap")
    with pytest.raises(FileNotFoundError):
        scan(tmp_path / "nope.mcap")


def test_original_is_never_overwritten(tmp_path: Path, episode: Episode) -> None:
    cut = len(episode.data) // 2
    path = place(tmp_path, episode.data[:cut])
    path.with_name(path.name + ".truncated").write_bytes(b"earlier")
    path.with_name(path.name + ".truncated.1").write_bytes(b"earlier still")
    report = recover(path)
    assert report.original_kept_at == path.with_name(path.name + ".truncated.2")
    assert report.original_kept_at.read_bytes() == episode.data[:cut]
    assert path.with_name(path.name + ".truncated").read_bytes() == b"earlier"


def test_failed_write_changes_nothing(
    tmp_path: Path, episode: Episode, monkeypatch: pytest.MonkeyPatch
) -> None:
    cut = len(episode.data) // 2
    path = place(tmp_path, episode.data[:cut])

    def disk_full(fd: int) -> None:
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "fsync", disk_full)
    with pytest.raises(RecoveryError, match=r"No space left on device.*free about"):
        recover(path)
    assert path.read_bytes() == episode.data[:cut] and [p.name for p in tmp_path.iterdir()] == [path.name]


def test_seal_at_a_boundary_found_by_scan(tmp_path: Path, episode: Episode) -> None:
    """A file cut mid-chunk while being written, sealed at the last boundary scan finds."""
    cut = episode.chunks[10][0] + 5000
    path = place(tmp_path, episode.data[:cut])
    boundary = scan(path).data_end_offset

    seal(path, boundary)

    assert path.stat().st_size == boundary + 50
    expected = episode.expected_messages(cut)
    assert read_messages(path) == expected and read_messages(path, seeking=False) == expected
    with open(path, "rb") as f:
        assert make_reader(f).get_summary() is None  # footer summary_start=0: no summary section
    with open(path, "rb") as f:
        assert NonSeekingReader(f).get_summary() is None
    with open(path, "rb") as f:
        assert [m.name for m in make_reader(f).iter_metadata()] == ["episode"]
    with open(path, "rb") as f:  # time-ordered reads work too (mcap sorts them in memory)
        assert len(list(make_reader(f).iter_messages(log_time_order=True))) == len(expected)
    sealed = scan(path)
    assert not sealed.complete and sealed.messages == len(expected) and sealed.data_end_offset == boundary
    assert sealed.error is not None and "no summary section" in sealed.error

    # Documented choice: recover() gives a sealed file the summary it lacks, keeping the sealed one aside.
    report = recover(path)
    assert not report.already_complete and report.bytes_dropped == 0
    assert report.messages_recovered == len(expected) and read_messages(path) == expected
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and len(summary.chunk_indexes) > 0
    assert is_complete(path)


def test_seal_at_the_writers_offset_after_flush(tmp_path: Path) -> None:
    """The disk-full path: the writer remembers its position after each flush and seals there."""
    path = tmp_path / "episode.mcap"
    with open(path, "wb") as f:
        writer = Writer(f, chunk_size=64 * 1024)
        writer.start(profile=PROFILE, library=LIBRARY)
        channel = writer.register_channel("/robot/state", "json", 0)
        for i in range(300):
            writer.add_message(channel, T0_NS + i, b'{"q": [0.1, 0.2]}' * (i % 7 + 1), T0_NS + i, i)
            if i == 199:
                writer.flush()
                boundary = f.tell()
        writer.flush()
    with open(path, "r+b") as f:
        f.truncate(boundary + 777)  # the disk filled in the middle of the next chunk

    seal(path, boundary)

    assert [m[3] for m in read_messages(path)] == list(range(200))
    assert [m[3] for m in read_messages(path, seeking=False)] == list(range(200))
    seal(path, boundary)  # sealing twice at the same boundary is harmless
    assert len(read_messages(path)) == 200
    with pytest.raises(ValueError, match="cannot seal"):
        seal(path, path.stat().st_size + 1)


@settings(max_examples=100, deadline=None, database=None)
@given(data=st.data())
def test_fuzz_recover_returns_complete_file_or_recovery_error(episode: Episode, data: st.DataObject) -> None:
    size = len(episode.data)
    # Positions as fractions of the file, so that cuts and flips spread over it rather than cluster near 0.
    cut = min(
        size, size * data.draw(st.integers(0, 1000), label="cut ‰") // 1000 + data.draw(st.integers(0, 40))
    )
    damaged = bytearray(episode.data[:cut])
    for position, bit in data.draw(st.lists(st.tuples(st.integers(0, 10**6), st.integers(0, 7)), max_size=3)):
        if cut:
            damaged[position * (cut - 1) // 10**6] ^= 1 << bit
    content = bytes(damaged)
    with tempfile.TemporaryDirectory() as directory:
        path = place(Path(directory), content)
        scan(path)  # never raises on a damaged file
        try:
            report = recover(path)
        except RecoveryError:
            assert path.read_bytes() == content
            return
        assert is_complete(path)
        # Chunk CRCs guard every message, so whatever survives is an exact prefix of the original.
        recovered = read_messages(path)
        assert recovered == episode.messages[: len(recovered)] and len(recovered) == report.messages_recovered
        if not report.already_complete:
            assert report.original_kept_at is not None and report.original_kept_at.read_bytes() == content

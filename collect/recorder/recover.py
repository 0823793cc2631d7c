"""Repair MCAP episodes that the recorder did not finish.

Two ways an episode ends badly, two tools:

* The recorder is killed (`kill -9`, power cut, crash). The file stops somewhere in the data section, often
  in the middle of a chunk, with no DataEnd, summary or footer. `recover()` keeps the damaged file aside as
  `<name>.mcap.truncated` and writes a new, complete MCAP at the original path from every record of the valid
  prefix. Chunks are atomic: a truncated or corrupt chunk is lost whole; the recorder finalises a chunk at
  least every second, so this loses about the last second.
* The disk fills while recording. There is no room for a rewritten copy, but the writer knows the offset of
  its last finished chunk. `seal()` truncates the file there and appends DataEnd + Footer + magic (50 bytes),
  which turns it into a valid MCAP without a summary section. Once there is disk space again, `recover()`
  rewrites a sealed file with a full summary (a sealed file is valid but not "complete": readers have no
  chunk index, and mcap's seeking reader then loads every message into memory to sort them by time).

Damage policy: the data section is read as a prefix. The walk stops at the first record that is truncated,
fails its CRC or does not parse, and everything from there on is dropped, even if later chunks look intact.
A bit flip can hit a length field, after which nothing that follows can be framed reliably, and later chunks
refer to channels that may have been defined in the dropped one; the damaged file stays on disk for forensics.

The scanner is strict on purpose: it serves files written by mcap's own `Writer`, so a record the Writer never
puts in the data section, or a record whose fields do not fill its declared length exactly, means damage.
"""

from __future__ import annotations

import contextlib
import datetime
import io
import os
import struct
import tempfile
import zlib
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, BinaryIO

from mcap.data_stream import ReadDataStream, RecordBuilder
from mcap.exceptions import EndOfFile
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    McapRecord,
    Message,
    MessageIndex,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from mcap.stream_reader import get_chunk_data_stream
from mcap.writer import MCAP0_MAGIC, CompressionType, Writer

from collect.files import fsync_path

_PREFIX = struct.Struct("<BQ")  # every record starts with opcode (1 byte) and body length (8 bytes)
_MESSAGE_FIXED_BYTES = 2 + 4 + 8 + 8  # channel id, sequence, log time, publish time
_FOOTER_BODY_BYTES = 8 + 8 + 4
_FOOTER_RECORD_BYTES = _PREFIX.size + _FOOTER_BODY_BYTES
# A chunk claiming more than this uncompressed is corrupt (the recorder writes ~1 MiB chunks); refusing it
# keeps a flipped size field from making the decompressor allocate gigabytes.
_MAX_CHUNK_UNCOMPRESSED = 1 << 30
_REWRITE_CHUNK_SIZE = 1024 * 1024

_DATA_OPCODES = frozenset(
    {
        Opcode.HEADER,
        Opcode.SCHEMA,
        Opcode.CHANNEL,
        Opcode.MESSAGE,
        Opcode.CHUNK,
        Opcode.MESSAGE_INDEX,
        Opcode.ATTACHMENT,
        Opcode.METADATA,
        Opcode.DATA_END,
    }
)
_CHUNK_OPCODES = frozenset({Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE})
_SUMMARY_OPCODES = frozenset(
    {
        Opcode.SCHEMA,
        Opcode.CHANNEL,
        Opcode.STATISTICS,
        Opcode.CHUNK_INDEX,
        Opcode.ATTACHMENT_INDEX,
        Opcode.METADATA_INDEX,
        Opcode.SUMMARY_OFFSET,
    }
)
_READERS: dict[int, Callable[[ReadDataStream], Any]] = {
    Opcode.HEADER: Header.read,
    Opcode.FOOTER: Footer.read,
    Opcode.SCHEMA: Schema.read,
    Opcode.CHANNEL: Channel.read,
    Opcode.CHUNK: Chunk.read,
    Opcode.MESSAGE_INDEX: MessageIndex.read,
    Opcode.CHUNK_INDEX: ChunkIndex.read,
    Opcode.ATTACHMENT: Attachment.read,
    Opcode.ATTACHMENT_INDEX: AttachmentIndex.read,
    Opcode.STATISTICS: Statistics.read,
    Opcode.METADATA: Metadata.read,
    Opcode.METADATA_INDEX: MetadataIndex.read,
    Opcode.SUMMARY_OFFSET: SummaryOffset.read,
    Opcode.DATA_END: DataEnd.read,
}
_COMPRESSION = {"": CompressionType.NONE, "zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4}


class RecoveryError(RuntimeError):
    """The file cannot be repaired; the message names the file and what the operator can do."""


@dataclass(frozen=True)
class ScanResult:
    """What `scan()` found in an MCAP file."""

    complete: bool  # DataEnd, a readable summary, Footer and closing magic are all there
    data_end_offset: int  # byte offset just after the last complete, valid record of the data section
    messages: int  # complete messages before `data_end_offset`
    error: str | None  # what is wrong, in plain words; None when complete


@dataclass(frozen=True)
class RecoveryReport:
    """What `recover()` did to one episode file."""

    path: Path  # the episode file; after a repair it holds the new, complete MCAP
    original_kept_at: Path | None  # where the damaged original was moved; None if nothing was changed
    messages_recovered: int  # messages in the file at `path` now
    messages_per_channel: dict[str, int]  # topic -> messages recovered on it
    last_log_time_ns: int | None  # latest log time among the recovered messages; None without messages
    bytes_dropped: int  # bytes of the original data section that could not be carried over
    already_complete: bool  # the file was complete and was left untouched

    def summary(self) -> str:
        """One line for the operator."""
        topics = ", ".join(f"{topic}: {count}" for topic, count in sorted(self.messages_per_channel.items()))
        until = ""
        if self.last_log_time_ns is not None:
            stamp = datetime.datetime.fromtimestamp(self.last_log_time_ns / 1e9, tz=datetime.UTC)
            until = f", last message at {stamp.isoformat(timespec='milliseconds')}"
        if self.already_complete:
            return f"{self.path.name} is complete: {self.messages_recovered} messages ({topics}){until}"
        return (
            f"repaired {self.path.name}: kept {self.messages_recovered} messages ({topics}){until}; "
            f"dropped {self.bytes_dropped} damaged bytes; original kept at {self.original_kept_at}"
        )


class _Damaged(Exception):
    """A record is present in full but its contents are invalid."""


class _StrictStream(ReadDataStream):
    """mcap's ReadDataStream returns short reads silently; a damaged record must fail instead."""

    def read(self, length: int) -> bytes:
        data = super().read(length)
        if len(data) != length:
            raise EndOfFile()
        return data


def _name(opcode: int) -> str:
    try:
        return Opcode(opcode).name.lower().replace("_", " ")
    except ValueError:
        return f"unknown (opcode 0x{opcode:02x})"


def _parse(opcode: int, body: bytes) -> McapRecord:
    """Parse one record body with mcap's record classes, insisting that the fields fill it exactly."""
    stream = _StrictStream(io.BytesIO(body))
    if opcode == Opcode.MESSAGE:
        if len(body) < _MESSAGE_FIXED_BYTES:
            raise _Damaged(f"it is {len(body)} bytes, too short for a message")
        record: McapRecord = Message.read(stream, len(body))
    else:
        record = _READERS[opcode](stream)
    if stream.count != len(body):
        raise _Damaged(f"its fields fill {stream.count} of its {len(body)} bytes")
    if isinstance(record, Attachment):
        (stored_crc,) = struct.unpack_from("<I", body, len(body) - 4)
        if stored_crc != 0 and stored_crc != zlib.crc32(body[:-4]):
            raise _Damaged("its CRC does not match its contents")
    return record


def _describe(exc: Exception) -> str:
    if isinstance(exc, _Damaged):
        return str(exc)
    if isinstance(exc, EndOfFile | struct.error):
        return "its fields need more bytes than its declared length"
    return f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__


@dataclass
class _Entry:
    """One valid top-level record of the data section; `inner` holds a chunk's records in order."""

    offset: int
    record: McapRecord
    inner: list[McapRecord] = field(default_factory=list)


@dataclass
class _Walk:
    """Walks the data section record by record and stops at the first truncated or damaged record.

    Iterating `entries()` fills in the fields below; they describe the valid prefix once it is exhausted.
    """

    file: BinaryIO
    size: int
    header: Header | None = None
    end_offset: int = 0  # just after the last valid record
    error: str | None = None
    data_end: DataEnd | None = None  # set if the walk reached a valid DataEnd record at `end_offset`
    compression: str | None = None  # of the first valid chunk
    messages: int = 0
    per_channel: Counter[int] = field(default_factory=Counter)
    last_log_time_ns: int | None = None
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)

    def entries(self) -> Iterator[_Entry]:
        """Yield each valid record of the data section in file order."""
        magic = self.file.read(len(MCAP0_MAGIC))
        if not magic:
            self.error = "the file is empty"
            return
        if magic != MCAP0_MAGIC[: len(magic)]:
            self.error = "it does not start with the MCAP magic bytes"
            return
        if len(magic) < len(MCAP0_MAGIC):
            self.error = f"file ends {len(magic)} bytes into the opening magic"
            return
        offset = self.end_offset = len(MCAP0_MAGIC)
        crc = zlib.crc32(magic)
        while True:
            prefix = self.file.read(_PREFIX.size)
            if not prefix and self.header is None:
                self.error = "file ends right after the opening magic, before the header"
                return
            if not prefix:
                self.error = (
                    f"file ends at offset {offset} after a complete record, without data end, summary "
                    "and footer (the recorder did not finish it)"
                )
                return
            opcode = prefix[0]
            name = _name(opcode)
            if len(prefix) < _PREFIX.size:
                self.error = f"file ends {len(prefix)} bytes into a {name} record at offset {offset}"
                return
            _, length = _PREFIX.unpack(prefix)
            if self.header is None and opcode != Opcode.HEADER:
                self.error = f"the first record, at offset {offset}, is a {name} record, not a header"
                return
            if opcode not in _DATA_OPCODES or (opcode == Opcode.HEADER and self.header is not None):
                self.error = f"unexpected {name} record at offset {offset} in the data section (damaged?)"
                return
            if length > self.size - offset - _PREFIX.size:
                self.error = (
                    f"file ends {self.size - offset} bytes into a {name} record at offset {offset} "
                    f"(the record is {_PREFIX.size + length} bytes long)"
                )
                return
            body = self.file.read(length)
            try:
                entry = self._check(offset, opcode, body)
            except (
                Exception
            ) as exc:  # any failure to decode a damaged record makes it invalid, whatever it is
                self.error = f"{name} record at offset {offset} is damaged: {_describe(exc)}"
                return
            if isinstance(entry.record, DataEnd):
                stored = entry.record.data_section_crc
                if stored != 0 and stored != crc:
                    self.error = f"the data section CRC stored at offset {offset} does not match its contents"
                    return
                self.data_end = entry.record
                return
            crc = zlib.crc32(body, zlib.crc32(prefix, crc))
            offset = self.end_offset = offset + _PREFIX.size + length
            yield entry

    def _check(self, offset: int, opcode: int, body: bytes) -> _Entry:
        """Parse and validate one top-level record; update the walk's state only if all of it is valid."""
        record = _parse(opcode, body)
        if isinstance(record, Header):
            self.header = record
            return _Entry(offset, record)
        if not isinstance(record, Chunk):
            self._admit([record])
            return _Entry(offset, record)
        if record.compression not in _COMPRESSION:
            # mcap's get_chunk_data_stream would pass an unknown compression through as raw bytes.
            raise _Damaged(f"unknown compression {record.compression!r}")
        if record.uncompressed_size > _MAX_CHUNK_UNCOMPRESSED:
            raise _Damaged(f"it claims {record.uncompressed_size} bytes uncompressed")
        stream, size = get_chunk_data_stream(record, validate_crc=True)
        if size != record.uncompressed_size:
            raise _Damaged(f"it decompresses to {size} bytes, not the {record.uncompressed_size} it claims")
        data = stream.read(size)
        inner: list[McapRecord] = []
        position = 0
        while position < size:
            if size - position < _PREFIX.size:
                raise _Damaged("its last record is cut short")
            inner_opcode, inner_length = _PREFIX.unpack_from(data, position)
            if inner_opcode not in _CHUNK_OPCODES:
                raise _Damaged(f"it holds a {_name(inner_opcode)} record")
            start = position + _PREFIX.size
            if inner_length > size - start:
                raise _Damaged("its last record is cut short")
            inner.append(_parse(inner_opcode, data[start : start + inner_length]))
            position = start + inner_length
        self._admit(inner)
        if self.compression is None:
            self.compression = record.compression
        return _Entry(offset, record, inner)

    def _admit(self, records: list[McapRecord]) -> None:
        """Check references between records, then count them; all or nothing, as a chunk is atomic."""
        schemas = dict(self.schemas)
        channels = dict(self.channels)
        messages: list[Message] = []
        for record in records:
            if isinstance(record, Schema):
                if record.id == 0 or schemas.setdefault(record.id, record) != record:
                    raise _Damaged(f"it redefines schema {record.id}")
            elif isinstance(record, Channel):
                if record.schema_id != 0 and record.schema_id not in schemas:
                    raise _Damaged(
                        f"channel {record.id} refers to schema {record.schema_id}, not defined before"
                    )
                if channels.setdefault(record.id, record) != record:
                    raise _Damaged(f"it redefines channel {record.id}")
            elif isinstance(record, Message):
                if record.channel_id not in channels:
                    raise _Damaged(f"a message refers to channel {record.channel_id}, not defined before")
                messages.append(record)
        self.schemas, self.channels = schemas, channels
        for message in messages:
            self.messages += 1
            self.per_channel[message.channel_id] += 1
            if self.last_log_time_ns is None or message.log_time > self.last_log_time_ns:
                self.last_log_time_ns = message.log_time

    def topic_counts(self) -> dict[str, int]:
        """Messages per topic (channels that share a topic are added up)."""
        counts: Counter[str] = Counter()
        for channel_id, count in self.per_channel.items():
            counts[self.channels[channel_id].topic] += count
        return dict(counts)


def _trailer_error(f: BinaryIO, size: int, summary_start: int) -> str | None:
    """Check the summary section, footer and closing magic after DataEnd; None if they are all valid."""
    footer_at = size - len(MCAP0_MAGIC) - _FOOTER_RECORD_BYTES
    if footer_at < summary_start:
        return (
            f"file ends {size - summary_start} bytes after the data end record, inside the summary or footer"
        )
    f.seek(size - len(MCAP0_MAGIC))
    if f.read(len(MCAP0_MAGIC)) != MCAP0_MAGIC:
        return "the closing magic bytes are missing (file cut short while it was being finished)"
    f.seek(footer_at)
    raw_footer = f.read(_FOOTER_RECORD_BYTES)
    if _PREFIX.unpack_from(raw_footer) != (Opcode.FOOTER, _FOOTER_BODY_BYTES):
        return f"no footer record at offset {footer_at}, just before the closing magic"
    footer = _parse(Opcode.FOOTER, raw_footer[_PREFIX.size :])
    assert isinstance(footer, Footer)
    if footer.summary_start == 0:
        if footer_at != summary_start:
            return f"{footer_at - summary_start} unexpected bytes between the data end record and the footer"
        return "it has no summary section (sealed after the disk filled?), so readers have no index"
    if footer.summary_start != summary_start:
        return f"the footer places the summary at offset {footer.summary_start}, not at {summary_start}"
    f.seek(summary_start)
    section = f.read(footer_at - summary_start)
    if footer.summary_crc != 0:
        crc = zlib.crc32(raw_footer[: _PREFIX.size + 16], zlib.crc32(section))
        if crc != footer.summary_crc:
            return "the summary section does not match its CRC"
    position = 0
    while position < len(section):
        if len(section) - position < _PREFIX.size:
            return f"the summary section ends inside a record at offset {summary_start + position}"
        opcode, length = _PREFIX.unpack_from(section, position)
        start = position + _PREFIX.size
        if opcode not in _SUMMARY_OPCODES or length > len(section) - start:
            return f"the summary section has a damaged record at offset {summary_start + position}"
        try:
            _parse(opcode, section[start : start + length])
        except Exception:  # a summary record that does not decode, whatever the reason, is damaged
            return f"the summary section has a damaged record at offset {summary_start + position}"
        position = start + length
    try:
        f.seek(0)
        make_reader(f).get_summary()
    except Exception as exc:  # the summary must be usable by the library that downstream code reads with
        return f"mcap's reader cannot read the summary: {_describe(exc)}"
    return None


@dataclass(frozen=True)
class _Scan:
    result: ScanResult
    walk: _Walk
    size: int


def _scan(path: Path) -> _Scan:
    with open(path, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        walk = _Walk(f, size)
        for _ in walk.entries():
            pass
        error = walk.error
        if walk.data_end is not None:
            error = _trailer_error(f, size, walk.end_offset + _PREFIX.size + 4)
    result = ScanResult(
        complete=error is None, data_end_offset=walk.end_offset, messages=walk.messages, error=error
    )
    return _Scan(result, walk, size)


def scan(path: str | os.PathLike[str]) -> ScanResult:
    """Check an MCAP file and find where its valid data section ends.

    Never raises on a damaged file; raises OSError only if the path cannot be read.
    """
    return _scan(Path(path)).result


def is_complete(path: str | os.PathLike[str]) -> bool:
    """True if the file is a finished MCAP with a readable summary (a sealed file is not complete)."""
    return scan(path).complete


def seal(path: str | os.PathLike[str], data_end_offset: int) -> None:
    """Make a file valid in place by cutting it at `data_end_offset` and appending DataEnd, Footer and magic.

    For the disk-full path: needs only 50 bytes more than the kept data (usually slack in the file's last
    block). `data_end_offset` must be a record boundary at the end of the data section, such as the writer's
    stream position right after `Writer.flush()`. The result has no summary section (footer summary_start=0);
    mcap's readers then read it linearly, and `recover()` later rewrites it with a summary. Should even the
    append fail, the file is left cut at the record boundary, which `recover()` repairs as well.
    """
    path = Path(path)
    builder = RecordBuilder()
    DataEnd(data_section_crc=0).write(builder)  # 0: no data CRC, as the recorder does not compute one
    Footer(summary_start=0, summary_offset_start=0, summary_crc=0).write(builder)
    trailer = builder.end() + MCAP0_MAGIC
    with open(path, "r+b") as f:
        size = os.fstat(f.fileno()).st_size
        smallest = len(MCAP0_MAGIC) + _PREFIX.size + 8  # magic and a header with two empty strings
        if not smallest <= data_end_offset <= size:
            raise ValueError(f"cannot seal {path} at offset {data_end_offset}: the file has {size} bytes")
        if f.read(len(MCAP0_MAGIC)) != MCAP0_MAGIC:
            raise RecoveryError(f"cannot seal {path}: it is not an MCAP file (no magic bytes at its start)")
        f.truncate(data_end_offset)  # first, so that the space of the cut chunk is free for the trailer
        f.seek(data_end_offset)
        f.write(trailer)
        f.flush()
        os.fsync(f.fileno())


def _replay(source: Path, out: IO[bytes], compression: CompressionType) -> _Walk:
    """Write every valid record of `source`'s data section into a new MCAP on `out`; return the walk."""
    with open(source, "rb") as f:
        walk = _Walk(f, os.fstat(f.fileno()).st_size)
        entries = walk.entries()
        first = next(entries, None)  # the walk yields the header first, or nothing
        if first is None or not isinstance(first.record, Header):
            raise RecoveryError(
                f"{source} changed while it was being recovered; stop its writer and run again"
            )
        writer = Writer(out, chunk_size=_REWRITE_CHUNK_SIZE, compression=compression)
        writer.start(profile=first.record.profile, library=first.record.library)
        # mcap's Writer numbers schemas and channels itself, so the original ids are mapped onto its ids.
        schema_ids: dict[int, int] = {0: 0}
        channel_ids: dict[int, int] = {}
        for entry in entries:
            for record in entry.inner or [entry.record]:
                if isinstance(record, Schema) and record.id not in schema_ids:
                    schema_ids[record.id] = writer.register_schema(record.name, record.encoding, record.data)
                elif isinstance(record, Channel) and record.id not in channel_ids:
                    channel_ids[record.id] = writer.register_channel(
                        record.topic, record.message_encoding, schema_ids[record.schema_id], record.metadata
                    )
                elif isinstance(record, Message):
                    writer.add_message(
                        channel_ids[record.channel_id],
                        log_time=record.log_time,
                        data=record.data,
                        publish_time=record.publish_time,
                        sequence=record.sequence,
                    )
                elif isinstance(record, Metadata):
                    writer.add_metadata(record.name, record.metadata)
                elif isinstance(record, Attachment):
                    writer.add_attachment(
                        record.create_time, record.log_time, record.name, record.media_type, record.data
                    )
            if entry.inner:
                writer.flush()  # keeps the original chunk boundaries
        writer.finish()
    return walk


def _keep_aside(path: Path) -> tuple[Path, bool]:
    """Give the original the name `<name>.truncated[.N]`, never replacing an existing file.

    Returns the new name and whether it is a hard link (the original then also still sits at `path`).
    """
    for attempt in range(1000):
        aside = path.with_name(f"{path.name}.truncated" + (f".{attempt}" if attempt else ""))
        try:
            os.link(path, aside)  # fails if `aside` exists, so there is no check-then-act race
            return aside, True
        except FileExistsError:
            continue
        except OSError:
            # Filesystems without hard links (exFAT drives, some network mounts) get a checked rename.
            if aside.exists():
                continue
            os.rename(path, aside)
            return aside, False
    raise RecoveryError(
        f"cannot keep the original of {path} aside: 1000 .truncated copies exist; remove some"
    )


def recover(path: str | os.PathLike[str]) -> RecoveryReport:
    """Repair an unfinished MCAP episode in place, keeping the damaged original next to it.

    A complete file is left untouched. Otherwise the original is moved to `<name>.mcap.truncated` (a numeric
    suffix is added if that exists) and a new, complete MCAP with the original header, schemas, channels,
    messages, metadata and attachments of the valid prefix is written at `path`. A sealed file (no summary)
    is rewritten with a summary the same way. Raises RecoveryError if nothing can be recovered (empty file,
    not an MCAP, no valid header), if the disk has no room for the repaired copy, or if the file cannot be
    read; in those cases the original stays exactly where and as it was.
    """
    path = Path(path)
    try:
        found = _scan(path)
    except OSError as exc:
        raise RecoveryError(
            f"cannot read {path}: {exc.strerror or exc}; check the path and permissions"
        ) from exc
    walk = found.walk
    if found.result.complete:
        return RecoveryReport(
            path=path,
            original_kept_at=None,
            messages_recovered=walk.messages,
            messages_per_channel=walk.topic_counts(),
            last_log_time_ns=walk.last_log_time_ns,
            bytes_dropped=0,
            already_complete=True,
        )
    if found.size == 0:
        raise RecoveryError(f"{path} is empty: the recorder stopped before writing anything; delete the file")
    if walk.header is None:
        raise RecoveryError(
            f"{path} cannot be recovered ({found.result.error}); it is not an MCAP episode or lost even its "
            "header. It was left untouched: check it is the right file, then delete it"
        )

    temporary: Path | None = None
    aside: Path | None = None
    linked = False
    try:
        with tempfile.NamedTemporaryFile(
            dir=path.parent, prefix=f".{path.name}.", suffix=".recovering", delete=False
        ) as out:
            temporary = Path(out.name)
            replayed = _replay(path, out, _COMPRESSION.get(walk.compression or "zstd", CompressionType.ZSTD))
            out.flush()
            os.fsync(out.fileno())  # the repaired copy must be on disk before it replaces anything
        os.chmod(temporary, os.stat(path).st_mode & 0o7777)
        aside, linked = _keep_aside(path)
        os.replace(temporary, path)
        temporary = None
    except OSError as exc:
        if aside is not None:  # undo the second name so that a failed repair changes nothing
            if linked:
                aside.unlink(missing_ok=True)
            elif not path.exists():
                os.rename(aside, path)
        raise RecoveryError(
            f"could not write the repaired copy of {path}: {exc.strerror or exc}. The original is unchanged; "
            f"free about {found.size // 2**20 + 1} MiB of disk space (or fix permissions) and run again"
        ) from exc
    finally:
        if temporary is not None:
            temporary.unlink(missing_ok=True)
    # Makes the renames durable; some filesystems cannot fsync a directory, and the data itself is synced.
    with contextlib.suppress(OSError):
        fsync_path(path.parent)
    return RecoveryReport(
        path=path,
        original_kept_at=aside,
        messages_recovered=replayed.messages,
        messages_per_channel=replayed.topic_counts(),
        last_log_time_ns=replayed.last_log_time_ns,
        bytes_dropped=0 if replayed.data_end is not None else found.size - replayed.end_offset,
        already_complete=False,
    )

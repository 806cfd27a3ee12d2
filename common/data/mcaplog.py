"""A small MCAP layer: a crash-tolerant writer and a reader that salvages files cut short.

Writing: ``McapWriter`` writes ``NAME.mcap.part`` (zstd chunks) and renames it to
``NAME.mcap`` only once the summary and footer are on disk, so readers and uploaders only
ever see whole ``.mcap`` files. Every ``flush_interval_s`` (checked on each write, no
thread) it closes the open chunk and fsyncs, so a crash loses at most that much data.

Reading: a whole file is read through its summary index. A file without a valid footer
(a crashed recorder, a copy cut short) is walked record by record up to its first
incomplete or damaged record, and every complete chunk before it comes back.
"""

from __future__ import annotations

import heapq
import io
import itertools
import logging
import os
import struct
import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import IO, NamedTuple, Self, TypeVar

import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import Attachment, Channel, Chunk, McapRecord, Message, Metadata, Schema
from mcap.stream_reader import breakup_chunk
from mcap.summary import Summary
from mcap.writer import CompressionType, Writer

_log = logging.getLogger(__name__)
_R = TypeVar("_R")

MAGIC = b"\x89MCAP0\r\n"
_RECORD_HEAD = struct.Struct("<BQ")  # opcode, body length
_U64 = struct.Struct("<Q")
_FOOTER_BYTES = _RECORD_HEAD.size + 20
# A Message record body starts with channel_id (u16) and sequence (u32), then log_time.
_MESSAGE_LOG_TIME_AT = 6
_OPCODES = frozenset(int(op) for op in Opcode)
# Beyond any uint64 log time: "no later chunk".
_NEVER = 1 << 64
# What parsing a damaged or truncated record raises (the MCAP library reads lengths, ids and
# offsets as they are: a damaged one is a lookup, an overflow or a short read there).
_DAMAGE = (
    McapError,
    ValueError,
    struct.error,
    zstandard.ZstdError,
    OverflowError,
    EOFError,
    KeyError,
    IndexError,
)


class DatasetError(Exception):
    """A file that is not a usable MCAP file or dataset; the message names the file."""


class LoggedMessage(NamedTuple):
    topic: str
    schema_name: str  # "" for a schemaless channel
    log_time_ns: int
    data: bytes


@dataclass(frozen=True)
class SchemaSpec:
    name: str
    encoding: str
    data: bytes


@dataclass(frozen=True)
class ChannelInfo:
    topic: str
    message_encoding: str
    schema: SchemaSpec | None
    metadata: Mapping[str, str]


@dataclass(frozen=True)
class AttachmentRecord:
    name: str
    media_type: str
    log_time_ns: int
    create_time_ns: int
    data: bytes


def final_path(path: str | os.PathLike[str]) -> Path:
    """``x`` or ``x.mcap`` -> ``x.mcap``."""
    p = Path(path)
    return p if p.suffix == ".mcap" else p.with_name(p.name + ".mcap")


class McapWriter:
    """Writes one MCAP file through ``NAME.mcap.part``; use as a context manager.

    Leaving the block normally finishes the file and renames it to ``NAME.mcap``; leaving it
    by an exception fsyncs what was written and leaves the ``.part`` (readable like a crash).
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        chunk_size: int = 1 << 20,
        flush_interval_s: float = 2.0,
        overwrite: bool = False,
        library: str = "rangeteach",
    ) -> None:
        if flush_interval_s < 0:
            raise ValueError(f"flush_interval_s must be >= 0, got {flush_interval_s}")
        self.path = final_path(path)
        self.part_path = self.path.with_name(self.path.name + ".part")
        if self.path.exists() and not overwrite:
            raise FileExistsError(f"{self.path} exists (pass overwrite=True to replace it)")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            self._file = open(self.part_path, "wb" if overwrite else "xb")  # noqa: SIM115
        except FileExistsError:
            raise FileExistsError(
                f"{self.part_path} exists: a recording in progress, or a crashed one to salvage "
                "(pass overwrite=True to replace it)"
            ) from None
        try:
            self._writer = Writer(
                self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD
            )
            self._writer.start(profile="", library=library)
        except BaseException:
            self._file.close()
            raise
        self._flush_interval_s = flush_interval_s
        self._last_sync = time.monotonic()
        self._schemas: dict[SchemaSpec, int] = {}
        self._channels: dict[str, tuple[ChannelInfo, int]] = {}
        self._closed = False

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if exc_type is None:
            self.close()
        else:
            self._abandon()

    def channel(
        self,
        topic: str,
        message_encoding: str,
        schema: SchemaSpec | None = None,
        metadata: Mapping[str, str] | None = None,
    ) -> int:
        """Channel id of ``topic``, registering it (and its schema) on first use."""
        info = ChannelInfo(topic, message_encoding, schema, dict(metadata or {}))
        known = self._channels.get(topic)
        if known is not None:
            if known[0] != info:
                raise ValueError(f"topic {topic!r} already registered as {known[0]}")
            return known[1]
        schema_id = 0 if schema is None else self._schema_id(schema)
        channel_id = int(
            self._writer.register_channel(topic, message_encoding, schema_id, dict(info.metadata))
        )
        self._channels[topic] = (info, channel_id)
        return channel_id

    def write(
        self, channel_id: int, log_time_ns: int, data: bytes, publish_time_ns: int | None = None
    ) -> None:
        self._check_open()
        publish = log_time_ns if publish_time_ns is None else publish_time_ns
        self._writer.add_message(channel_id, log_time_ns, data, publish)
        if time.monotonic() - self._last_sync >= self._flush_interval_s:
            self.sync()

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        self._check_open()
        if not all(isinstance(k, str) and isinstance(v, str) for k, v in data.items()):
            raise TypeError(f"metadata {name!r} must map str to str")
        self._writer.add_metadata(name, dict(data))

    def add_attachment(
        self,
        name: str,
        media_type: str,
        data: bytes,
        *,
        log_time_ns: int = 0,
        create_time_ns: int = 0,
    ) -> None:
        self._check_open()
        self._writer.add_attachment(create_time_ns, log_time_ns, name, media_type, data)

    def sync(self) -> None:
        """Close the open chunk and fsync: everything written so far survives a crash."""
        self._check_open()
        self._writer.flush()  # type: ignore[no-untyped-call]  # unannotated in mcap 1.6
        os.fsync(self._file.fileno())
        self._last_sync = time.monotonic()

    def close(self) -> Path:
        """Write summary and footer, then atomically rename ``.part`` -> ``.mcap``."""
        if self._closed:
            return self.path
        self._closed = True
        try:
            self._writer.finish()  # type: ignore[no-untyped-call]  # unannotated in mcap 1.6
            self._file.flush()
            os.fsync(self._file.fileno())
        finally:
            self._file.close()
        os.replace(self.part_path, self.path)
        _fsync_directory(self.path.parent)
        return self.path

    def close_unfinished(self) -> None:
        """Close the file as it stands after a write or fsync of it failed: no summary, no
        sync, no rename, so the ``.part`` reads back like a crash's (up to its last whole
        chunk). After a failed fsync the kernel may have dropped the pages it could not
        write, and a later fsync of the same file can succeed without them: nothing more
        is written to this one."""
        if self._closed:
            return
        self._closed = True
        try:
            self._file.close()  # flushes what Python buffered, if the disk takes it
        except OSError as err:
            _log.warning("%s: closing it after a failed write: %s", self.part_path, err)

    def _abandon(self) -> None:
        if self._closed:
            return
        try:
            self.sync()
        finally:
            self._closed = True
            self._file.close()

    def _schema_id(self, schema: SchemaSpec) -> int:
        if schema not in self._schemas:
            self._schemas[schema] = int(
                self._writer.register_schema(schema.name, schema.encoding, schema.data)
            )
        return self._schemas[schema]

    def _check_open(self) -> None:
        if self._closed:
            raise ValueError(f"{self.part_path}: writer is closed")


def _fsync_directory(directory: Path) -> None:
    """Make a rename durable (POSIX): fsync the directory entry."""
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@dataclass(frozen=True)
class _Span:
    """One record of the data section, located but not yet read."""

    opcode: int
    offset: int  # of the record body
    length: int
    first_log_ns: int  # earliest log time inside (chunks, messages); -1 for other records


class McapLog:
    """Read access to one MCAP file, whole or cut short; use as a context manager.

    ``salvaged`` is True when the file has no valid footer: then only the records before
    the first incomplete or damaged one are read.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self._file: IO[bytes] = open(self.path, "rb")  # noqa: SIM115
        try:
            self._size = os.fstat(self._file.fileno()).st_size
            if self._file.read(len(MAGIC)) != MAGIC:
                raise DatasetError(f"{self.path} is not an MCAP file (no MCAP magic at the start)")
            self._reader, self._summary, self.salvaged = self._open_index()
        except BaseException:
            self._file.close()
            raise
        self._spans: list[_Span] | None = None

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def close(self) -> None:
        self._file.close()

    @property
    def intact_bytes(self) -> int:
        """Bytes up to the end of the last complete record read (the whole file if whole)."""
        if self._summary is not None:
            return self._size
        spans = self._data_spans()
        return spans[-1].offset + spans[-1].length if spans else len(MAGIC)

    def channels(self) -> tuple[ChannelInfo, ...]:
        """All channels; a salvaged file is read through to find them."""
        if self._summary is not None:
            return tuple(
                _channel_info(c, self._summary.schemas) for c in self._summary.channels.values()
            )
        schemas: dict[int, Schema] = {}
        channels: list[ChannelInfo] = []
        for records, _ in self._record_batches(self._data_spans()):
            for record in records:
                if isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Channel):
                    channels.append(_channel_info(record, schemas))
        return tuple(channels)

    def message_counts(self) -> dict[str, int] | None:
        """Messages per topic from the summary's statistics; None when there are none."""
        if self._summary is None or self._summary.statistics is None:
            return None
        counts = dict.fromkeys((c.topic for c in self._summary.channels.values()), 0)
        for channel_id, n in self._summary.statistics.channel_message_counts.items():
            counts[self._summary.channels[channel_id].topic] += n
        return counts

    def messages(
        self, topics: Iterable[str] | None = None, *, skip_damaged: bool = False
    ) -> Iterator[LoggedMessage]:
        """Messages (of ``topics``, or all) in log-time order, ties in file order.

        ``skip_damaged``: walk the data section record by record and skip each record that
        does not parse (a chunk whose bytes went bad on disk: its messages are lost, the
        others are read), where the indexed read ends the whole file with a DatasetError.
        """
        wanted = None if topics is None else frozenset(topics)
        if self._reader is None or skip_damaged:
            yield from self._walked_messages(wanted, skip_damaged=skip_damaged)
            return
        query = None if wanted is None else sorted(wanted)
        with self._damage_is_an_error():
            for schema, channel, message in self._reader.iter_messages(query, log_time_order=True):
                name = "" if schema is None else schema.name
                yield LoggedMessage(channel.topic, name, message.log_time, message.data)

    def metadata(self) -> dict[str, dict[str, str]]:
        """Metadata records by name (a later record of the same name wins)."""
        if self._reader is not None:
            with self._damage_is_an_error():
                return {m.name: dict(m.metadata) for m in self._reader.iter_metadata()}
        found = self._records_of(Opcode.METADATA, Metadata.read)
        return {m.name: dict(m.metadata) for m in found}

    def attachments(self) -> list[AttachmentRecord]:
        if self._reader is not None:
            with self._damage_is_an_error():
                found: Iterable[Attachment] = list(self._reader.iter_attachments())
        else:
            found = self._records_of(Opcode.ATTACHMENT, Attachment.read)
        return [
            AttachmentRecord(a.name, a.media_type, a.log_time, a.create_time, a.data) for a in found
        ]

    @contextmanager
    def _damage_is_an_error(self) -> Iterator[None]:
        """A whole file (its summary and footer intact) whose records are damaged inside:
        a DatasetError naming the file, not the reader library's exception."""
        try:
            yield
        except _DAMAGE as err:
            raise DatasetError(f"{self.path}: damaged record: {err}") from err

    def _open_index(self) -> tuple[SeekingReader | None, Summary | None, bool]:
        """The summary-indexed reader of a whole file, or (None, None, salvaged)."""
        if self._size < 2 * len(MAGIC) + _FOOTER_BYTES:
            return None, None, True
        self._file.seek(-len(MAGIC), io.SEEK_END)
        if self._file.read(len(MAGIC)) != MAGIC:
            return None, None, True
        self._file.seek(0)
        reader = SeekingReader(self._file)
        try:
            summary = reader.get_summary()
        except _DAMAGE:
            return None, None, True
        if summary is None or not summary.chunk_indexes:
            return None, None, False
        return reader, summary, False

    def _data_spans(self) -> list[_Span]:
        if self._spans is None:
            self._spans = _walk_data_section(self._file, self._size)
        return self._spans

    def _record_batches(
        self, spans: list[_Span], *, skip_damaged: bool = False
    ) -> Iterator[tuple[list[McapRecord], int]]:
        """Records of each span in file order, with the earliest log time of any later span.

        Stops with a warning at the first record that does not parse (a torn chunk), or
        skips it with one (``skip_damaged``).
        """
        later_first = _NEVER
        release: list[int] = []  # (len(spans),) earliest log time in any later span
        for span in reversed(spans):
            release.append(later_first)
            if span.first_log_ns >= 0:
                later_first = min(later_first, span.first_log_ns)
        release.reverse()
        for span, release_ns in zip(spans, release, strict=True):
            if span.opcode not in (Opcode.CHUNK, Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE):
                continue
            try:
                records = _parse_span(self._read_body(span), span)
            except _DAMAGE as err:
                how = "skipping" if skip_damaged else "stopping at"
                _log.warning(
                    "%s: %s damaged record at byte %d: %s", self.path, how, span.offset, err
                )
                if skip_damaged:
                    continue
                return
            yield records, release_ns

    def _walked_messages(
        self, topics: frozenset[str] | None, *, skip_damaged: bool = False
    ) -> Iterator[LoggedMessage]:
        # A whole file's summary repeats every schema and channel: a damaged chunk that held
        # them loses only its own messages.
        summary = self._summary
        schemas: dict[int, Schema] = {} if summary is None else dict(summary.schemas)
        channels: dict[int, Channel] = {} if summary is None else dict(summary.channels)
        order = itertools.count()
        heap: list[tuple[int, int, LoggedMessage]] = []
        batches = self._record_batches(self._data_spans(), skip_damaged=skip_damaged)
        for records, release_ns in batches:
            for record in records:
                if isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Channel):
                    channels[record.id] = record
                elif isinstance(record, Message) and record.channel_id in channels:
                    channel = channels[record.channel_id]
                    if topics is not None and channel.topic not in topics:
                        continue
                    schema = schemas.get(channel.schema_id)
                    message = LoggedMessage(
                        channel.topic,
                        "" if schema is None else schema.name,
                        record.log_time,
                        record.data,
                    )
                    heapq.heappush(heap, (record.log_time, next(order), message))
            # Nothing later in the file is older than release_ns: these are in order.
            while heap and heap[0][0] <= release_ns:
                yield heapq.heappop(heap)[2]
        while heap:
            yield heapq.heappop(heap)[2]

    def _records_of(self, opcode: Opcode, read: Callable[[ReadDataStream], _R]) -> list[_R]:
        found: list[_R] = []
        for span in self._data_spans():
            if span.opcode == opcode:
                try:
                    found.append(read(ReadDataStream(io.BytesIO(self._read_body(span)))))
                except _DAMAGE as err:
                    _log.warning(
                        "%s: skipping damaged record at byte %d: %s", self.path, span.offset, err
                    )
        return found

    def _read_body(self, span: _Span) -> bytes:
        self._file.seek(span.offset)
        return self._file.read(span.length)


def _walk_data_section(f: IO[bytes], size: int) -> list[_Span]:
    """Records after the magic up to the data section's end or its first incomplete record."""
    spans: list[_Span] = []
    pos = len(MAGIC)
    while True:
        f.seek(pos)
        head = f.read(_RECORD_HEAD.size)
        if len(head) < _RECORD_HEAD.size:
            return spans
        opcode, length = _RECORD_HEAD.unpack(head)
        body = pos + _RECORD_HEAD.size
        if opcode not in _OPCODES or body + length > size:
            return spans
        if opcode in (Opcode.DATA_END, Opcode.FOOTER):
            return spans
        spans.append(_Span(opcode, body, length, _first_log_time(f, opcode, body, length)))
        pos = body + length


def _first_log_time(f: IO[bytes], opcode: int, body: int, length: int) -> int:
    if opcode == Opcode.CHUNK and length >= _U64.size:
        at = body  # a Chunk body starts with message_start_time
    elif opcode == Opcode.MESSAGE and length >= _MESSAGE_LOG_TIME_AT + _U64.size:
        at = body + _MESSAGE_LOG_TIME_AT
    else:
        return -1
    f.seek(at)
    (log_time,) = _U64.unpack(f.read(_U64.size))
    return int(log_time)


def _parse_span(body: bytes, span: _Span) -> list[McapRecord]:
    stream = ReadDataStream(io.BytesIO(body))
    if span.opcode == Opcode.CHUNK:
        return list(breakup_chunk(Chunk.read(stream), validate_crc=True))
    if span.opcode == Opcode.MESSAGE:
        return [Message.read(stream, span.length)]
    if span.opcode == Opcode.SCHEMA:
        return [Schema.read(stream)]
    return [Channel.read(stream)]


def _channel_info(channel: Channel, schemas: Mapping[int, Schema]) -> ChannelInfo:
    schema = schemas.get(channel.schema_id)
    spec = None if schema is None else SchemaSpec(schema.name, schema.encoding, schema.data)
    return ChannelInfo(channel.topic, channel.message_encoding, spec, dict(channel.metadata))


def iter_messages(
    path: str | os.PathLike[str],
    topics: Iterable[str] | None = None,
    *,
    skip_damaged: bool = False,
) -> Iterator[LoggedMessage]:
    """(topic, schema_name, log_time_ns, data) in log-time order; salvages a cut file.

    Salvaging logs a warning (it never raises); a file that is not MCAP raises DatasetError,
    and so does a whole file whose records are damaged inside, unless ``skip_damaged``
    (``McapLog.messages``).
    """
    with McapLog(path) as log:
        if log.salvaged:
            _log.warning(
                "%s has no valid footer (not closed, or cut short): reading its first %d "
                "intact bytes",
                log.path,
                log.intact_bytes,
            )
        yield from log.messages(topics, skip_damaged=skip_damaged)


def read_metadata(path: str | os.PathLike[str]) -> dict[str, dict[str, str]]:
    """Metadata records by name; from a cut file, those before the cut."""
    with McapLog(path) as log:
        return log.metadata()


def read_attachments(path: str | os.PathLike[str]) -> list[AttachmentRecord]:
    """Attachments; from a cut file, those before the cut."""
    with McapLog(path) as log:
        return log.attachments()

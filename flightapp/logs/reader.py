"""Reading side of the flight log: iterate, inspect and repair MCAP files, finalised or not.

A process killed mid-flight leaves an MCAP file without summary or footer, possibly ending in
the middle of a record. We read it sequentially, framing each top-level record ourselves: a
record is used only if all of its bytes are present and a chunk only if its CRC matches, so
reading stops cleanly at the last complete chunk. (mcap's own ``StreamReader`` also stops
there, but raises EndOfFile, struct.error or an lz4 RuntimeError depending on where the cut
falls; one explicit rule is easier to trust, and it gives the byte offset for the note.)
"""

from __future__ import annotations

import io
import json
import os
import struct
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO, NamedTuple

from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import (
    Attachment,
    Channel,
    Chunk,
    DataEnd,
    Footer,
    Header,
    McapRecord,
    Message,
    Metadata,
    Schema,
)
from mcap.stream_reader import breakup_chunk
from mcap.well_known import MessageEncoding
from mcap.writer import Writer
from mcap_protobuf.decoder import DecoderFactory

from flightapp.logs.schema import EventKind, Topics
from flightapp.logs.writer import COMPRESSION

__all__ = [
    "LogInfo",
    "LoggedEvent",
    "LoggedMessage",
    "NotMcapError",
    "inspect",
    "read_events",
    "read_messages",
    "repair",
]

MAGIC = b"\x89MCAP0\r\n"
_RECORD_LIMIT = 1 << 30  # a larger length field means garbage, not a real record


class NotMcapError(ValueError):
    """The file is not an MCAP file."""


class LoggedMessage(NamedTuple):
    """One decoded message: JSON channels give a dict, protobuf channels a foxglove message."""

    topic: str
    log_time_ns: int
    data: Any  # dict | protobuf message | bytes (unknown encodings)


class LoggedEvent(NamedTuple):
    """One event from ``/event``: its kind (an EventKind, or the string a newer app wrote) and fields."""

    log_time_ns: int
    kind: EventKind | str
    level: str
    text: str
    fields: dict[str, Any]

    @classmethod
    def from_message(cls, log_time_ns: int, data: dict[str, Any]) -> LoggedEvent:
        """The event in one decoded ``/event`` message."""
        fields = dict(data)
        kind = str(fields.pop("kind", ""))
        level, text = str(fields.pop("level", "INFO")), str(fields.pop("text", ""))
        try:
            typed: EventKind | str = EventKind(kind)
        except ValueError:  # a kind this version does not know: kept as written
            typed = kind
        return cls(log_time_ns, typed, level, text, fields)


@dataclass(frozen=True)
class LogInfo:
    """What a log file holds and whether it was closed properly."""

    finalised: bool
    message_count: int
    topics: dict[str, int]
    start_ns: int | None
    end_ns: int | None
    truncated_note: str | None = None


@dataclass
class _Scan:
    """Side results of a sequential scan."""

    header: Header | None = None
    finalised: bool = False
    note: str | None = None
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)


def _parse(opcode: int, body: bytes) -> McapRecord | None:
    """Parse one complete top-level record body; None for records we do not need (indexes...)."""
    stream = ReadDataStream(io.BytesIO(body))
    if opcode == Opcode.MESSAGE:
        return Message.read(stream, len(body))
    if opcode == Opcode.CHUNK:
        return Chunk.read(stream)
    if opcode == Opcode.SCHEMA:
        return Schema.read(stream)
    if opcode == Opcode.CHANNEL:
        return Channel.read(stream)
    if opcode == Opcode.HEADER:
        return Header.read(stream)
    if opcode == Opcode.METADATA:
        return Metadata.read(stream)
    if opcode == Opcode.ATTACHMENT:
        return Attachment.read(stream)
    if opcode == Opcode.DATA_END:
        return DataEnd.read(stream)
    if opcode == Opcode.FOOTER:
        return Footer.read(stream)
    return None


def _records(f: BinaryIO, path: Path, scan: _Scan) -> Iterator[McapRecord]:
    """Yield Header/Schema/Channel/Message/Metadata/Attachment records in file order.

    Chunks are expanded. Stops without raising at the footer (``scan.finalised``) or at the
    first incomplete/corrupt record (``scan.note`` says where).
    """
    magic = f.read(len(MAGIC))
    if magic != MAGIC:
        what = "is empty" if not magic else "does not start with the MCAP magic bytes"
        raise NotMcapError(f"{path} is not an MCAP file: it {what}")
    offset = len(MAGIC)
    saw_data_end = False
    while True:
        head = f.read(9)
        if not head:
            scan.note = (
                "file ends in the summary section (writer stopped while closing)"
                if saw_data_end
                else "file ends without summary/footer (writer was killed or crashed)"
            )
            return
        if len(head) < 9:
            scan.note = f"file ends mid-record at byte {offset} (writer was killed or crashed)"
            return
        opcode, length = struct.unpack("<BQ", head)
        if length > _RECORD_LIMIT:
            scan.note = f"corrupt record length {length} at byte {offset}; data after it ignored"
            return
        body = f.read(length)
        if len(body) < length:
            scan.note = f"file ends mid-record at byte {offset} (writer was killed or crashed)"
            return
        try:
            record = _parse(opcode, body)
            chunk_records = (
                breakup_chunk(record, validate_crc=True) if isinstance(record, Chunk) else None
            )
        except (McapError, ValueError, RuntimeError, struct.error, UnicodeDecodeError) as e:
            # RuntimeError: lz4 on bad data; ValueError covers CRCValidationError.
            scan.note = f"corrupt record at byte {offset} ({e}); data after it ignored"
            return
        offset += 9 + length
        if isinstance(record, Header):
            scan.header = record
        elif isinstance(record, DataEnd):
            saw_data_end = True
        elif isinstance(record, Footer):
            scan.finalised = f.read(len(MAGIC)) == MAGIC
            if not scan.finalised:
                scan.note = "footer present but trailing magic missing (file cut at the very end)"
            return
        for rec in chunk_records if chunk_records is not None else [record]:
            if isinstance(rec, Schema):
                scan.schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                scan.channels[rec.id] = rec
            if rec is not None:
                yield rec


def _open(path: Path | str) -> BinaryIO:
    return open(path, "rb")


def read_messages(path: Path | str, topics: Iterable[str] | None = None) -> Iterator[LoggedMessage]:
    """Yield decoded messages in file order, also from a truncated (unfinalised) file.

    Reading stops quietly at the last complete chunk; use :func:`inspect` to learn whether the
    file was finalised. Raises NotMcapError if the file is not MCAP.
    """
    path = Path(path)
    wanted = set(topics) if topics is not None else None
    factory = DecoderFactory()
    decoders: dict[int, Any] = {}
    scan = _Scan()
    with _open(path) as f:
        for rec in _records(f, path, scan):
            if not isinstance(rec, Message):
                continue
            channel = scan.channels.get(rec.channel_id)
            if channel is None:
                continue  # message before its channel: not produced by our writer; skip
            if wanted is not None and channel.topic not in wanted:
                continue
            yield LoggedMessage(channel.topic, rec.log_time, _decode(channel, scan, rec, factory, decoders))


def read_events(path: Path | str) -> Iterator[LoggedEvent]:
    """Yield the typed events in file order. A log written before events had kinds has no ``/event``
    topic and yields none (its ``/events`` lines are for people, not for counting)."""
    for m in read_messages(path, [Topics.EVENT]):
        if isinstance(m.data, dict):
            yield LoggedEvent.from_message(m.log_time_ns, m.data)


def _decode(
    channel: Channel, scan: _Scan, msg: Message, factory: DecoderFactory, cache: dict[int, Any]
) -> Any:
    if channel.message_encoding == MessageEncoding.JSON:
        return json.loads(msg.data)
    if channel.message_encoding == MessageEncoding.Protobuf:
        decoder = cache.get(channel.id)
        if decoder is None:
            decoder = factory.decoder_for(channel.message_encoding, scan.schemas.get(channel.schema_id))
            cache[channel.id] = decoder
        if decoder is not None:
            return decoder(msg.data)
    return msg.data


def inspect(path: Path | str) -> LogInfo:
    """Summarise a log: finalised?, message counts per topic, time range. Never raises on truncation."""
    path = Path(path)
    info = _inspect_summary(path)
    if info is not None:
        return info
    scan = _Scan()
    topics: dict[str, int] = {}
    count = 0
    start: int | None = None
    end: int | None = None
    with _open(path) as f:
        for rec in _records(f, path, scan):
            if isinstance(rec, Message) and rec.channel_id in scan.channels:
                topic = scan.channels[rec.channel_id].topic
                topics[topic] = topics.get(topic, 0) + 1
                count += 1
                start = rec.log_time if start is None else min(start, rec.log_time)
                end = rec.log_time if end is None else max(end, rec.log_time)
    return LogInfo(scan.finalised, count, topics, start, end, None if scan.finalised else scan.note)


def _inspect_summary(path: Path) -> LogInfo | None:
    """Fast path for a finalised file: read statistics from the summary. None if unusable."""
    with _open(path) as f:
        if f.read(len(MAGIC)) != MAGIC:
            raise NotMcapError(f"{path} is not an MCAP file: it does not start with the MCAP magic bytes")
        f.seek(-len(MAGIC), os.SEEK_END)
        if f.tell() < len(MAGIC) or f.read(len(MAGIC)) != MAGIC:
            return None
        f.seek(0)
        try:
            summary = make_reader(f).get_summary()
        except (McapError, ValueError, struct.error, OSError):
            return None  # e.g. truncated exactly after a magic-like byte run: scan instead
    if summary is None or summary.statistics is None:
        return None
    stats = summary.statistics
    topics: dict[str, int] = {}
    for cid, n in stats.channel_message_counts.items():
        channel = summary.channels.get(cid)
        if channel is not None:
            topics[channel.topic] = topics.get(channel.topic, 0) + n
    empty = stats.message_count == 0
    return LogInfo(
        finalised=True,
        message_count=stats.message_count,
        topics=topics,
        start_ns=None if empty else stats.message_start_time,
        end_ns=None if empty else stats.message_end_time,
    )


def repair(src: Path | str, dst: Path | str) -> LogInfo:
    """Rewrite ``src`` (e.g. truncated by a kill) into a finalised, indexed MCAP file at ``dst``.

    Everything readable up to the last complete chunk is kept (schemas, channels, messages with
    their original times, metadata, attachments). ``dst`` is written via a temporary file and
    renamed, so a failed repair never leaves a half-written ``dst``. Returns ``inspect(dst)``.
    """
    src, dst = Path(src), Path(dst)
    if src.resolve() == dst.resolve():
        raise ValueError(f"repair output must differ from its input: {src}")
    tmp = dst.with_name(dst.name + ".partial")
    scan = _Scan()
    schema_ids: dict[int, int] = {}  # source id -> new id
    channel_ids: dict[int, int] = {}
    try:
        with _open(src) as f, open(tmp, "wb") as out:
            writer = Writer(out, compression=COMPRESSION)
            started = False
            for rec in _records(f, src, scan):
                if not started:
                    header = scan.header or Header(profile="", library="")
                    writer.start(profile=header.profile, library=header.library or "flightapp")
                    started = True
                if isinstance(rec, Channel) and rec.id not in channel_ids:
                    new_schema = 0
                    if rec.schema_id != 0:
                        if rec.schema_id not in schema_ids:
                            s = scan.schemas.get(rec.schema_id)
                            if s is None:
                                continue  # channel without its schema: unreadable, drop
                            schema_ids[rec.schema_id] = writer.register_schema(s.name, s.encoding, s.data)
                        new_schema = schema_ids[rec.schema_id]
                    channel_ids[rec.id] = writer.register_channel(
                        rec.topic, rec.message_encoding, new_schema, dict(rec.metadata)
                    )
                elif isinstance(rec, Message) and rec.channel_id in channel_ids:
                    writer.add_message(
                        channel_ids[rec.channel_id], rec.log_time, rec.data, rec.publish_time, rec.sequence
                    )
                elif isinstance(rec, Metadata):
                    writer.add_metadata(rec.name, dict(rec.metadata))
                elif isinstance(rec, Attachment):
                    writer.add_attachment(rec.create_time, rec.log_time, rec.name, rec.media_type, rec.data)
            if not started:
                writer.start(profile="", library="flightapp")
            writer.finish()
        os.replace(tmp, dst)
    finally:
        tmp.unlink(missing_ok=True)
    return inspect(dst)

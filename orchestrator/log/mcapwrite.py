"""A small MCAP writer: chunked, indexed, with a fast path for many messages at one time.

What it writes (MCAP major version 0, https://mcap.dev/spec)
------------------------------------------------------------
``magic, Header, data section, Data End, summary section, summary offsets, Footer, magic``:

- data section: Metadata and Attachment records are written where they are added (outside
  chunks); Schema, Channel and Message records go into the open chunk. :meth:`close_chunk`
  writes the chunk (zstd, lz4 or uncompressed, with the CRC-32 of its uncompressed
  records) followed by one Message Index record per channel that has messages in it. A chunk
  without messages is not written: its schemas and channels move to the next chunk.
  Closing is two steps, :meth:`seal_chunk` (detach the open chunk) and :meth:`write_chunk`
  (compress, index, write), so that the second can run in another thread while messages
  go into the next chunk (zstd, CRC-32 and file writes release the GIL; lz4 does not).
- Data End carries the CRC-32 of every byte before it (leading magic included).
- summary section, one group per record type: every Schema, every Channel, Statistics,
  the Chunk Indexes, the Attachment Indexes and the Metadata Indexes, then one Summary
  Offset per group; the Footer's CRC covers the summary section and the Footer's fields
  before it.

Records are built with precompiled :class:`struct.Struct` formats; :meth:`add_messages` lays
out a whole batch of messages sharing log time, publish time and sequence (one step of a
run) with a constant number of Python operations, the per-message work happening inside
``map``, ``zip`` and ``bytes.join``; the message indexes and per-channel counts are built
from the batches when the chunk is written (numpy groups the entries by channel). The
output is byte for byte what the ``mcap`` package's ``Writer`` produces for the same calls
(chunking on, every index on, data CRCs on; ``tests/test_mcaplog.py`` checks it).

Offsets are counted from the first byte this writer writes: give it a stream at the start
of a file.
"""

from __future__ import annotations

import os
import struct
import zlib
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from itertools import accumulate, chain, repeat
from operator import add
from typing import Any, BinaryIO

import numpy as np

__all__ = ["MAGIC", "COMPRESSIONS", "McapWriter", "SealedChunk"]

MAGIC = b"\x89MCAP0\r\n"
COMPRESSIONS = ("zstd", "lz4", "none")

_HEADER, _FOOTER, _SCHEMA, _CHANNEL, _MESSAGE, _CHUNK, _MESSAGE_INDEX = range(1, 8)
_CHUNK_INDEX, _ATTACHMENT, _ATTACHMENT_INDEX, _STATISTICS, _METADATA = range(8, 13)
_METADATA_INDEX, _SUMMARY_OFFSET, _DATA_END = range(13, 16)

_U32 = struct.Struct("<I").pack
_U64 = struct.Struct("<Q").pack
_RECORD = struct.Struct("<BQ").pack  # opcode, content length
# opcode, length, then the message content before the data: channel id, sequence, log
# time, publish time
_MESSAGE_FRAMING = struct.Struct("<BQHIQQ").pack
_MESSAGE_FIXED = 2 + 4 + 8 + 8


def _native_log() -> Any:
    """The compiled log helpers (orchestrator/log/_logfast.c: ``frame`` for this writer, ``fill``
    for McapLogger's step payloads), or None: not built, or turned off with
    ``BIPFORM_NATIVE_LOG=0``. They give the same bytes as the Python paths."""
    if os.environ.get("BIPFORM_NATIVE_LOG", "1") == "0":
        return None
    try:
        from . import _logfast  # type: ignore[attr-defined]
    except ImportError:
        return None
    return _logfast


NATIVE_LOG = _native_log()
_FRAME: Callable[..., tuple[bytes, list[int]] | None] | None = (
    None if NATIVE_LOG is None else NATIVE_LOG.frame
)
_INDEX_HEAD = struct.Struct("<BQHI").pack  # opcode, length, channel id, entries' byte length
_CHUNK_HEAD = struct.Struct("<QQQI").pack  # start time, end time, uncompressed size, crc
_CHUNK_INDEX_HEAD = struct.Struct("<QQQQ").pack  # start, end time, chunk offset, length
_U16_U64 = struct.Struct("<HQ").pack
_STATISTICS_HEAD = struct.Struct("<QHIIIIQQ").pack
_SUMMARY_OFFSET_BODY = struct.Struct("<BQQ").pack
_FOOTER_HEAD = struct.Struct("<BQQQ").pack  # opcode, length, summary start, offsets start


def _record(opcode: int, content: bytes) -> bytes:
    return _RECORD(opcode, len(content)) + content


def _string(text: str) -> bytes:
    raw = text.encode("utf-8")
    return _U32(len(raw)) + raw


def _string_map(items: Mapping[str, str]) -> bytes:
    body = b"".join(_string(k) + _string(v) for k, v in items.items())
    return _U32(len(body)) + body


def _id_map(items: Mapping[int, int]) -> bytes:
    """A ``Map<uint16, uint64>`` (channel id -> offset or count)."""
    return _U32(10 * len(items)) + b"".join(map(_U16_U64, items.keys(), items.values()))


def _message_indexes(
    batches: Sequence[tuple[tuple[int, ...], list[int], int]], channels: list[int], at: int
) -> tuple[bytes, dict[int, int]]:
    """The Message Index records of a chunk, to be written from file offset ``at``: one per
    channel, in the order of the channels' first messages; and their file offsets."""
    ids = np.asarray(channels, dtype=np.int64)
    order = np.argsort(ids, kind="stable")  # by channel, file order within a channel
    entries = np.empty((ids.size, 2), dtype="<u8")  # (log time, offset in the chunk)
    entries[:, 0] = list(chain.from_iterable(repeat(t, len(c)) for c, _, t in batches))
    entries[:, 1] = list(chain.from_iterable(starts for _, starts, _ in batches))
    entries = entries[order]
    unique, firsts, counts = np.unique(ids[order], return_index=True, return_counts=True)
    out = bytearray()
    offsets: dict[int, int] = {}
    for j in np.argsort(order[firsts]).tolist():
        cid, first, count = int(unique[j]), int(firsts[j]), int(counts[j])
        offsets[cid] = at + len(out)
        out += _INDEX_HEAD(_MESSAGE_INDEX, 6 + 16 * count, cid, 16 * count)
        out += entries[first : first + count].tobytes()
    return bytes(out), offsets


def _compressor(compression: str) -> Callable[[bytearray], bytes]:
    if compression == "zstd":
        import zstandard

        return zstandard.ZstdCompressor(level=3).compress  # zstandard.compress's level
    if compression == "lz4":
        import lz4.frame

        return lz4.frame.compress  # type: ignore[no-any-return]
    return bytes


@dataclass(frozen=True)
class SealedChunk:
    """A chunk detached from the writer by :meth:`McapWriter.seal_chunk`, not yet written.

    ``batches`` holds one (channel ids, record offsets in ``records``, log time) per
    :meth:`McapWriter.add_messages` call.
    """

    records: bytearray
    start_time: int
    end_time: int
    batches: list[tuple[tuple[int, ...], list[int], int]]


class McapWriter:
    """Write one MCAP file to ``stream`` (a binary file object positioned at its start).

    Call :meth:`start` first and :meth:`finish` last; in between, register schemas and
    channels (ids are 1, 2, ... in registration order), add messages, metadata and
    attachments, and close the chunk whenever the caller wants it on disk (chunks are
    never closed implicitly, so the caller decides where chunk boundaries fall). The writer
    only calls ``stream.write``; flushing and syncing the file are the caller's.

    Threads: :meth:`write_chunk` may run in one other thread while this one keeps adding
    messages (and sealing chunks, written in sealing order); nothing else may write
    (metadata, attachments, :meth:`finish`) until those writes are done.

    Parameters
    ----------
    stream : where the bytes go.
    compression : chunk compression, ``"zstd"``, ``"lz4"`` or ``"none"``.
    message_index : write Message Index records after each chunk (and their offsets in the
        Chunk Index); without them readers that seek fall back to reading whole chunks.
    tap : called with the bytes of every record written outside chunks (Header, Metadata,
        Attachment), as it is written; the bytes written stay the same. With
        :attr:`open_records` it lets a sealer (``seal.py``) see every record in file order.
    """

    def __init__(
        self,
        stream: BinaryIO,
        *,
        compression: str = "zstd",
        message_index: bool = True,
        tap: Callable[[bytes], None] | None = None,
    ) -> None:
        if compression not in COMPRESSIONS:
            raise ValueError(f"compression: expected one of {COMPRESSIONS}, got {compression!r}")
        self._stream = stream
        self._compression = "" if compression == "none" else compression
        self._compress = _compressor(compression)
        self._message_index = message_index
        self._tap = tap
        self._started = False
        self._finished = False
        self.position = 0
        """Bytes written so far (the offset of the next record)."""
        self._data_crc = 0
        # the open chunk
        self._chunk = bytearray()
        self._chunk_messages = 0
        self._chunk_start = 0
        self._chunk_end = 0
        self._batches: list[tuple[tuple[int, ...], list[int], int]] = []
        # the summary
        self._schemas: list[bytes] = []
        self._channels: list[bytes] = []
        self._chunk_indexes: list[bytes] = []
        self._attachment_indexes: list[bytes] = []
        self._metadata_indexes: list[bytes] = []
        self._counts: Counter[int] = Counter()
        self._message_count = 0
        self._start_time = 0
        self._end_time = 0

    @property
    def finished(self) -> bool:
        return self._finished

    @property
    def open_messages(self) -> int:
        """Messages in the open chunk."""
        return self._chunk_messages

    @property
    def open_records(self) -> bytes:
        """A copy of the open chunk's records (uncompressed), in order."""
        return bytes(self._chunk)

    def _write_record(self, rec: bytes) -> None:
        """Write a record outside chunks (and show it to the tap)."""
        self._write(rec)
        if self._tap is not None:
            self._tap(rec)

    def _write(self, data: bytes) -> None:
        self._stream.write(data)
        self.position += len(data)
        self._data_crc = zlib.crc32(data, self._data_crc)

    def _check_open(self) -> None:
        if not self._started:
            raise ValueError("MCAP writer: start() has not been called")
        if self._finished:
            raise ValueError("MCAP writer: already finished")

    # -- records ------------------------------------------------------------------------
    def start(self, profile: str = "", library: str = "") -> None:
        """Write the magic and the Header record."""
        if self._started:
            raise ValueError("MCAP writer: start() called twice")
        self._started = True
        self._write(MAGIC)
        self._write_record(_record(_HEADER, _string(profile) + _string(library)))

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        """Add a Schema record (to the open chunk and the summary); returns its id."""
        self._check_open()
        sid = len(self._schemas) + 1
        rec = _record(
            _SCHEMA,
            struct.pack("<H", sid) + _string(name) + _string(encoding) + _U32(len(data)) + data,
        )
        self._schemas.append(rec)
        self._chunk += rec
        return sid

    def register_channel(
        self,
        topic: str,
        message_encoding: str,
        schema_id: int,
        metadata: Mapping[str, str] | None = None,
    ) -> int:
        """Add a Channel record (to the open chunk and the summary); returns its id."""
        self._check_open()
        if not 0 <= schema_id <= len(self._schemas):
            raise ValueError(f"MCAP writer: channel {topic!r}: unknown schema id {schema_id}")
        cid = len(self._channels) + 1
        rec = _record(
            _CHANNEL,
            struct.pack("<HH", cid, schema_id)
            + _string(topic)
            + _string(message_encoding)
            + _string_map(metadata or {}),
        )
        self._channels.append(rec)
        self._chunk += rec
        return cid

    def add_message(
        self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int = 0
    ) -> None:
        """Add one Message record to the open chunk."""
        self.add_messages((channel_id,), (data,), log_time, publish_time, sequence)

    def add_messages(
        self,
        channel_ids: Sequence[int],
        payloads: Sequence[bytes],
        log_time: int,
        publish_time: int,
        sequence: int,
    ) -> None:
        """Add one Message record per (channel id, payload), all with the same times and
        sequence, to the open chunk, in the given order."""
        self._check_open()
        n = len(payloads)
        if len(channel_ids) != n:
            raise ValueError(f"MCAP writer: {len(channel_ids)} channel ids for {n} messages")
        if not n:
            return
        chunk = self._chunk
        framed = (
            None
            if _FRAME is None
            else _FRAME(channel_ids, payloads, sequence, log_time, publish_time, len(chunk))
        )
        if framed is not None:
            block, starts = framed
            chunk += block
        else:
            lengths = list(map(add, map(len, payloads), repeat(_MESSAGE_FIXED, n)))
            records: list[bytes] = [b""] * (2 * n)  # (framing, payload) per message
            records[0::2] = map(
                _MESSAGE_FRAMING,
                repeat(_MESSAGE, n),
                lengths,
                channel_ids,
                repeat(sequence, n),
                repeat(log_time, n),
                repeat(publish_time, n),
            )
            records[1::2] = payloads
            # record starts: each record is its content plus opcode and length (9 bytes)
            starts = list(accumulate(map(add, lengths, repeat(9, n)), initial=len(chunk)))
            starts.pop()
            chunk += b"".join(records)
        self._batches.append((tuple(channel_ids), starts, log_time))
        if self._chunk_messages:
            self._chunk_start = min(self._chunk_start, log_time)
            self._chunk_end = max(self._chunk_end, log_time)
        else:
            self._chunk_start = self._chunk_end = log_time
        self._chunk_messages += n
        if self._message_count:
            self._start_time = min(self._start_time, log_time)
            self._end_time = max(self._end_time, log_time)
        else:
            self._start_time = self._end_time = log_time
        self._message_count += n

    def add_metadata(self, name: str, metadata: Mapping[str, str]) -> None:
        """Write a Metadata record now (outside the open chunk, which stays open)."""
        self._check_open()
        rec = _record(_METADATA, _string(name) + _string_map(metadata))
        self._metadata_indexes.append(
            _record(_METADATA_INDEX, struct.pack("<QQ", self.position, len(rec)) + _string(name))
        )
        self._write_record(rec)

    def add_attachment(
        self,
        name: str,
        media_type: str,
        data: bytes,
        *,
        log_time: int = 0,
        create_time: int = 0,
    ) -> None:
        """Write an Attachment record (with its CRC) now, outside the open chunk."""
        self._check_open()
        fields = (
            struct.pack("<QQ", log_time, create_time)
            + _string(name)
            + _string(media_type)
            + _U64(len(data))
            + data
        )
        rec = _record(_ATTACHMENT, fields + _U32(zlib.crc32(fields)))
        self._attachment_indexes.append(
            _record(
                _ATTACHMENT_INDEX,
                struct.pack("<QQQQQ", self.position, len(rec), log_time, create_time, len(data))
                + _string(name)
                + _string(media_type),
            )
        )
        self._write_record(rec)

    def close_chunk(self) -> bool:
        """Write the open chunk and its message indexes, if it holds messages.

        Returns whether a chunk was written. Schema and Channel records of a chunk without
        messages stay for the next one.
        """
        sealed = self.seal_chunk()
        if sealed is not None:
            self.write_chunk(sealed)
        return sealed is not None

    def seal_chunk(self) -> SealedChunk | None:
        """Detach the open chunk (None if it has no messages) and start a new one."""
        self._check_open()
        if not self._chunk_messages:
            return None
        sealed = SealedChunk(self._chunk, self._chunk_start, self._chunk_end, self._batches)
        self._chunk = bytearray()
        self._chunk_messages = 0
        self._batches = []
        return sealed

    def write_chunk(self, chunk: SealedChunk) -> None:
        """Write a sealed chunk, then its message indexes (chunks in sealing order)."""
        self._check_open()
        raw = chunk.records
        packed = self._compress(raw)
        channels = list(chain.from_iterable(ids for ids, _, _ in chunk.batches))
        self._counts.update(channels)
        record = _record(
            _CHUNK,
            _CHUNK_HEAD(chunk.start_time, chunk.end_time, len(raw), zlib.crc32(raw))
            + _string(self._compression)
            + _U64(len(packed))
            + packed,
        )
        offset = self.position
        indexes = b""
        index_offsets: dict[int, int] = {}
        if self._message_index:
            indexes, index_offsets = _message_indexes(chunk.batches, channels, offset + len(record))
        self._write(record + indexes)
        self._chunk_indexes.append(
            _record(
                _CHUNK_INDEX,
                _CHUNK_INDEX_HEAD(chunk.start_time, chunk.end_time, offset, len(record))
                + _id_map(index_offsets)
                + _U64(len(indexes))
                + _string(self._compression)
                + struct.pack("<QQ", len(packed), len(raw)),
            )
        )

    def finish(self) -> None:
        """Close the chunk; write Data End, the summary, the summary offsets, the footer."""
        self._check_open()
        self.close_chunk()
        self._write(_record(_DATA_END, _U32(self._data_crc)))
        self._finished = True
        start = self.position
        statistics = _record(
            _STATISTICS,
            _STATISTICS_HEAD(
                self._message_count,
                len(self._schemas),
                len(self._channels),
                len(self._attachment_indexes),
                len(self._metadata_indexes),
                len(self._chunk_indexes),
                self._start_time,
                self._end_time,
            )
            + _id_map(self._counts),
        )
        summary = bytearray()
        groups = []
        for opcode, records in (
            (_SCHEMA, self._schemas),
            (_CHANNEL, self._channels),
            (_STATISTICS, [statistics]),
            (_CHUNK_INDEX, self._chunk_indexes),
            (_ATTACHMENT_INDEX, self._attachment_indexes),
            (_METADATA_INDEX, self._metadata_indexes),
        ):
            group = b"".join(records)
            groups.append(
                _record(
                    _SUMMARY_OFFSET, _SUMMARY_OFFSET_BODY(opcode, start + len(summary), len(group))
                )
            )
            summary += group
        offsets_start = start + len(summary)
        summary += b"".join(groups)
        footer = _FOOTER_HEAD(_FOOTER, 20, start, offsets_start)
        crc = zlib.crc32(footer, zlib.crc32(summary))
        tail = bytes(summary) + footer + _U32(crc) + MAGIC
        self._stream.write(tail)
        self.position += len(tail)

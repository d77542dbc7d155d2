"""Byte-level edits of MCAP logs for the sealed-log tests: what an attacker with the file (and
without the run's key) can do.

:func:`explode` splits a log into its data-section records, every chunk as the list of its
uncompressed records; :func:`implode` writes such a list back as a readable MCAP file (each
chunk compressed again as it was, with its CRC recomputed; no message indexes, no summary,
Data End CRC 0 = "not computed"), so an edit of a record leaves a file that ``read_log`` reads
without a problem: only the seal can tell.
"""

from __future__ import annotations

import json
import struct
import zlib
from dataclasses import dataclass, field

import numpy as np
from bipform.orchestrator.log.mcaplog import scan_records
from bipform.orchestrator.log.mcapwrite import MAGIC
from bipform.orchestrator.log.seal import SEAL_TOPIC, _chunk_records, _framed

MESSAGE, CHUNK, MESSAGE_INDEX, DATA_END = 0x05, 0x06, 0x07, 0x0F


@dataclass
class Chunk:
    compression: str
    records: list[bytes] = field(default_factory=list)


Item = bytes | Chunk


def explode(data: bytes) -> list[Item]:
    """The data section: top-level records (bytes) and chunks (their records); no indexes."""
    top, _, _ = scan_records(data)
    out: list[Item] = []
    for opcode, start, end in top:
        if opcode == DATA_END:
            break
        if opcode == MESSAGE_INDEX:
            continue
        rec = data[start:end]
        if opcode != CHUNK:
            out.append(rec)
            continue
        (clen,) = struct.unpack_from("<I", rec, 9 + 28)
        compression = rec[9 + 32 : 9 + 32 + clen].decode()
        raw = _chunk_records(rec, "chunk")
        out.append(Chunk(compression, [r for _, r, _ in _framed(raw, "chunk")]))
    return out


def _compress(compression: str, raw: bytes) -> bytes:
    if compression == "zstd":
        import zstandard

        return zstandard.ZstdCompressor(level=3).compress(raw)
    if compression == "lz4":
        import lz4.frame

        return bytes(lz4.frame.compress(raw))
    return raw


def _times(records: list[bytes]) -> tuple[int, int]:
    times = [struct.unpack_from("<Q", r, 9 + 6)[0] for r in records if r[0] == MESSAGE]
    return (min(times), max(times)) if times else (0, 0)


def implode(items: list[Item]) -> bytes:
    """A complete MCAP file of ``items`` (see the module docstring)."""
    out = bytearray(MAGIC)
    for it in items:
        if isinstance(it, bytes):
            out += it
            continue
        raw = b"".join(it.records)
        packed = _compress(it.compression, raw)
        t0, t1 = _times(it.records)
        comp = it.compression.encode()
        body = (
            struct.pack("<QQQI", t0, t1, len(raw), zlib.crc32(raw))
            + struct.pack("<I", len(comp))
            + comp
            + struct.pack("<Q", len(packed))
            + packed
        )
        out += struct.pack("<BQ", CHUNK, len(body)) + body
    out += struct.pack("<BQI", DATA_END, 4, 0)
    out += struct.pack("<BQQQI", 0x02, 20, 0, 0, 0) + MAGIC  # footer: no summary
    return bytes(out)


def message_data(rec: bytes) -> tuple[int, int]:
    """(channel id, offset of the payload in the record) of a Message record."""
    return struct.unpack_from("<H", rec, 9)[0], 9 + 22


def with_data(rec: bytes, payload: bytes) -> bytes:
    """A Message record with another payload (the length field follows)."""
    head = rec[9:31]
    return struct.pack("<BQ", MESSAGE, len(head) + len(payload)) + head + payload


def channel_ids(items: list[Item]) -> dict[str, int]:
    """topic -> channel id of every Channel record in the chunks."""
    out = {}
    for it in items:
        if isinstance(it, Chunk):
            for r in it.records:
                if r[0] == 0x04:
                    cid = struct.unpack_from("<H", r, 9)[0]
                    (n,) = struct.unpack_from("<I", r, 13)
                    out[r[17 : 17 + n].decode()] = cid
    return out


def content_positions(data: bytes) -> dict[str, list[int]]:
    """File offsets of the message payload bytes (seals excluded), the Metadata records and
    the Attachment records of a log whose chunks are uncompressed."""
    seal = channel_ids(explode(data))[SEAL_TOPIC]
    out: dict[str, list[int]] = {"message data": [], "metadata": [], "attachment": []}
    for opcode, start, end in scan_records(data)[0]:
        if opcode == 0x0C:
            out["metadata"].extend(range(start, end))
        elif opcode == 0x09:
            out["attachment"].extend(range(start, end))
        elif opcode == CHUNK:
            (clen,) = struct.unpack_from("<I", data, start + 37)
            assert clen == 0, "compression none: the records lie in the file as they are"
            base = start + 9 + 32 + 8
            (rlen,) = struct.unpack_from("<Q", data, start + 41)
            for op, rec, at in _framed(data[base : base + rlen], "chunk"):
                if op == MESSAGE and message_data(rec)[0] != seal:
                    out["message data"].extend(range(base + at + 31, base + at + len(rec)))
    return out


def uncompressed(data: bytes) -> bytes:
    """The same log with every chunk stored uncompressed (its seals still verify)."""
    items = explode(data)
    for it in items:
        if isinstance(it, Chunk):
            it.compression = ""
    return implode(items)


def one_ulp(items: list[Item], topic: str, k: int, entry: int) -> list[Item]:
    """A copy of ``items`` with entry ``entry`` of ``topic``'s value at step k one ulp up."""
    cid = channel_ids(items)[topic]
    out: list[Item] = []
    done = False
    for it in items:
        if isinstance(it, Chunk):
            it = Chunk(it.compression, list(it.records))
            for j, rec in enumerate(it.records):
                if done or rec[0] != MESSAGE or message_data(rec)[0] != cid:
                    continue
                obj = json.loads(rec[31:])
                if obj["k"] == k:
                    obj["value"][entry] = float(np.nextafter(obj["value"][entry], np.inf))
                    it.records[j] = with_data(rec, json.dumps(obj, separators=(",", ":")).encode())
                    done = True
        out.append(it)
    if not done:
        raise KeyError(f"{topic}: no message of step {k}")
    return out

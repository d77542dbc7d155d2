"""Sealed logs: an HMAC-SHA256 chain over every record of a run's MCAP log (specs/log.md).

The orchestrator seals the log as it writes it; ``bipform verify --key FILE`` checks the seals
(the ``authentic`` check). What is sealed, and how
---------------------------------------------------

The *content* of a log is its data section read in file order with every chunk replaced by
the records it holds (uncompressed): Header, Metadata, Attachment, Schema, Channel and Message
records, each as its exact bytes (opcode, length, content). Chunk framing, Message Index
records, Data End and the summary section are indexes and checksums a reader can rebuild;
they are not sealed. The logger closes every chunk with a *seal*: a Message on the channel
``/bipform/seal`` (the last record of the chunk) whose JSON payload is
``{"seal": n, "steps": s, "final": f, "tag": "<hex>"}``, with::

    K    = HKDF-SHA256(run secret, "bipform/v2/<run_id>/log-seal")   (wire.hkdf_sha256)
    T_0  = SHA-256("bipform/log-seal/v1")
    T_n  = HMAC-SHA256(K, T_{n-1} || R_n || LE64(n) || LE64(s) || u8(f))

``R_n`` is the concatenation of the content records between seal n-1 and seal n (seal
messages themselves excluded), ``s`` the number of steps logged so far (the seal covers
steps 0..s-1) and ``f`` 1 for the last seal, written after ``bipform.result``. A change of
any byte of a content record, a record added, removed or moved, or a key other than the
run's changes every tag from there on. A log cut by a crash keeps its complete chunks, each
ending in a seal: it is authentic up to step ``s - 1`` of its last seal.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import os
import struct
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Protocol

from ...agents.peer.wire import hkdf_sha256

__all__ = [
    "SEAL_TOPIC",
    "SEAL_SCHEME",
    "SEAL_SCHEMA",
    "log_key",
    "LogSealer",
    "SealReport",
    "check_seals",
    "write_key_file",
]

SEAL_TOPIC = "/bipform/seal"
SEAL_SCHEME = "hmac-sha256-chain/1"
SEAL_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "bipform.Seal",
    "description": "log seal n: HMAC-SHA256 chain tag over every record since seal n-1 "
    "(specs/log.md, Sealed logs)",
    "type": "object",
    "properties": {
        "seal": {"type": "integer", "minimum": 1, "description": "seal number n"},
        "steps": {"type": "integer", "minimum": 0, "description": "steps 0..steps-1 sealed"},
        "final": {"type": "boolean", "description": "the last seal, after bipform.result"},
        "tag": {"type": "string", "description": "T_n, 64 hex digits"},
    },
    "required": ["seal", "steps", "final", "tag"],
}
_T0 = hashlib.sha256(b"bipform/log-seal/v1").digest()
_TRAILER = struct.Struct("<QQB").pack
_PIECE = 2047  # bytes: hashlib keeps the GIL for updates below 2048 bytes
# MCAP opcodes
_HEADER, _SCHEMA, _CHANNEL, _MESSAGE, _CHUNK = 0x01, 0x03, 0x04, 0x05, 0x06
_ATTACHMENT, _METADATA, _DATA_END = 0x09, 0x0C, 0x0F
_KINDS = {
    _HEADER: "header",
    _SCHEMA: "schema",
    _CHANNEL: "channel",
    _MESSAGE: "message",
    _ATTACHMENT: "attachment",
    _METADATA: "metadata",
}


def log_key(secret: bytes, run_id: str) -> bytes:
    """The log seal key of run ``run_id``: ``hkdf_sha256(secret, b"bipform/v2/<run_id>/log-seal")``
    (32 bytes)."""
    return hkdf_sha256(secret, b"bipform/v2/" + run_id.encode("utf-8") + b"/log-seal")


def write_key_file(path: str | os.PathLike[str], secret: bytes) -> None:
    """Write a run's key file: the secret in hex and a newline, readable by its owner only
    (the format of the key files ``bipform agent --key-file`` reads)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w", encoding="ascii") as f:
        os.fchmod(f.fileno(), 0o600)  # an existing file keeps its mode otherwise
        f.write(secret.hex() + "\n")


def _seal_payload(n: int, steps: int, final: bool, tag: bytes) -> bytes:
    obj = {"seal": n, "steps": steps, "final": final, "tag": tag.hex()}
    return json.dumps(obj, separators=(",", ":")).encode("ascii")


class _Writer(Protocol):
    @property
    def open_records(self) -> bytes: ...

    def add_message(
        self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int = 0
    ) -> None: ...


class LogSealer:
    """The writing side of the chain: give :meth:`absorb` to the MCAP writer as its ``tap``
    (records written outside chunks) and call :meth:`seal_chunk` right before every chunk is
    detached (the open chunk's records are absorbed then, in file order).

    Parameters
    ----------
    key : the log key, :func:`log_key` of the run secret and the run id (32 bytes).
    """

    def __init__(self, key: bytes) -> None:
        if len(key) < 16:
            raise ValueError(f"log key: expected at least 16 bytes, got {len(key)}")
        self._key = key
        self._mac = hmac.new(key, _T0, hashlib.sha256)
        self.seals = 0
        """Seals written so far."""

    def absorb(self, record: bytes) -> None:
        """Add one content record (or several, concatenated) to the current link of the chain.

        Fed in pieces the hash takes without releasing the GIL: released, the writer thread
        (McapLogger(threaded=True)) takes it and the run's thread waits for it back, about
        10 ms per chunk measured, 20 times the hashing itself.
        """
        update = self._mac.update
        if len(record) <= _PIECE:
            update(record)
            return
        view = memoryview(record)
        for start in range(0, len(record), _PIECE):
            update(view[start : start + _PIECE])

    def seal(self, steps: int, *, final: bool = False) -> tuple[int, bytes]:
        """Close the current link: returns (n, T_n) and starts link n + 1."""
        n = self.seals + 1
        self._mac.update(_TRAILER(n, steps, final))
        tag = self._mac.digest()
        self._mac = hmac.new(self._key, tag, hashlib.sha256)
        self.seals = n
        return n, tag

    def seal_chunk(
        self, writer: _Writer, channel_id: int, steps: int, log_time: int, *, final: bool = False
    ) -> None:
        """Absorb the writer's open chunk, seal, and add the seal message (log time and
        publish time ``log_time``, sequence ``steps``) to it as its last record."""
        self.absorb(writer.open_records)
        n, tag = self.seal(steps, final=final)
        writer.add_message(
            channel_id, log_time, _seal_payload(n, steps, final, tag), log_time, steps
        )


@dataclass(frozen=True)
class SealReport:
    """What :func:`check_seals` found.

    ``seals`` seals verified, the last covering ``steps`` steps (authentic up to step
    ``steps - 1``); ``final``: the last verified seal is the final one; ``problem``: the first
    failure (None: every seal verified); ``unsealed_count`` content records after the last
    verified seal, the first three named (kind and place) in ``unsealed``; ``complete``: the
    file has its footer.
    """

    seals: int
    steps: int
    final: bool
    complete: bool
    problem: str | None = None
    unsealed: tuple[str, ...] = field(default=())
    unsealed_count: int = 0

    @property
    def ok(self) -> bool:
        """Every seal verified, nothing unsealed, and a complete file ends with the final seal."""
        return (
            self.problem is None
            and self.seals > 0
            and not self.unsealed_count
            and (self.final or not self.complete)
        )

    def verdict(self) -> tuple[str, str]:
        """(figure, detail) in words."""
        upto = f"authentic up to step {self.steps - 1}" if self.seals else "no verified seal"
        sealed = f"{self.seals} seal{'s' if self.seals != 1 else ''} verified"
        if self.problem is not None:
            return f"FAILED after {sealed}", self.problem
        if not self.seals:
            return (
                "no seal",
                "the log holds no bipform seal: it was written by another writer, or without "
                "a run secret",
            )
        if self.unsealed_count:
            n = self.unsealed_count
            more = f" (+{n - len(self.unsealed)} more)" if n > len(self.unsealed) else ""
            return (
                f"{upto}; {n} records after it unsealed",
                "not sealed: " + ", ".join(self.unsealed[:3]) + more,
            )
        if self.complete and not self.final:
            return upto, "the file has a footer but its last seal is not the final one"
        if not self.final:
            return f"{upto} (truncated)", f"{sealed}; the file ends before the final seal"
        return f"{upto}, final seal", f"{sealed} (every record of the data section)"


def _chunk_records(body: bytes, where: str) -> bytes:
    """The uncompressed records of a Chunk record (its full bytes: opcode, length, content)."""
    pos = 9 + 8 + 8 + 8 + 4  # opcode, length; start, end time, uncompressed size, CRC
    (usize,) = struct.unpack_from("<Q", body, 9 + 16)
    (clen,) = struct.unpack_from("<I", body, pos)
    compression = body[pos + 4 : pos + 4 + clen].decode("ascii")
    pos += 4 + clen
    (rlen,) = struct.unpack_from("<Q", body, pos)
    packed = body[pos + 8 : pos + 8 + rlen]
    if len(packed) != rlen:
        raise ValueError(f"{where}: records cut at {len(packed)} of {rlen} bytes")
    if compression == "":
        return bytes(packed)
    if compression == "zstd":
        import zstandard

        return bytes(zstandard.ZstdDecompressor().decompress(packed, max_output_size=usize))
    if compression == "lz4":
        import lz4.frame

        return bytes(lz4.frame.decompress(packed))
    raise ValueError(f"{where}: unknown compression {compression!r}")


def _framed(buf: bytes, where: str) -> Iterator[tuple[int, bytes, int]]:
    """(opcode, record bytes, offset) of every record of a chunk's uncompressed records."""
    pos, n = 0, len(buf)
    while pos < n:
        if pos + 9 > n:
            raise ValueError(f"{where}: incomplete record header at byte {pos} of its records")
        (length,) = struct.unpack_from("<Q", buf, pos + 1)
        end = pos + 9 + length
        if end > n:
            raise ValueError(f"{where}: record at byte {pos} of its records runs past them")
        yield buf[pos], buf[pos:end], pos
        pos = end


def check_seals(data: bytes, key: bytes) -> SealReport:
    """Check every seal of a log's bytes with the log ``key`` (see the module docstring)."""
    from .mcaplog import LogError, scan_records

    try:
        top, complete, cut = scan_records(data)
    except LogError as exc:
        return SealReport(0, 0, False, False, problem=str(exc))
    complete = complete and cut is None
    mac = hmac.new(key, _T0, hashlib.sha256)
    seals, steps, final = 0, 0, False
    seal_channel: int | None = None
    unsealed: list[str] = []  # the first few content records after the last seal
    n_unsealed = 0
    in_data = True

    def report(problem: str | None = None) -> SealReport:
        return SealReport(seals, steps, final, complete, problem, tuple(unsealed), n_unsealed)

    for opcode, start, end in top:
        where = f"byte {start}"
        if opcode == _DATA_END:
            in_data = False
            continue
        if opcode not in _KINDS and opcode != _CHUNK:
            continue  # indexes, statistics, summary offsets, footer
        if not in_data:
            if opcode in (_SCHEMA, _CHANNEL):
                continue  # the summary's copies
            return report(f"a {_KINDS.get(opcode, 'chunk')} record at {where}, after the data end")
        if opcode == _CHUNK:
            where = f"chunk at byte {start}"
            try:
                records = list(_framed(_chunk_records(data[start:end], where), where))
            except (ValueError, struct.error, UnicodeDecodeError) as exc:
                return report(f"{where}: cannot be read ({exc})")
            except Exception as exc:  # noqa: BLE001 - zstd / lz4 errors on changed bytes
                return report(f"{where}: cannot be decompressed ({type(exc).__name__}: {exc})")
        else:
            records = [(opcode, data[start:end], -1)]
        for op, rec, at in records:
            if op == _CHANNEL and len(rec) >= 17:
                (tlen,) = struct.unpack_from("<I", rec, 13)
                if rec[17 : 17 + tlen] == SEAL_TOPIC.encode():
                    seal_channel = struct.unpack_from("<H", rec, 9)[0]
            if (
                op == _MESSAGE
                and seal_channel is not None
                and len(rec) >= 31
                and struct.unpack_from("<H", rec, 9)[0] == seal_channel
            ):
                place = _place(where, at)
                try:
                    obj = json.loads(rec[31:])
                    n, s, f = int(obj["seal"]), int(obj["steps"]), bool(obj["final"])
                    tag = bytes.fromhex(obj["tag"])
                except (ValueError, KeyError, TypeError) as exc:
                    return report(f"seal at {place}: unreadable ({exc})")
                if n != seals + 1:
                    return report(
                        f"seal {n} at {place} where seal {seals + 1} is due: seals (and the "
                        "records they seal) were removed, repeated or moved"
                    )
                mac.update(_TRAILER(n, s, f))
                want = mac.digest()
                if not hmac.compare_digest(want, tag):
                    first = "step 0" if seals == 0 else f"the seal of step {steps - 1}"
                    return report(
                        f"seal {n} (steps up to {s - 1}) at {place} does not verify: a record "
                        f"between {first} and it was changed, added, removed or moved, or the "
                        "key is not this run's"
                    )
                mac = hmac.new(key, want, hashlib.sha256)
                seals, steps, final = n, s, f
                unsealed.clear()
                n_unsealed = 0
                continue
            if final:
                kind = _KINDS.get(op, hex(op))
                return report(f"a {kind} record at {_place(where, at)}, after the final seal")
            mac.update(rec)
            n_unsealed += 1
            if len(unsealed) < 3:
                unsealed.append(f"{_KINDS.get(op, hex(op))} at {_place(where, at)}")
    return report()


def _place(where: str, at: int) -> str:
    return where if at < 0 else f"{where}, byte {at} of its records"

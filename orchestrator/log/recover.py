"""``bipform recover LOG --out FIXED``: the readable part of a damaged log as a complete one.

A log whose writer was killed (no footer, a chunk cut off), or whose disk filled up, has
no summary: the mcap package's default reader then returns no message at all, while its
stream reader still reads every complete record. :func:`recover_log` reads the file the way
:func:`~bipform.orchestrator.log.mcaplog.read_log` does (record by record, chunks checked
against their CRCs, reading stops at the first incomplete record) and writes what it read
as a new log with a Data End record, a summary, indexes and a footer. The records keep
their order, times, sequences and payload bytes; chunks are re-cut at step boundaries. A
``bipform.recovered`` metadata record says where it came from and what was lost, so the
recovered log is never mistaken for a run that finished: without the original's
``bipform.result`` record, ``bipform verify`` fails ``run_status``.
"""

from __future__ import annotations

import argparse
import io
import os
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from mcap.records import Attachment, Channel, Header, Message, Metadata, Schema

from .mcaplog import LogError, _decode_record, scan_records
from .mcapwrite import McapWriter

__all__ = ["Recovered", "recover_log", "recover_main"]

_OP_DATA_END = 0x0F
_DATA = frozenset({0x01, 0x03, 0x04, 0x05, 0x06, 0x09, 0x0C})
_CHUNK_MESSAGES = 4096  # messages per chunk of the recovered log (at step boundaries)


@dataclass(frozen=True)
class Recovered:
    """What :func:`recover_log` wrote: ``messages`` of ``steps`` steps (the last step whose
    messages were read, plus one), ``bytes_read`` of ``bytes_total``, and what was lost."""

    source: Path
    out: Path
    messages: int
    steps: int
    metadata: int
    attachments: int
    bytes_read: int
    bytes_total: int
    problems: tuple[str, ...]

    def summary(self) -> str:
        lost = "; ".join(self.problems) if self.problems else "nothing lost"
        return (
            f"recovered {self.messages} messages ({self.steps} steps), {self.metadata} metadata "
            f"records and {self.attachments} attachments from {self.bytes_read} of "
            f"{self.bytes_total} bytes of {self.source} into {self.out} ({lost})"
        )


def recover_log(
    source: str | os.PathLike[str], out: str | os.PathLike[str], *, overwrite: bool = False
) -> Recovered:
    """Rewrite the readable records of ``source`` into the complete, indexed log ``out``.

    Raises :class:`LogError` when ``source`` cannot be read or is not MCAP, or ``out``
    exists (unless ``overwrite``) or is ``source`` itself.
    """
    src, dst = Path(source), Path(out)
    try:
        data = src.read_bytes()
    except OSError as exc:
        raise LogError(f"{src}: cannot read: {exc.strerror or exc}") from None
    if dst.exists() and (dst.resolve() == src.resolve()):
        raise LogError(f"{dst}: --out must be another file than the log it recovers")
    if dst.exists() and not overwrite:
        raise LogError(f"{dst}: exists (--overwrite replaces it)")
    try:
        framed, footer, problem = scan_records(data)
    except LogError as exc:
        raise LogError(f"{src}: {exc}") from None
    problems = [problem] if problem and not footer else []
    if problem and footer:
        problems.append(problem)

    buf = io.BytesIO()
    w = McapWriter(buf, compression="zstd")
    header = ("", "")
    schema_ids: dict[int, int] = {}
    channel_ids: dict[int, int] = {}
    messages = metadata = attachments = 0
    last_step = -1
    in_chunk = 0
    body: list[object] = []  # records in file order, written after the header
    for opcode, start, end in framed:
        if opcode == _OP_DATA_END:
            break  # the summary repeats what the data section held
        if opcode not in _DATA:
            continue
        try:
            decoded = list(_decode_record(data[start:end]))
        except Exception as exc:  # noqa: BLE001 - a corrupt record is skipped and named
            problems.append(f"record (opcode 0x{opcode:02x}) at byte {start}: {exc}")
            continue
        if opcode == 0x06 and not decoded:
            problems.append(f"unreadable chunk at byte {start} (CRC or compression)")
        for rec in decoded:
            if isinstance(rec, Header):
                header = (rec.profile, rec.library)
            else:
                body.append(rec)
    w.start(profile=header[0], library=header[1] or "bipform recover")
    for rec in body:
        if isinstance(rec, Schema):
            if rec.id not in schema_ids:
                schema_ids[rec.id] = w.register_schema(rec.name, rec.encoding, bytes(rec.data))
        elif isinstance(rec, Channel):
            if rec.id not in channel_ids:
                if rec.schema_id == 0 or rec.schema_id in schema_ids:
                    sid = schema_ids.get(rec.schema_id, 0)
                    channel_ids[rec.id] = w.register_channel(
                        rec.topic, rec.message_encoding, sid, dict(rec.metadata)
                    )
        elif isinstance(rec, Metadata):
            w.add_metadata(rec.name, dict(rec.metadata))
            metadata += 1
        elif isinstance(rec, Attachment):
            w.add_attachment(
                rec.name,
                rec.media_type,
                bytes(rec.data),
                log_time=rec.log_time,
                create_time=rec.create_time,
            )
            attachments += 1
        elif isinstance(rec, Message):
            cid = channel_ids.get(rec.channel_id)
            if cid is None:
                problems.append(f"message on unknown channel {rec.channel_id} dropped")
                continue
            if rec.sequence != last_step and in_chunk >= _CHUNK_MESSAGES:
                w.close_chunk()
                in_chunk = 0
            w.add_message(cid, rec.log_time, bytes(rec.data), rec.publish_time, rec.sequence)
            messages += 1
            in_chunk += 1
            last_step = max(last_step, rec.sequence)
    steps = last_step + 1
    w.add_metadata(
        "bipform.recovered",
        {
            "source": str(src),
            "source_bytes": str(len(data)),
            "read_bytes": str(framed[-1][2] if framed else 0),
            "messages": str(messages),
            "problems": "; ".join(problems),
        },
    )
    w.finish()
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.with_name(f"{dst.name}.{os.getpid()}.partial")
    try:
        tmp.write_bytes(buf.getvalue())
        os.replace(tmp, dst)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise LogError(f"{dst}: cannot write: {exc.strerror or exc}") from None
    return Recovered(
        source=src,
        out=dst,
        messages=messages,
        steps=steps,
        metadata=metadata,
        attachments=attachments,
        bytes_read=framed[-1][2] if framed else 0,
        bytes_total=len(data),
        problems=tuple(problems),
    )


def recover_main(argv: Sequence[str] | None = None) -> int:
    """``bipform recover LOG --out FIXED [--overwrite]``: exit 0 written, 1 failed, 2 usage."""
    ap = argparse.ArgumentParser(
        prog="bipform recover",
        description="Rewrite the readable part of a truncated or damaged MCAP log (a killed "
        "run, a full disk) as a complete, indexed log that every MCAP reader opens.",
    )
    ap.add_argument("log", help="the damaged .mcap file")
    ap.add_argument("--out", "-o", required=True, help="the recovered log to write")
    ap.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
    ap.add_argument("--debug", action="store_true", help="show tracebacks")
    try:
        args = ap.parse_args(list(argv) if argv is not None else None)
    except SystemExit as exc:
        return int(exc.code) if isinstance(exc.code, int) else 2
    try:
        rec = recover_log(args.log, args.out, overwrite=args.overwrite)
    except LogError as exc:
        if args.debug:
            raise
        print(f"error: {exc}", file=sys.stderr)
        return 1
    print(rec.summary())
    return 0

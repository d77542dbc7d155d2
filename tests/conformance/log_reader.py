"""A reader of bipform run logs, written from ``specs/log.md`` alone.

It imports nothing from bipform: only the ``mcap`` package (its sequential reader, which also
decompresses chunks), ``json`` and numpy (the arrays).

    log = read("runs/paper_example.mcap")
    log.channels["/agent/3/u"].values      # (M, size) float64, one row per message
    log.metadata["bipform.run"]["law"]     # "state" | "output"

Section numbers refer to specs/log.md.
"""

from __future__ import annotations

import json
import math
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from mcap.exceptions import McapError
from mcap.records import Attachment, Channel, Chunk, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk

__all__ = ["LOG_FORMAT", "LogFormatError", "ChannelLog", "Log", "read", "decode_value"]

LOG_FORMAT = "1"
_NONFINITE = {"nan": math.nan, "inf": math.inf, "-inf": -math.inf}


class LogFormatError(ValueError):
    """The file is not a bipform log of format 1 (names both formats)."""


@dataclass
class ChannelLog:
    """Every message of one topic, in file order (section 8, step 3)."""

    topic: str
    metadata: dict[str, str]
    schema_name: str
    schema_encoding: str
    schema: dict[str, Any] | None
    steps: np.ndarray
    sequences: np.ndarray
    log_times: np.ndarray
    publish_times: np.ndarray
    values: np.ndarray
    norm: list[float | None] = field(default_factory=list)
    payloads: list[bytes] = field(default_factory=list)


@dataclass
class Log:
    path: Path
    header: dict[str, str]
    metadata: dict[str, dict[str, str]]
    attachments: dict[str, tuple[str, bytes]]  # name -> (media type, data)
    channels: dict[str, ChannelLog]
    truncated: bool
    problems: list[str]

    @property
    def log_format(self) -> str | None:
        return self.metadata.get("bipform.run", {}).get("log_format")

    def json(self, record: str, key: str) -> Any:
        """A ``json`` metadata value (section 6: NaN / Infinity allowed)."""
        return json.loads(self.metadata[record][key])


def decode_value(value: Any, nonfinite: dict[str, str] | None) -> np.ndarray:
    """``value`` (a list, or a number for max_error) with section 3's non-finite rule."""
    vals = list(value) if isinstance(value, list) else [value]
    out = [math.nan if v is None else float(v) for v in vals]
    for index, name in (nonfinite or {}).items():
        out[int(index)] = _NONFINITE[name]
    return np.array(out, dtype=np.float64)


def _records(path: Path, problems: list[str]) -> tuple[list[Any], bool]:
    """Every record in file order, chunks opened; (records, complete)."""
    out: list[Any] = []
    with open(path, "rb") as f:
        top = StreamReader(f, emit_chunks=True).records
        while True:
            try:
                rec = next(top)
            except StopIteration:
                return out, True
            except (McapError, EOFError, ValueError, struct.error) as exc:
                problems.append(f"file ends inside a record: {exc}")
                return out, False
            if not isinstance(rec, Chunk):
                out.append(rec)
                continue
            try:
                out.extend(breakup_chunk(rec, validate_crc=True))
            except Exception as exc:  # noqa: BLE001 - a bad chunk is skipped and reported
                problems.append(f"unreadable chunk at log time {rec.message_start_time}: {exc}")


def read(path: str | Path, *, check_format: bool = True) -> Log:
    """Read a bipform log (complete or truncated); refuse another log format (section 8)."""
    p = Path(path)
    problems: list[str] = []
    records, complete = _records(p, problems)
    header: dict[str, str] = {}
    metadata: dict[str, dict[str, str]] = {}
    attachments: dict[str, tuple[str, bytes]] = {}
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    rows: dict[int, dict[str, list[Any]]] = {}
    seals: set[int] = set()
    views: set[int] = set()
    for rec in records:
        if isinstance(rec, Header):
            header = {"profile": rec.profile, "library": rec.library}
        elif isinstance(rec, Schema):
            schemas.setdefault(rec.id, rec)
        elif isinstance(rec, Channel):
            if rec.topic == "/bipform/seal":  # section 8, step 5: seals are not signals
                seals.add(rec.id)
                continue
            channels.setdefault(rec.id, rec)
            if rec.metadata.get("bipform.view") == "true":  # section 2.1: not a signal
                views.add(rec.id)
        elif isinstance(rec, Metadata):
            metadata[rec.name] = dict(rec.metadata)  # the last record of a name wins
        elif isinstance(rec, Attachment):
            attachments[rec.name] = (rec.media_type, bytes(rec.data))
        elif isinstance(rec, Message) and rec.channel_id in views:
            continue
        elif isinstance(rec, Message):
            if rec.channel_id in seals:
                continue
            row = rows.setdefault(
                rec.channel_id,
                {"k": [], "seq": [], "lt": [], "pt": [], "v": [], "norm": [], "raw": []},
            )
            try:
                obj = json.loads(rec.data)
                vec = decode_value(obj["value"], obj.get("nonfinite"))
                k = int(obj.get("k", rec.sequence))
            except (ValueError, KeyError, TypeError) as exc:
                problems.append(f"channel {rec.channel_id} sequence {rec.sequence}: {exc}")
                continue
            row["k"].append(k)
            row["seq"].append(rec.sequence)
            row["lt"].append(rec.log_time)
            row["pt"].append(rec.publish_time)
            row["v"].append(vec)
            row["raw"].append(bytes(rec.data))
            if "norm" in obj:
                row["norm"].append(obj["norm"])

    fmt = metadata.get("bipform.run", {}).get("log_format")
    if check_format and fmt != LOG_FORMAT:
        raise LogFormatError(
            f"{p}: bipform log format {fmt if fmt is not None else '(none)'}; "
            f"this reader reads log format {LOG_FORMAT}"
        )

    out: dict[str, ChannelLog] = {}
    for cid, ch in channels.items():
        if cid in views:
            continue
        row = rows.get(cid) or {n: [] for n in ("k", "seq", "lt", "pt", "v", "norm", "raw")}
        size_text = ch.metadata.get("size", "")
        size = int(size_text) if size_text.isdigit() else 0
        vecs = row["v"]
        if vecs:
            width = max(v.size for v in vecs)
            values = np.full((len(vecs), width), np.nan)
            for n, v in enumerate(vecs):
                values[n, : v.size] = v
        else:
            values = np.zeros((0, size))
        schema = schemas.get(ch.schema_id)
        out[ch.topic] = ChannelLog(
            topic=ch.topic,
            metadata=dict(ch.metadata),
            schema_name=schema.name if schema else "",
            schema_encoding=schema.encoding if schema else "",
            schema=json.loads(schema.data) if schema and schema.encoding == "jsonschema" else None,
            steps=np.array(row["k"], dtype=np.int64),
            sequences=np.array(row["seq"], dtype=np.int64),
            log_times=np.array(row["lt"], dtype=np.int64),
            publish_times=np.array(row["pt"], dtype=np.int64),
            values=values,
            norm=list(row["norm"]),
            payloads=list(row["raw"]),
        )
    return Log(
        path=p,
        header=header,
        metadata=metadata,
        attachments=attachments,
        channels=out,
        truncated=not complete or bool(problems),
        problems=problems,
    )

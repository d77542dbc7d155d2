"""The MCAP run log: a recorder (an :class:`~bipform.orchestrator.observers.Observer`) and a reader.

Log format version 1 (what ``specs/log.md`` describes)
-----------------------------------------------------
Messages are JSON (``message_encoding = "json"``), every channel has a JSON Schema
(``schema encoding = "jsonschema"``), so Foxglove opens and plots them.

Topics, one message per topic per step k (log_time = publish_time = k * Ts in integer ns,
sequence = k):

===========================  =========================================================
``/agent/<i>/x``             x_i(k) (state of follower i, i = 1..N)
``/agent/<i>/y``             y_i(k) (output read after u_i(k) was set: feedthrough exact)
``/agent/<i>/u``             u_i(k)
``/agent/<i>/eta``           eta_i(k) (distributed observer state used at step k)
``/agent/<i>/xhat``          xhat_i(k) (law (50) only)
``/agent/<i>/e``             e_i(k) = y_i(k) - d_i C_r r(k) - delta_i; also ``norm`` = |e_i|_2
``/leader/r``                r(k)
``/leader/y_r``              y_r(k) = C_r r(k)
``/formation/max_error``     max_i |e_i(k)|_inf (scalar ``value``)
===========================  =========================================================

A message is ``{"k": k, "t": k * Ts, "value": [v0, v1, ...]}`` (``value`` a number for
``/formation/max_error``). Floats are written with Python's shortest round-trip repr, so
they read back bit for bit. JSON has no NaN/inf: a non-finite entry is written as ``null`` in
``value`` and the message gets ``"nonfinite": {"<index>": "nan" | "inf" | "-inf"}`` (index
``"0"`` for the scalar channel); the reader restores the exact value. Channel metadata:
``agent``, ``name``, ``signal``, ``size`` (and ``d`` for agent channels).

Within a step the messages are written in the order: leader r, y_r, then per agent
x, y, u, eta, (xhat), e, then max_error.

Metadata records (values are strings; ``json`` values are JSON text):

- ``bipform.run``: run_id, transport, law, steps, Ts (repr), Ts_ns, forced ("true"/"false"),
  N, log_format ("1"), started_utc.
- ``bipform.scenario``: name, description, spec_path, spec_file, spec_sha256, N, p, h.
- ``bipform.design``: ``json`` = ``Design.to_json()``.
- ``bipform.versions``: package -> version (bipform, numpy, scipy, mcap, ... , python).
- ``bipform.fmus``: participant -> JSON ``{"sha256", "file", "path", "attachment",
  "model_description_sha256"}`` (only when the run has FMUs).
- ``bipform.result`` (written by ``finish``): status, completed, logged_steps, error,
  ``stats`` (JSON), converged, max_error_final, steps_per_second, finished_utc.
  ``null``/absent values are the empty string.

Attachments: the spec file (name = the spec's file name, ``application/toml``) and, per FMU,
``fmu/<participant>/modelDescription.xml`` (``application/xml``).

Chunks and crash safety
-----------------------
Messages go into zstd-compressed chunks (lz4 and none are available too; ``zstandard`` and
``lz4`` come with the ``mcap`` package, which reads the logs). A chunk always ends at a step
boundary: after step k the logger closes the chunk and flushes the file when the chunk holds
``chunk_size`` bytes (uncompressed, default 128 KiB, about 30 steps of the paper's six-agent
example) or ``flush_interval`` seconds have passed since the last flush (default 1 s). A
process killed with SIGKILL therefore leaves a file whose complete chunks hold whole steps;
:func:`read_log` reads it and says ``truncated=True``.

Cost
----
The file is written by :class:`~bipform.orchestrator.log.mcapwrite.McapWriter`, one batch of
messages per step. A step's payloads come from one template prepared at ``start``, filled
by a single ``%`` with the ``repr`` of the step's values (the text of a value seen in a
recent step is reused), so the text is exactly what ``json.dumps`` writes and the number
of Python operations per step does not grow with the number of messages. Steps with a
non-finite value or a vector that is not a float64 array of the channel's size go through
the general encoder (one ``json.dumps`` per message), which gives the same bytes.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import os
import queue
import struct
import threading
import time
import zlib
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from itertools import chain, compress, starmap
from operator import attrgetter, not_
from pathlib import Path
from typing import Any

import numpy as np
from mcap.exceptions import McapError
from mcap.records import Attachment, Channel, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader

from ...agents.control.model import Scenario
from ...errors import BipformError
from ..observers import RunInfo, RunResult, StepRecord
from .foxglove import DEFAULT_TRAIL, VIEW_METADATA, LogView
from .mcapwrite import COMPRESSIONS, NATIVE_LOG, McapWriter, SealedChunk
from .seal import SEAL_SCHEMA, SEAL_SCHEME, SEAL_TOPIC, LogSealer, log_key

__all__ = [
    "LOG_FORMAT",
    "AGENT_SIGNALS",
    "LogError",
    "McapLogger",
    "ChannelData",
    "LogData",
    "read_log",
    "expected_topics",
    "encode_values",
    "decode_values",
    "scan_records",
]

LOG_FORMAT = "1"
AGENT_SIGNALS = ("x", "y", "u", "eta", "xhat", "e")
LEADER_SIGNALS = ("r", "y_r")
MAX_ERROR_TOPIC = "/formation/max_error"
DEFAULT_CHUNK_SIZE = 128 * 1024
DEFAULT_FLUSH_INTERVAL = 1.0
_MAGIC = bytes([137, 77, 67, 65, 80, 48, 13, 10])
_OP_FOOTER = 0x02
_OP_DATA_END = 0x0F
# header, schema, channel, message, chunk, attachment, metadata
_DECODED = frozenset({0x01, 0x03, 0x04, 0x05, 0x06, 0x09, 0x0C})
# Step templates: payloads are separated by NUL and start with the head mark (replaced by
# the step's '{"k":..,"t":..,"value":'); neither character occurs in the JSON text.
_SEP = "\0"
_HEAD = "\1"
_REPR_CACHE = 4096  # float texts kept between steps
_tolist = np.ndarray.tolist
_dtype = attrgetter("dtype")
_FLOAT64 = {np.dtype(np.float64)}


#: the compiled step payloads (mcapwrite.NATIVE_LOG), or None: the Python template path
_FILL = None if NATIVE_LOG is None else NATIVE_LOG.fill


class LogError(BipformError, ValueError):
    """A log cannot be written or read (names the file and what is wrong)."""


# ---------------------------------------------------------------------------------- schemas

_DESCRIPTIONS = {
    "x": "follower state x_i(k)",
    "y": "follower output y_i(k), read after u_i(k) was set (direct feedthrough included)",
    "u": "control input u_i(k) of law (16)/(50)",
    "eta": "distributed observer state eta_i(k) used at step k",
    "xhat": "state estimate xhat_i(k) of law (50)",
    "e": "formation error e_i(k) = y_i(k) - d_i C_r r(k) - delta_i (9)",
    "r": "leader (exosystem) state r(k)",
    "y_r": "leader output y_r(k) = C_r r(k)",
}
_SCHEMA_NAMES = {
    "x": "bipform.State",
    "y": "bipform.Output",
    "u": "bipform.Input",
    "eta": "bipform.ObserverState",
    "xhat": "bipform.StateEstimate",
    "e": "bipform.FormationError",
    "r": "bipform.LeaderState",
    "y_r": "bipform.LeaderOutput",
    "max_error": "bipform.MaxFormationError",
}
_NONFINITE_SCHEMA = {
    "type": "object",
    "description": "present only when an entry of value is not finite: index -> nan | inf | -inf "
    "(the entry itself is null in value)",
    "additionalProperties": {"enum": ["nan", "inf", "-inf"]},
}


def _schema(signal: str) -> dict[str, Any]:
    base: dict[str, Any] = {
        "k": {"type": "integer", "minimum": 0, "description": "step k"},
        "t": {"type": "number", "description": "k * Ts in seconds"},
    }
    if signal == "max_error":
        base["value"] = {
            "type": ["number", "null"],
            "description": "max_i |e_i(k)|_inf over all followers",
        }
        desc = "largest formation error of step k"
    else:
        base["value"] = {
            "type": "array",
            "items": {"type": ["number", "null"]},
            "description": _DESCRIPTIONS[signal],
        }
        desc = _DESCRIPTIONS[signal]
    if signal == "e":
        base["norm"] = {"type": ["number", "null"], "description": "|e_i(k)|_2"}
    base["nonfinite"] = _NONFINITE_SCHEMA
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": _SCHEMA_NAMES[signal],
        "description": desc,
        "type": "object",
        "properties": base,
        "required": ["k", "t", "value"],
    }


def expected_topics(N: int, law: str) -> list[str]:
    """Every topic a complete log of N followers under ``law`` has, in writing order."""
    topics = [f"/leader/{s}" for s in LEADER_SIGNALS]
    for i in range(1, N + 1):
        for s in AGENT_SIGNALS:
            if s == "xhat" and law != "output":
                continue
            topics.append(f"/agent/{i}/{s}")
    topics.append(MAX_ERROR_TOPIC)
    return topics


def parse_topic(topic: str) -> tuple[int | None, str]:
    """``/agent/3/eta`` -> (3, "eta"); ``/leader/r`` -> (None, "r"); max error -> (None, ...)."""
    parts = topic.strip("/").split("/")
    if len(parts) == 3 and parts[0] == "agent" and parts[1].isascii() and parts[1].isdigit():
        return int(parts[1]), parts[2]
    if len(parts) == 2 and parts[0] == "leader":
        return None, parts[1]
    if topic == MAX_ERROR_TOPIC:
        return None, "max_error"
    return None, topic


# --------------------------------------------------------------------------------- encoding


def _nonfinite_name(v: float) -> str:
    if math.isnan(v):
        return "nan"
    return "inf" if v > 0 else "-inf"


def encode_values(values: np.ndarray) -> tuple[list[float | None], dict[str, str] | None]:
    """A float vector as JSON-ready ``(value, nonfinite)``; see the module docstring."""
    arr = np.asarray(values, dtype=np.float64).reshape(-1)
    out: list[float | None] = list(arr.tolist())
    if np.isfinite(arr).all():
        return out, None
    bad = {}
    for idx in (int(j) for j in np.flatnonzero(~np.isfinite(arr))):
        bad[str(idx)] = _nonfinite_name(float(arr[idx]))
        out[idx] = None
    return out, bad


_NONFINITE_VALUES = {"nan": math.nan, "inf": math.inf, "-inf": -math.inf}


def decode_values(value: Any, nonfinite: Mapping[str, str] | None = None) -> np.ndarray:
    """Inverse of :func:`encode_values` (a scalar ``value`` gives a length-1 vector)."""
    vals = [value] if not isinstance(value, list) else list(value)
    if nonfinite:
        for key, name in nonfinite.items():
            vals[int(key)] = _NONFINITE_VALUES[name]
    return np.array([math.nan if v is None else v for v in vals], dtype=np.float64)


def _dumps(obj: Any) -> bytes:
    return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode("utf-8")


def _json_text(obj: Any) -> str:
    """JSON text of metadata payloads (non-finite floats allowed: Python's NaN/Infinity)."""
    return json.dumps(obj, separators=(",", ":"))


def _version(pkg: str) -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(pkg)
    except PackageNotFoundError:
        return "not installed"


def _versions(extra: Mapping[str, str]) -> dict[str, str]:
    import platform

    out: dict[str, str] = {}
    for pkg in ("bipform", "numpy", "scipy", "mcap", "zstandard", "lz4", "fmpy", "eclipse-zenoh"):
        out[pkg] = _version(pkg)
    out["python"] = platform.python_version()
    out["platform"] = platform.platform()
    # the orchestrator's compiled paths (same bytes either way; they matter for speed)
    from ...agents.peer import wire

    native = [name for name, on in (("wire", wire.NATIVE), ("log", _FILL is not None)) if on]
    out["bipform_native"] = ",".join(native) or "none"
    out.update({str(k): str(v) for k, v in extra.items()})
    return out


def _spec_text(sc: Scenario) -> str:
    """The scenario's TOML (a fresh dump for scenarios built in memory), or "" if impossible."""
    from ..spec import scenario_text

    try:
        return scenario_text(sc)
    except Exception:  # noqa: BLE001 - the log is still written; verify reports the gap
        return ""


def _utc_now() -> str:
    """Now in UTC; ``SOURCE_DATE_EPOCH`` (seconds, the reproducible-builds convention) pins
    it, so two writers of one run write the same bytes."""
    pinned = os.environ.get("SOURCE_DATE_EPOCH")
    when = time.gmtime(int(pinned)) if pinned and pinned.isdigit() else time.gmtime()
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", when)


def _str(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)
    return str(v)


# ----------------------------------------------------------------------------------- writer


class McapLogger:
    """Record a run to MCAP: an observer for the lock-step master.

    Call order: ``start(info)`` -> ``step_complete(k, rec)`` for k = 0, 1, ... ->
    ``finish(result)``. ``finish`` always writes the summary and closes the file; it is
    idempotent. As a context manager the logger finishes itself on leaving the block: with
    status "error" (or "interrupted" for Ctrl-C) and the exception's message if the block
    raised, or "error: logger closed before finish()" if ``finish`` was never called.

    Parameters
    ----------
    path : output file (its directory is created).
    chunk_size : uncompressed bytes after which the chunk is closed at the next step boundary.
    compression : ``"zstd"`` (default), ``"lz4"`` or ``"none"``.
    flush_interval : seconds of wall-clock time after which the chunk is closed anyway, so a
        slow run's log stays fresh on disk; ``None`` disables it.
    fsync : also ``os.fsync`` at every chunk boundary (survives power loss, not only SIGKILL).
    message_index : write MCAP message indexes (``True``: what seeking readers prefer).
    threaded : write the chunks in a background thread: compressing, checksumming, writing
        and syncing a chunk (zstd, CRC-32 and file I/O release the GIL) overlap the run.
        Messages are encoded on the caller's thread: that work holds the GIL wherever it
        runs, and handing every step to a thread only adds GIL hand-offs. ``finish`` waits
        for the thread first; an error in it surfaces at the next call. A crash loses the
        open chunk and at most the two closed chunks not yet written.
    seal_secret : the run secret: seal the log (``seal.py``, specs/log.md "Sealed logs")
        with the log key derived from it and the run id; every chunk ends with a seal on
        ``/bipform/seal``. None: no seal (``bipform verify --key`` then fails).
    views : also write the Foxglove view channels (``/formation/scene``, ``/formation/events``,
        ``/formation/status``; :mod:`~bipform.orchestrator.log.foxglove`).
    scene_trail : steps of each vehicle's trail in the scene.
    scene_every : write the scene every ``scene_every``-th step (k % scene_every == 0) and
        at the last step (the run's last, or the last complete one of a run that ended
        early); 1 (default): every step. The other view channels are written every step.
    atomic : write to ``<path>.<pid>-<random>.partial`` in the same folder and rename it to ``path``
        when the log is finished (also after a failed run), so ``path`` never holds a log
        being written or two runs' bytes. A killed process leaves the ``.partial`` file, which
        reads like any truncated log.
    overwrite : replace an existing ``path``. Without it ``start`` refuses an existing file,
        and a log that finds ``path`` taken at the end (another run finished first) is
        published as ``<stem>-<run id>.mcap`` instead; :attr:`final_path` says where it went.

    A write that fails (disk full, file size limit) raises :class:`LogError` naming the log,
    the step and the steps already on disk; nothing more is written to the file after it.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        compression: str = "zstd",
        flush_interval: float | None = DEFAULT_FLUSH_INTERVAL,
        fsync: bool = False,
        message_index: bool = True,
        threaded: bool = False,
        seal_secret: bytes | None = None,
        views: bool = True,
        scene_trail: int = DEFAULT_TRAIL,
        scene_every: int = 1,
        atomic: bool = False,
        overwrite: bool = True,
    ) -> None:
        if compression not in COMPRESSIONS:
            raise LogError(
                f"compression: expected one of {sorted(COMPRESSIONS)}, got {compression!r}"
            )
        if chunk_size <= 0:
            raise LogError(f"chunk_size: expected a positive byte count, got {chunk_size}")
        self.path = Path(path)
        #: where the finished log is (``path``, unless another run took it first)
        self.final_path = self.path
        self.atomic = atomic
        self.overwrite = overwrite
        self._partial: Path | None = None
        self._failed: BaseException | None = None  # a write failed: the file is left alone
        self._reported = False  # ... and step_complete raised it
        self._on_disk = 0  # steps 0.._on_disk-1 are in complete chunks on disk
        self.chunk_size = int(chunk_size)
        self.compression = compression
        self.flush_interval = flush_interval
        self.fsync = fsync
        self.message_index = message_index
        self._seal_secret = seal_secret
        self._sealer: LogSealer | None = None
        self._seal_channel = 0
        self.views = views
        self.scene_trail = int(scene_trail)
        if int(scene_every) < 1:
            raise LogError(f"scene_every: expected at least 1 step, got {scene_every}")
        self.scene_every = int(scene_every)
        self._view: LogView | None = None
        self._file: io.BufferedWriter | None = None
        self._writer: McapWriter | None = None
        self._info: RunInfo | None = None
        # the step template and what fills it (see _start and _templated_payloads)
        self._channel_ids: list[int] = []
        self._sizes: list[int] = []  # values per vector message, in message order
        self._errors_at: list[int] = []  # which vectors are e_1..e_N
        self._template = ""
        self._slots: list[int] = []
        # the same template for the compiled path: cut at its %s, slots and sizes as int32
        self._pieces: tuple[bytes, ...] = ()
        self._slots_i32 = np.zeros(0, dtype=np.int32)
        self._sizes_i32 = np.zeros(0, dtype=np.int32)
        self._reprs: dict[float, str] = {}
        self._state_law = True
        self._N = 0
        self._next_k = 0
        self._chunk_bytes = 0
        self._last_flush = 0.0
        self._finished = False
        self._Cr = np.zeros((0, 0))
        self.bytes_written = 0
        self.threaded = threaded
        self._queue: queue.Queue[tuple[SealedChunk, int] | None] = queue.Queue(maxsize=2)
        self._thread: threading.Thread | None = None
        self._thread_error: BaseException | None = None

    # -- context manager ------------------------------------------------------------------
    def __enter__(self) -> McapLogger:
        return self

    def __exit__(self, exc_type: Any, exc: BaseException | None, tb: Any) -> None:
        if self._finished or self._writer is None:
            self._close_file()
            return
        if exc is None:
            res = RunResult("error", self._next_k, error="logger closed before finish()")
        elif isinstance(exc, KeyboardInterrupt):
            res = RunResult("interrupted", self._next_k, error="interrupted by the user")
        else:
            res = RunResult("error", self._next_k, error=f"{type(exc).__name__}: {exc}")
        self.finish(res)

    @property
    def steps_logged(self) -> int:
        return self._next_k

    @property
    def finished(self) -> bool:
        return self._finished

    # -- observer protocol ----------------------------------------------------------------
    def start(self, info: RunInfo) -> None:
        """Open the file; write the header, metadata, attachments, schemas and channels."""
        if self._writer is not None:
            raise LogError(f"{self.path}: start() called twice")
        if not self.overwrite and self.path.exists():
            raise LogError(
                f"{self.path}: a log of that name exists (--overwrite replaces it; --out "
                "names another file)"
            )
        self.path.parent.mkdir(parents=True, exist_ok=True)
        target = self.path
        if self.atomic:
            token = f"{os.getpid()}-{os.urandom(3).hex()}"
            target = self._partial = self.path.with_name(f"{self.path.name}.{token}.partial")
        try:
            self._file = open(target, "wb")  # noqa: SIM115 - closed in finish()
        except OSError as exc:
            raise LogError(f"{target}: cannot write: {exc.strerror or exc}") from None
        try:
            self._start(info)
        except BaseException as exc:
            self._failed = exc
            self._close_file()
            if self._partial is not None:
                self._partial.unlink(missing_ok=True)
                self._partial = None
            if isinstance(exc, OSError):
                raise LogError(f"{target}: cannot write the log's header: {_why(exc)}") from None
            raise

    def _start(self, info: RunInfo) -> None:
        assert self._file is not None
        self._info = info
        sc = info.scenario
        # chunks are closed by this class, at step boundaries
        if self._seal_secret is not None:
            self._sealer = LogSealer(log_key(self._seal_secret, info.run_id))
        self._writer = w = McapWriter(
            self._file,
            compression=self.compression,
            message_index=self.message_index,
            tap=None if self._sealer is None else self._sealer.absorb,
        )
        w.start(profile="", library=f"bipform/{_version('bipform')}")
        spec_file = Path(info.spec_path).name if info.spec_path else f"{sc.name}.toml"
        spec_bytes = (info.spec_text or _spec_text(sc)).encode("utf-8")
        w.add_metadata(
            "bipform.run",
            {
                "run_id": info.run_id,
                "transport": info.transport,
                "law": info.law,
                "steps": str(info.steps),
                "Ts": repr(float(info.Ts)),
                "Ts_ns": str(info.Ts_ns),
                "forced": _str(bool(info.forced)),
                "N": str(sc.N),
                "log_format": LOG_FORMAT,
                "started_utc": _utc_now(),
                **({"seal": SEAL_SCHEME} if self._sealer is not None else {}),
            },
        )
        w.add_metadata(
            "bipform.scenario",
            {
                "name": sc.name,
                "description": sc.description,
                "spec_path": info.spec_path,
                "spec_file": spec_file,
                "spec_sha256": hashlib.sha256(spec_bytes).hexdigest(),
                "N": str(sc.N),
                "p": str(sc.p),
                "h": str(sc.h),
            },
        )
        w.add_metadata("bipform.design", {"json": _json_text(info.design.to_json())})
        w.add_metadata("bipform.versions", _versions(info.versions))
        w.add_attachment(spec_file, "application/toml", spec_bytes)
        if info.fmus:
            fmus: dict[str, str] = {}
            for f in info.fmus:
                name = f"fmu/{f.participant}/modelDescription.xml"
                xml = f.model_description.encode("utf-8")
                w.add_attachment(name, "application/xml", xml)
                fmus[f.participant] = _json_text(
                    {
                        "sha256": f.sha256,
                        "file": Path(f.path).name,
                        "path": str(f.path),
                        "attachment": name,
                        "model_description_sha256": hashlib.sha256(xml).hexdigest(),
                    }
                )
            w.add_metadata("bipform.fmus", fmus)
        if any(f.fmu is not None for f in sc.followers):
            from ..plants.thirdparty import identification_metadata

            w.add_metadata("bipform.identified", identification_metadata(sc))

        d = info.design.graph.d
        self._Cr = np.asarray(sc.leader.C, dtype=float)
        self._state_law = info.law != "output"
        self._N = sc.N
        schema_ids = {
            s: w.register_schema(_SCHEMA_NAMES[s], "jsonschema", _dumps(_schema(s)))
            for s in (*AGENT_SIGNALS, *LEADER_SIGNALS, "max_error")
        }
        sizes = {"r": sc.h, "y_r": sc.p}
        bodies = []
        for topic in expected_topics(sc.N, info.law):
            i, s = parse_topic(topic)
            meta = {"signal": s}
            if i is not None:
                fo = sc.followers[i - 1]
                size = {"x": fo.n, "xhat": fo.n, "u": fo.m, "eta": sc.h}.get(s, fo.p)
                meta.update(agent=str(i), name=fo.name, d=repr(float(d[i - 1])), size=str(size))
            else:
                size = sizes.get(s, 1)
                meta.update(agent="leader" if s != "max_error" else "", size=str(size))
            sid = schema_ids["max_error" if topic == MAX_ERROR_TOPIC else s]
            self._channel_ids.append(w.register_channel(topic, "json", sid, meta))
            if topic == MAX_ERROR_TOPIC:
                bodies.append("%s}")
                continue
            bodies.append("[" + ",".join(["%s"] * size) + ('],"norm":%s}' if s == "e" else "]}"))
            if s == "e":
                self._errors_at.append(len(self._sizes))
            self._sizes.append(size)
        self._template = _SEP.join(_HEAD + b for b in bodies)
        # The template's %s in message order take the texts of: the vectors' values (texts
        # 0..n-1, in message order), e_i's norm after e_i's values (text n + i - 1), and
        # max_error last (text n + N); see _templated_payloads.
        n = sum(self._sizes)
        norms = iter(range(n, n + sc.N))
        start = 0
        for j, size in enumerate(self._sizes):
            self._slots.extend(range(start, start + size))
            start += size
            if j in self._errors_at:
                self._slots.append(next(norms))
        self._slots.append(n + sc.N)
        if self._sealer is not None:
            sid = w.register_schema("bipform.Seal", "jsonschema", _dumps(SEAL_SCHEMA))
            self._seal_channel = w.register_channel(SEAL_TOPIC, "json", sid, {"signal": "seal"})
        self._pieces = tuple(p.encode() for p in self._template.split("%s"))
        self._slots_i32 = np.array(self._slots, dtype=np.int32)
        self._sizes_i32 = np.array(self._sizes, dtype=np.int32)
        if self.views:
            self._view = LogView(w, info, trail=self.scene_trail, scene_every=self.scene_every)
        self._flush()

    @property
    def writing_path(self) -> Path:
        """The file being written: ``path``, or its ``.partial`` file with ``atomic``."""
        return self._partial if self._partial is not None else self.path

    def step_complete(self, k: int, rec: StepRecord) -> None:
        """Write every signal of step k (k must follow the previous step)."""
        if self._thread_error is not None:
            exc = self._thread_error
            if isinstance(exc, OSError):
                self._failed = exc
                self._reported = True
                raise self._write_failure(exc, k)
            raise LogError(f"{self.path}: the writer thread failed: {exc}")
        if self._failed is not None:
            self._reported = True
            raise self._write_failure(self._failed, k)
        try:
            self._write_step(k, rec)
        except OSError as exc:
            self._failed = exc
            self._reported = True
            raise self._write_failure(exc, k) from None

    def _write_failure(self, exc: BaseException, k: int | None) -> LogError:
        """What a failed write means for the user: which log, which step, what is readable."""
        where = f"step {k}" if k is not None else "the end of the run"
        done = self._on_disk
        readable = f"steps 0..{done - 1} are on disk and readable" if done else "no step is on disk"
        return LogError(
            f"{self.path}: cannot write {where}: {_why(exc)}; {readable} "
            f"(bipform verify {self.path}; bipform recover {self.path} --out FIXED.mcap)"
        )

    def _drain(self) -> None:
        while True:
            item = self._queue.get()
            if item is None:
                return
            sealed, steps = item
            if self._thread_error is None:
                try:
                    self._write_chunk(sealed)
                    self._on_disk = steps
                except BaseException as exc:  # noqa: BLE001 - reported at the next call
                    self._thread_error = exc

    def _stop_thread(self) -> None:
        if self._thread is not None:
            self._queue.put(None)
            self._thread.join()
            self._thread = None

    def _write_step(self, k: int, rec: StepRecord) -> None:
        w, info = self._writer, self._info
        if w is None or info is None:
            raise LogError(f"{self.path}: step_complete({k}) before start()")
        if self._finished:
            raise LogError(f"{self.path}: step_complete({k}) after finish()")
        if k != self._next_k:
            raise LogError(f"{self.path}: step_complete got step {k}, expected {self._next_k}")
        if not self._state_law and rec.xhat is None:
            raise LogError(f"{self.path}: step {k}: law (50) record without xhat")
        t_ns = info.time_ns(k)
        t = k * info.Ts
        r = np.asarray(rec.r, dtype=float)
        yr = self._Cr @ r
        payloads = self._templated_payloads(f'{{"k":{k},"t":{t!r},"value":', r, yr, rec)
        if payloads is None:
            payloads = self._general_payloads(k, t, r, yr, rec)
        w.add_messages(self._channel_ids, payloads, t_ns, t_ns, k)
        self._next_k = k + 1
        # uncompressed chunk growth: payloads, record framing, message index entries
        framing = 31 + (16 if self.message_index else 0)
        self._chunk_bytes += sum(map(len, payloads)) + len(payloads) * framing
        if self._view is not None:
            self._chunk_bytes += self._view.step(k, t_ns, yr, rec) + 2 * framing
        now = time.monotonic()
        if self._chunk_bytes >= self.chunk_size or (
            self.flush_interval is not None and now - self._last_flush >= self.flush_interval
        ):
            self._flush()

    def _agent_signals(self, rec: StepRecord) -> tuple[Sequence[Any], ...]:
        """The per-agent signal lists of a record in writing order (x, y, u, eta, (xhat), e)."""
        if self._state_law:
            return rec.x, rec.y, rec.u, rec.eta, rec.e
        return rec.x, rec.y, rec.u, rec.eta, rec.xhat, rec.e  # type: ignore[return-value]

    def _templated_payloads(
        self, head: str, r: np.ndarray, yr: np.ndarray, rec: StepRecord
    ) -> list[bytes] | None:
        """Every payload of the step from the step template, with a fixed number of Python
        operations (the per-value work runs inside ``map``, ``set``, ``%`` and numpy).

        None when the general encoder must take the step: a vector that is not a 1-d
        float64 array of the channel's size, or a value (or e's norm) that is not finite.
        The compiled ``fill`` (when built) writes the same bytes in one call; what it
        declines comes here.
        """
        try:
            vectors = [r, yr, *chain.from_iterable(zip(*self._agent_signals(rec)))]
            # after the vectors' values: e_i's norms, then max_error
            errors = [*map(_tolist, map(vectors.__getitem__, self._errors_at))]
            extra = [*starmap(math.hypot, errors)]
            extra.append(max(map(abs, chain.from_iterable(errors)), default=0.0))
        except (AttributeError, TypeError, IndexError):  # not an array, 2-d, too few vectors
            return None
        fill = _FILL
        if fill is not None:
            template = (self._pieces, self._slots_i32, self._sizes_i32)
            out = fill(*template, head.encode(), vectors, extra)
            if out is not None:
                return out  # type: ignore[no-any-return]
        try:
            if set(map(_dtype, vectors)) != _FLOAT64:
                return None
            lists = [*map(_tolist, vectors)]
            if list(map(len, lists)) != self._sizes:
                return None
            values = list(chain.from_iterable(lists))
            values += extra
            if not math.isfinite(sum(values)):  # NaN, inf (or a sum overflowing)
                return None
        except (AttributeError, TypeError):  # not an array, 0-d
            return None
        # repr is the shortest round-trip text, what json.dumps writes for a float. Values
        # often repeat (within a step, from step to step): their texts are kept, except
        # for zeros (0.0 == -0.0 as keys), which are formatted each time.
        texts = self._reprs
        if len(texts) > _REPR_CACHE:
            texts.clear()
        strs = list(map(texts.get, values))
        if None in strs:
            new = set(compress(values, map(not_, strs)))
            new.discard(0.0)
            texts.update(zip(new, map(repr, new)))
            strs = list(map(texts.get, values))
            j = -1
            for _ in range(strs.count(None)):  # the zeros
                j = strs.index(None, j + 1)
                strs[j] = repr(values[j])
        text = self._template.replace(_HEAD, head) % tuple(map(strs.__getitem__, self._slots))
        return text.encode().split(_SEP.encode())

    def _general_payloads(
        self, k: int, t: float, r: np.ndarray, yr: np.ndarray, rec: StepRecord
    ) -> list[bytes]:
        """Every payload of the step, one ``json.dumps`` per message (any shape; non-finite
        values as ``null`` plus ``nonfinite``)."""

        def message(values: Any, **extra: Any) -> bytes:
            val, bad = encode_values(values)
            msg: dict[str, Any] = {"k": k, "t": t, "value": val, **extra}
            if bad:
                msg["nonfinite"] = bad
            return _dumps(msg)

        out = [message(r), message(yr)]
        worst = 0.0
        *signals, errors = self._agent_signals(rec)
        for idx in range(self._N):
            out.extend(message(sig[idx]) for sig in signals)
            el = np.asarray(errors[idx], dtype=np.float64).reshape(-1).tolist()
            norm = math.hypot(*el)
            out.append(message(el, norm=norm if math.isfinite(norm) else None))
            m = max(map(abs, el)) if el else 0.0
            if math.isnan(m) or math.isnan(worst) or any(map(math.isnan, el)):
                worst = math.nan
            else:
                worst = max(worst, m)
        scalar, bad = encode_values(np.array([worst]))
        msg: dict[str, Any] = {"k": k, "t": t, "value": scalar[0]}
        if bad:
            msg["nonfinite"] = bad
        out.append(_dumps(msg))
        return out

    def finish(self, result: RunResult) -> None:
        """Close the chunk, write ``bipform.result``, the summary and the footer; close."""
        if self._finished:
            return
        self._stop_thread()
        self._finished = True
        if self._writer is None:
            self._close_file()
            self._publish()
            return
        if self._failed is None and isinstance(self._thread_error, OSError):
            self._failed = self._thread_error
        if self._failed is not None:
            self._close_file()
            self._publish()
            if not self._reported:  # the run's error names it already otherwise
                raise self._write_failure(self._failed, None)
            return
        try:
            if self._view is not None:
                try:
                    self._view.finish(result)
                except Exception:  # noqa: BLE001 - the view must not cost the log its summary
                    pass
            self._seal()
            self._writer.close_chunk()
            self._writer.add_metadata(
                "bipform.result",
                {
                    "status": _str(result.status),
                    "completed": str(int(result.completed)),
                    "logged_steps": str(self._next_k),
                    "error": _str(result.error),
                    "stats": _json_text(_plain(result.stats)),
                    "converged": _str(result.converged),
                    "max_error_final": _str(result.max_error_final),
                    "steps_per_second": _str(result.steps_per_second),
                    "finished_utc": _utc_now(),
                },
            )
            self._seal(final=True)
            self._writer.finish()
            if self._file is not None:
                self._file.flush()
                if self.fsync:
                    os.fsync(self._file.fileno())
        except OSError as exc:
            self._failed = exc
            self._close_file()
            self._publish()
            raise self._write_failure(exc, None) from None
        finally:
            self._close_file()
        self._publish()

    def _publish(self) -> None:
        """Move the ``.partial`` file to its name (atomic); never replace another run's log
        without ``overwrite``: take ``<stem>-<run id>.mcap`` then."""
        part, self._partial = self._partial, None
        if part is None or not part.exists():
            return
        if self.overwrite:
            os.replace(part, self.path)
            return
        run_id = self._info.run_id if self._info is not None else str(os.getpid())
        for cand in (self.path, self.path.with_name(f"{self.path.stem}-{run_id}.mcap")):
            try:
                os.link(part, cand)  # fails if cand exists: no run's log is replaced
            except FileExistsError:
                continue
            except OSError:
                os.replace(part, cand)  # no hard links here (some file systems)
                self.final_path = cand
                return
            os.unlink(part)
            self.final_path = cand
            return
        self.final_path = part  # both names taken: the log stays where it was written

    def close(self) -> None:
        """Finish with status "error" if the run never called :meth:`finish`."""
        self.__exit__(None, None, None)

    def abandon(self) -> None:
        """Write the complete steps held in memory and close the file unfinished (no result
        record, no summary): a truncated log, left at :attr:`writing_path`, as after a kill.
        For a writer whose run went away without :meth:`finish` (the log process)."""
        if self._finished or self._writer is None or self._failed is not None:
            self._close_file()
            return
        self._finished = True
        try:
            self._stop_thread()
            self._flush()
            self._stop_thread()
        finally:
            self._close_file()

    # -- internals ------------------------------------------------------------------------
    def _flush(self) -> None:
        """Close the chunk: write it (here, or in the writer thread) and flush the file."""
        assert self._writer is not None
        self._seal()
        sealed = self._writer.seal_chunk()  # None if it has no messages
        self._chunk_bytes = 0
        self._last_flush = time.monotonic()
        if sealed is None or not self.threaded:
            self._write_chunk(sealed)
            self._on_disk = self._next_k
            return
        if self._thread is None:
            self._thread = threading.Thread(target=self._drain, name="bipform-mcap", daemon=True)
            self._thread.start()
        self._queue.put((sealed, self._next_k))  # waits while two chunks are not yet written

    def _seal(self, *, final: bool = False) -> None:
        """End the open chunk with a seal over everything since the last one (when sealing
        and the chunk has step messages, or ``final``: the seal after ``bipform.result``)."""
        w, info = self._writer, self._info
        if self._sealer is None or w is None or info is None:
            return
        if final or w.open_messages:
            t_ns = info.time_ns(max(self._next_k - 1, 0))
            self._sealer.seal_chunk(w, self._seal_channel, self._next_k, t_ns, final=final)

    def _write_chunk(self, sealed: SealedChunk | None) -> None:
        assert self._writer is not None and self._file is not None
        if sealed is not None:
            self._writer.write_chunk(sealed)
        self._file.flush()
        if self.fsync:
            os.fsync(self._file.fileno())
        self.bytes_written = self._writer.position

    def _close_file(self) -> None:
        if self._file is not None:
            try:
                self.bytes_written = self._file.tell()
                self._file.close()
            except OSError:
                if self._failed is None:
                    raise
                # the disk is still full: what the buffer held is lost, the file is
                # closed anyway (it ends inside a record: a truncated log)
            finally:
                self._file = None


def _why(exc: BaseException) -> str:
    """An OSError as the user needs it: "No space left on device (ENOSPC)"."""
    if isinstance(exc, OSError) and exc.errno is not None:
        import errno

        name = errno.errorcode.get(exc.errno, str(exc.errno))
        hint = " (the file system is full)" if exc.errno in (errno.ENOSPC, errno.EDQUOT) else ""
        if exc.errno == errno.EFBIG:
            hint = " (a file size limit, e.g. ulimit -f)"
        return f"{exc.strerror or exc} [{name}]{hint}"
    return str(exc)


def _plain(obj: Any) -> Any:
    """Stats as plain JSON types (numpy scalars and arrays converted, keys as strings)."""
    if isinstance(obj, Mapping):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, (str, int, float, bool)) or obj is None:
        return obj
    return str(obj)


# ----------------------------------------------------------------------------------- reader


@dataclass
class ChannelData:
    """Every message of one topic, in file order (duplicates kept, to be detected).

    steps, sequences, log_times, publish_times : (M,) int64; values : (M, size) float64.
    """

    topic: str
    agent: int | None
    signal: str
    metadata: dict[str, str]
    steps: np.ndarray
    sequences: np.ndarray
    log_times: np.ndarray
    publish_times: np.ndarray
    values: np.ndarray
    extra: dict[str, list[Any]] = field(default_factory=dict)
    schema_name: str = ""
    schema_encoding: str = ""

    @property
    def size(self) -> int:
        return int(self.values.shape[1]) if self.values.ndim == 2 else 0

    def series(self, K: int) -> np.ndarray:
        """(K, size) values indexed by step, NaN where a step is missing (first copy wins)."""
        out = np.full((K, self.size), np.nan)
        seen = np.zeros(K, dtype=bool)
        for row, k in enumerate(self.steps):
            if 0 <= k < K and not seen[k]:
                out[k] = self.values[row]
                seen[k] = True
        return out

    def present(self, K: int) -> np.ndarray:
        """(K,) bool: which steps 0..K-1 have at least one message."""
        mask = np.zeros(K, dtype=bool)
        ks = self.steps[(self.steps >= 0) & (self.steps < K)]
        mask[ks] = True
        return mask


@dataclass
class AttachmentData:
    name: str
    media_type: str
    data: bytes
    log_time: int = 0
    create_time: int = 0

    @property
    def text(self) -> str:
        return self.data.decode("utf-8")

    @property
    def sha256(self) -> str:
        return hashlib.sha256(self.data).hexdigest()


@dataclass
class LogData:
    """What :func:`read_log` gives back.

    ``metadata`` holds the raw records (name -> str dict; a name written twice keeps the
    last); ``run``, ``scenario_info``, ``design``, ``result``, ``fmus`` and ``versions`` are
    the parsed ones. ``truncated`` is True when the file has no footer (killed writer,
    cut file) or a record could not be read; ``problems`` says what and where. ``channels``
    holds the signal channels; ``views`` counts the messages of each Foxglove view channel
    (scene, events, status), which are not decoded. Seal messages (``/bipform/seal``) are not
    a channel here: ``seals`` counts them, unchecked.
    """

    path: Path
    header: dict[str, str]
    metadata: dict[str, dict[str, str]]
    attachments: dict[str, AttachmentData]
    channels: dict[str, ChannelData]
    truncated: bool
    problems: list[str]
    bytes_total: int
    bytes_read: int
    message_count: int
    log_time_order_ok: bool
    first_disorder: str | None = None
    seals: int = 0
    views: dict[str, int] = field(default_factory=dict)
    #: what the file's CRCs and embedded documents say is wrong with its bytes (a file
    #: changed after it was written): data section CRC, summary CRC, unparsable metadata
    integrity: list[str] = field(default_factory=list)

    # -- parsed metadata ----------------------------------------------------------------
    @property
    def run(self) -> dict[str, Any]:
        """``bipform.run`` with its numbers parsed (a value that does not parse is left out;
        :func:`read_log` names it in ``integrity``)."""
        raw = self.metadata.get("bipform.run", {})
        out: dict[str, Any] = dict(raw)
        for key, kind in (("steps", int), ("Ts_ns", int), ("N", int), ("Ts", float)):
            if key in raw:
                try:
                    out[key] = kind(raw[key])
                except ValueError:
                    del out[key]
        if "forced" in raw:
            out["forced"] = raw["forced"] == "true"
        return out

    @property
    def scenario_info(self) -> dict[str, str]:
        return dict(self.metadata.get("bipform.scenario", {}))

    @property
    def design(self) -> dict[str, Any] | None:
        """The parsed ``bipform.design`` (None if absent or not a JSON object)."""
        raw = self.metadata.get("bipform.design")
        obj = None if raw is None else _json_object(raw.get("json"))
        return obj

    @property
    def versions(self) -> dict[str, str]:
        return dict(self.metadata.get("bipform.versions", {}))

    @property
    def fmus(self) -> dict[str, dict[str, Any]]:
        """Participant -> its FMU record (entries that are not JSON objects are left out)."""
        out = {}
        for k, v in self.metadata.get("bipform.fmus", {}).items():
            obj = _json_object(v)
            if obj is not None:
                out[k] = obj
        return out

    @property
    def result(self) -> dict[str, Any] | None:
        raw = self.metadata.get("bipform.result")
        if raw is None:
            return None
        out: dict[str, Any] = {k: (v if v != "" else None) for k, v in raw.items()}
        for key, kind in (
            ("completed", int),
            ("logged_steps", int),
            ("max_error_final", float),
            ("steps_per_second", float),
        ):
            if out.get(key) is not None:
                try:
                    out[key] = kind(out[key])
                except ValueError:
                    out[key] = None
        if out.get("converged") is not None:
            out["converged"] = out["converged"] == "true"
        out["stats"] = (_json_object(raw["stats"]) or {}) if raw.get("stats") else {}
        return out

    @property
    def law(self) -> str:
        return str(self.run.get("law", "state"))

    @property
    def N(self) -> int:
        if "N" in self.run:
            return int(self.run["N"])
        agents = [c.agent for c in self.channels.values() if c.agent is not None]
        return max(agents, default=0)

    @property
    def Ts(self) -> float:
        return float(self.run.get("Ts", 0.0))

    @property
    def Ts_ns(self) -> int:
        return int(self.run.get("Ts_ns", round(self.Ts * 1e9)))

    @property
    def spec_name(self) -> str | None:
        name = self.scenario_info.get("spec_file")
        if name and name in self.attachments:
            return name
        for a in self.attachments.values():
            if a.media_type == "application/toml":
                return a.name
        return None

    @property
    def spec_text(self) -> str | None:
        name = self.spec_name
        return None if name is None else self.attachments[name].text

    def scenario(self) -> Scenario:
        """The embedded scenario, parsed (raises SpecError / LogError)."""
        from ..spec import loads_scenario

        text = self.spec_text
        if text is None:
            raise LogError(f"{self.path}: the log has no spec attachment")
        sc = loads_scenario(text, source=f"{self.path.name}:{self.spec_name}")
        ident = self.metadata.get("bipform.identified")
        if ident:
            from ..plants.thirdparty import apply_identification

            sc = apply_identification(sc, dict(ident))
        return sc

    # -- signals -----------------------------------------------------------------------
    @property
    def steps_expected(self) -> int:
        """K: completed steps from ``bipform.result``, else the run's planned steps."""
        res = self.result
        if res is not None and res.get("completed") is not None:
            return int(res["completed"])
        return int(self.run.get("steps", self.steps_seen))

    @property
    def steps_seen(self) -> int:
        """1 + the largest step in any channel (0 for an empty log)."""
        return max(
            (int(c.steps.max()) + 1 for c in self.channels.values() if c.steps.size), default=0
        )

    def complete_steps(self, topics: Sequence[str] | None = None) -> int:
        """Number of leading steps 0..n-1 that every expected topic has."""
        topics = list(topics) if topics is not None else expected_topics(self.N, self.law)
        K = max(self.steps_seen, 0)
        if K == 0:
            return 0
        mask = np.ones(K, dtype=bool)
        for t in topics:
            ch = self.channels.get(t)
            if ch is None:
                return 0
            mask &= ch.present(K)
        missing = np.flatnonzero(~mask)
        return int(missing[0]) if missing.size else K

    def series(self, topic: str, K: int | None = None) -> np.ndarray:
        """(K, size) values of ``topic`` by step (NaN where missing); K defaults to steps_seen."""
        K = self.steps_seen if K is None else K
        ch = self.channels.get(topic)
        if ch is None:
            raise LogError(f"{self.path}: the log has no topic {topic}")
        return ch.series(K)

    def agent(self, i: int, signal: str, K: int | None = None) -> np.ndarray:
        return self.series(f"/agent/{i}/{signal}", K)

    def leader(self, signal: str = "r", K: int | None = None) -> np.ndarray:
        return self.series(f"/leader/{signal}", K)

    def stack(self, signal: str, K: int | None = None) -> np.ndarray:
        """(K, N, size) of an agent signal with the same size for every agent."""
        return np.stack([self.agent(i, signal, K) for i in range(1, self.N + 1)], axis=1)


def _json_object(text: Any) -> dict[str, Any] | None:
    """``text`` parsed as a JSON object, or None (not a string, not JSON, not an object)."""
    if not isinstance(text, str):
        return None
    try:
        obj = json.loads(text)
    except ValueError:
        return None
    return obj if isinstance(obj, dict) else None


def check_integrity(data: bytes, framed: Sequence[tuple[int, int, int]], footer: bool) -> list[str]:
    """What the file's own checksums say: the Data End record's CRC-32 of the data section
    and the footer's CRC-32 of the summary section (a zero CRC means "not computed", as the
    MCAP specification says). A file without a footer has no such CRCs to check (it is
    truncated, which the reader reports apart)."""
    if not footer:
        return []
    out: list[str] = []
    ends = [(start, end) for op, start, end in framed if op == _OP_DATA_END]
    if not ends:
        out.append("no Data End record before the footer")
    else:
        start, end = ends[0]
        if end - start >= 13:
            (want,) = struct.unpack_from("<I", data, start + 9)
            if want and zlib.crc32(data[:start]) != want:
                out.append(
                    f"data section CRC mismatch (bytes 0..{start}): the file was changed "
                    "after it was written"
                )
        else:
            out.append(f"Data End record at byte {start} too short")
    fstart, fend = framed[-1][1], framed[-1][2]
    if fend - fstart < 9 + 20:
        out.append(f"footer at byte {fstart} too short")
        return out
    summary_start, _offsets, want = struct.unpack_from("<QQI", data, fstart + 9)
    if want:
        first = summary_start if 0 < summary_start <= fstart else fstart
        if zlib.crc32(data[first : fstart + 9 + 16]) != want:
            out.append("summary CRC mismatch: the file's summary or footer was changed")
    return out


def scan_records(data: bytes) -> tuple[list[tuple[int, int, int]], bool, str | None]:
    """Frame the records of an MCAP byte string without decoding them.

    Returns (records as (opcode, start, end) byte offsets, footer_seen, problem). Stops at
    the first record whose length runs past the end of the data (a truncated file).
    """
    if len(data) < len(_MAGIC) and _MAGIC.startswith(data):
        return [], False, f"file ends inside the MCAP magic ({len(data)} bytes)"
    if data[: len(_MAGIC)] != _MAGIC:
        raise LogError("not an MCAP file (bad magic)")
    out: list[tuple[int, int, int]] = []
    pos = len(_MAGIC)
    n = len(data)
    while True:
        if pos == n:
            return out, False, f"file ends after {pos} bytes without a footer"
        if pos + 9 > n:
            return out, False, f"incomplete record header at byte {pos}"
        opcode = data[pos]
        (length,) = struct.unpack_from("<Q", data, pos + 1)
        end = pos + 9 + length
        if end > n:
            return out, False, f"record (opcode 0x{opcode:02x}) at byte {pos} cut at {n} of {end}"
        out.append((opcode, pos, end))
        pos = end
        if opcode == _OP_FOOTER:
            if data[pos : pos + len(_MAGIC)] != _MAGIC:
                return out, True, "the footer is not followed by the closing magic"
            return out, True, None


def _decode_record(body: bytes) -> Iterator[Any]:
    """Decode one framed record (a chunk yields its schemas, channels and messages)."""
    reader = StreamReader(io.BytesIO(body), skip_magic=True, validate_crcs=True)
    it = reader.records
    while True:
        try:
            rec = next(it)
        except (StopIteration, McapError):
            # McapError: EndOfFile after the single record.
            return
        yield rec


def read_log(path: str | os.PathLike[str], *, skip_damaged: bool = False) -> LogData:
    """Read a bipform MCAP log, complete or truncated.

    The file is read sequentially (no summary needed); reading stops at the first
    incomplete record. A chunk that fails to decompress or to pass its CRC is skipped and
    named in ``problems``. ``skip_damaged``: when the file's own CRCs (data section, summary)
    say it was changed after it was written, read only its metadata and attachments, not
    its chunks (``verify`` checks nothing else of such a file). Raises :class:`LogError`
    only when the file cannot be opened or is not MCAP at all.
    """
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise LogError(f"{p}: cannot read: {exc.strerror or exc}") from None
    try:
        framed, footer, problem = scan_records(data)
    except LogError as exc:
        raise LogError(f"{p}: {exc}") from None
    problems = [problem] if problem else []
    truncated = not footer or problem is not None

    header: dict[str, str] = {}
    metadata: dict[str, dict[str, str]] = {}
    attachments: dict[str, AttachmentData] = {}
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    rows: dict[int, dict[str, list[Any]]] = {}
    view_ids: set[int] = set()  # the Foxglove view channels (foxglove.py): not signals
    views: dict[str, int] = {}
    message_count = 0
    seal_ids: set[int] = set()
    seals = 0
    last_time = -1
    order_ok = True
    first_disorder = None
    in_data = True
    bytes_read = framed[-1][2] if framed else min(len(data), len(_MAGIC))

    integrity = check_integrity(data, framed, footer)
    skip = frozenset({0x06, 0x03, 0x04}) if skip_damaged and integrity else frozenset()
    for opcode, start, end in framed:
        if opcode == _OP_DATA_END:
            in_data = False
            continue
        if opcode not in _DECODED or (not in_data and opcode not in (0x03, 0x04)):
            continue  # indexes, statistics; in the summary only schemas/channels matter
        if opcode in skip:
            continue
        try:
            decoded = list(_decode_record(data[start:end]))
        except Exception as exc:  # noqa: BLE001 - a corrupt record must not stop the reader
            problems.append(f"record (opcode 0x{opcode:02x}) at byte {start}: {exc}")
            truncated = True
            continue
        if opcode == 0x06 and not decoded:  # a chunk that yields nothing
            problems.append(f"unreadable chunk at byte {start}")
            truncated = True
        for rec in decoded:
            if isinstance(rec, Header):
                header = {"profile": rec.profile, "library": rec.library}
            elif isinstance(rec, Schema):
                schemas.setdefault(rec.id, rec)
            elif isinstance(rec, Channel):
                if rec.topic == SEAL_TOPIC:
                    seal_ids.add(rec.id)
                    continue
                channels.setdefault(rec.id, rec)
                if rec.metadata.get("bipform.view") == VIEW_METADATA["bipform.view"]:
                    view_ids.add(rec.id)
            elif isinstance(rec, Metadata):
                metadata[rec.name] = dict(rec.metadata)
            elif isinstance(rec, Attachment):
                attachments[rec.name] = AttachmentData(
                    rec.name, rec.media_type, bytes(rec.data), rec.log_time, rec.create_time
                )
            elif isinstance(rec, Message) and rec.channel_id in view_ids:
                view = channels[rec.channel_id].topic
                views[view] = views.get(view, 0) + 1
                if rec.log_time < last_time and order_ok:
                    order_ok = False
                    first_disorder = f"{view} seq {rec.sequence}: log time {rec.log_time} ns"
                last_time = max(last_time, rec.log_time)
            elif isinstance(rec, Message):
                if rec.channel_id in seal_ids:
                    seals += 1  # checked by seal.check_seals (bipform verify --key)
                    continue
                message_count += 1
                if rec.log_time < last_time and order_ok:
                    order_ok = False
                    ch = channels.get(rec.channel_id)
                    first_disorder = (
                        f"{ch.topic if ch else rec.channel_id} seq {rec.sequence}: log time "
                        f"{rec.log_time} ns after {last_time} ns"
                    )
                last_time = max(last_time, rec.log_time)
                slot = rows.setdefault(
                    rec.channel_id,
                    {"k": [], "seq": [], "lt": [], "pt": [], "v": [], "extra": []},
                )
                try:
                    obj = json.loads(rec.data)
                    vec = decode_values(obj["value"], obj.get("nonfinite"))
                    k = int(obj.get("k", rec.sequence))
                except (ValueError, KeyError, TypeError) as exc:
                    problems.append(
                        f"channel {rec.channel_id} seq {rec.sequence}: bad payload ({exc})"
                    )
                    continue
                slot["k"].append(k)
                slot["seq"].append(rec.sequence)
                slot["lt"].append(rec.log_time)
                slot["pt"].append(rec.publish_time)
                slot["v"].append(vec)
                if "norm" in obj:
                    slot["extra"].append(obj["norm"])

    out_channels: dict[str, ChannelData] = {}
    for cid, ch in channels.items():
        if cid in view_ids:
            continue
        slot = rows.get(cid, {"k": [], "seq": [], "lt": [], "pt": [], "v": [], "extra": []})
        agent, signal = parse_topic(ch.topic)
        size_text = ch.metadata.get("size", "")
        size = int(size_text) if size_text.isascii() and size_text.isdigit() else None
        vals = slot["v"]
        if vals:
            width = max(v.size for v in vals)
            mat = np.full((len(vals), width), np.nan)
            for row, v in enumerate(vals):
                mat[row, : v.size] = v
        else:
            mat = np.zeros((0, size or 0))
        extra = {"norm": slot["extra"]} if slot["extra"] else {}
        out_channels[ch.topic] = ChannelData(
            topic=ch.topic,
            agent=agent,
            signal=signal,
            metadata=dict(ch.metadata),
            steps=np.array(slot["k"], dtype=np.int64),
            sequences=np.array(slot["seq"], dtype=np.int64),
            log_times=np.array(slot["lt"], dtype=np.int64),
            publish_times=np.array(slot["pt"], dtype=np.int64),
            values=mat,
            extra=extra,
            schema_name=schemas[ch.schema_id].name if ch.schema_id in schemas else "",
            schema_encoding=schemas[ch.schema_id].encoding if ch.schema_id in schemas else "",
        )
    for name, fields in (("bipform.design", ("json",)), ("bipform.result", ("stats",))):
        for key in fields:
            text = metadata.get(name, {}).get(key)
            if text and _json_object(text) is None:
                integrity.append(f"metadata {name}.{key} is not a JSON object")
    for part, text in metadata.get("bipform.fmus", {}).items():
        if _json_object(text) is None:
            integrity.append(f"metadata bipform.fmus.{part} is not a JSON object")
    for name, keys in (
        ("bipform.run", ("steps", "Ts_ns", "N", "Ts")),
        ("bipform.result", ("completed", "logged_steps")),
    ):
        for key in keys:
            text = metadata.get(name, {}).get(key)
            if text:
                try:
                    float(text) if key == "Ts" else int(text)
                except ValueError:
                    integrity.append(f"metadata {name}.{key} = {text!r} is not a number")
    fmt = metadata.get("bipform.run", {}).get("log_format", LOG_FORMAT)
    if fmt != LOG_FORMAT:
        raise LogError(
            f"{p}: log format {fmt!r}; this bipform reads log format {LOG_FORMAT} (specs/log.md)"
        )
    return LogData(
        path=p,
        header=header,
        metadata=metadata,
        attachments=attachments,
        channels=out_channels,
        truncated=truncated,
        problems=problems,
        bytes_total=len(data),
        bytes_read=bytes_read,
        message_count=message_count,
        log_time_order_ok=order_ok,
        first_disorder=first_disorder,
        seals=seals,
        views=views,
        integrity=integrity,
    )

"""bipform wire protocol, version 2: every message of a run, authenticated per receiver.

Byte layout (``specs/protocol.md`` section 5)
---------------------------------------------
All integers little endian. One message is ``header (36 B) | payload (L B) | T MAC
entries (36 B each)``:

======  =====  ======  ==================================================================
offset  size   type    field
======  =====  ======  ==================================================================
0       4      bytes   magic ``b"BIPF"``
4       1      u8      protocol version, 2
5       1      u8      kind (table below)
6       2      u16     flags; bit 0 = REPEAT (a retransmission, see below); others 0
8       4      u32     sender: node id of the author (0 = orchestrator / leader)
12      4      u32     subject: node id whose key the message belongs to
16      8      u64     k: the step (CONTROL / STATS / BEAT: a sequence number)
24      8      bytes   run tag: ``SHA-256(run_id as ASCII)[:8]``
32      4      u32     L, payload length in bytes
36      L      bytes   payload: ``L / 8`` float64 (little endian) or a UTF-8 JSON object
36+L    36 T   bytes   per receiver r (ascending): ``r`` (u32) | ``HMAC-SHA256(key, bytes[:36+L])``
======  =====  ======  ==================================================================

The key of each entry is that of the channel between the sender and r (:func:`channel_of`;
``link/<j>-><i>`` for ETA, ``orch/<i>`` between the orchestrator and agent i, ``fmu/<p>``
for plant hosting, the process's join key for JOIN / CONFIG), derived from the run secret
with :func:`hkdf_sha256` (:mod:`bipform.agents.peer.keyring`), so a peer can sign only as
itself. Receivers ``>= FMU_BASE`` (2^31) are plant hosts. Signers and verifiers take a key
ring (``key(channel)``, ``receivers(kind, sender, subject)``). Only the first 5 bytes (magic,
version) are fixed across protocol versions.

Kinds (key expressions: :mod:`bipform.agents.peer.keys`)

==  ========  ============================  ==============  =======  ===========================
#   name      key                           sender/subject  payload  k
==  ========  ============================  ==============  =======  ===========================
1   ETA       ``agent/<i>/eta``             i / i           float64  eta_i(k); i = 0: r(k)
2   U         ``agent/<i>/u``               i / i           float64  u_i(k) | eta_i(k) | xhat_i(k)
3   MEAS      ``plant/<i>/meas``            0 / i           float64  x_i(k) / y_i(k-1); empty: none
4   JOIN      query on ``config/agent/i``   i / i           JSON     0
5   CONFIG    reply to JOIN                 0 / i           JSON     0 (``AgentConfig.to_json``)
6   READY     ``agent/<i>/u``               i / i           JSON     0
7   CONTROL   ``control``                   0 / 0           JSON     sequence number
8   STATS     ``agent/<i>/u``               i / i           JSON     the requesting CONTROL's k
9   ERROR     ``agent/<i>/u``               i / i           JSON     the step that failed
20  BEAT      ``agent/<i>/u``               i / i           JSON     sequence number (liveness)
==  ========  ============================  ==============  =======  ===========================

Plant hosting (kinds 10-19; an agent never subscribes to their keys). A plant host
(``bipform plant-host``, :mod:`bipform.orchestrator.plants.host`) serves FMUs of participants
p (0 = the leader, i = follower i) to the orchestrator's
:class:`~bipform.orchestrator.plants.host.RemotePlant`:

==  ============  ==========================  =======  =======  ===============================
#   name          key                         snd/sub  payload  k
==  ============  ==========================  =======  =======  ===============================
10  PLANT_JOIN    query on ``config/plants``  0 / 0    JSON     0
11  PLANT_CONFIG  reply to PLANT_JOIN         0 / 0    JSON     0
12  PLANT_INIT    ``fmu/<p>/call``            0 / p    JSON     call number n (1, 2, 3, ...)
13  PLANT_OUT     ``fmu/<p>/call``            0 / p    float64  n; payload ``step | u``
14  PLANT_GET     ``fmu/<p>/call``            0 / p    float64  n; payload ``step | u``
15  PLANT_STEP    ``fmu/<p>/call``            0 / p    float64  n; payload ``step | u``
16  PLANT_END     ``fmu/<p>/call``            0 / p    JSON     n
17  PLANT_VALUES  ``fmu/<p>/reply``           p / p    float64  the n of the call answered
18  PLANT_INFO    ``fmu/<p>/reply``           p / p    JSON     the n of the call answered
19  PLANT_ERROR   ``fmu/<p>/reply``           p / p    JSON     the n of the call answered
==  ============  ==========================  =======  =======  ===============================

Each call is answered by exactly one reply with the call's n. Calls on ``fmu/<p>/call`` form
one sequence per participant, one call at a time: a host accepts only n = the last accepted
n + 1 (a replay is ``stale``, a skipped number ``future``); the orchestrator accepts a reply
only with the n of the call it waits for. The
float calls carry the lock-step step number as their first value (exact in float64), then
the inputs u (m values, or none: inputs unchanged):

- PLANT_OUT: set u (if given), then VALUES = y (``FmuPlant.get_outputs``: feedthrough);
- PLANT_GET: set u (if given), then VALUES = y | x (``FmuPlant.get``);
- PLANT_STEP: set u (if given), doStep(step) (step*Ts -> (step+1)*Ts), then VALUES = y | x
  after the step (what the next ``get()`` returns, so one round trip per step suffices).

JSON payloads of plant hosting:

- PLANT_JOIN ``{"participants": {name: {"sha256": hex, "fmu": file name}}, "host": label,
  "process": label, "pid", "protocol": 2}``
- PLANT_CONFIG ``{"plants": {name: {"index": p, "inputs", "outputs", "states", "sizes",
  "Ts", "start_values", "has_feedthrough"}}, "run", "protocol": 2, "timeout": s, "keys"}``: what
  :class:`~bipform.orchestrator.plants.fmu.FmuPlant` needs; an unknown participant or an FMU whose
  SHA-256 differs from the orchestrator's is refused with a Zenoh error reply naming both.
- PLANT_INIT ``{"step": 0}`` -> PLANT_INFO ``{"participant", "host", "pid", "sha256", "fmi"}``
  once the FMU is instantiated and initialised; PLANT_END ``{"reason": text, "step": k}``
  -> PLANT_INFO ``{"participant", "host", "pid", "counts"}`` once it is terminated.
- PLANT_ERROR ``{"error": the FMU's message, "participant", "host", "pid", "step", "call"}``.

JSON payloads (UTF-8, no NaN / Infinity):

- JOIN ``{"agent": i, "agents": [ids hosted by the process], "process": label, "pid",
  "host", "protocol": 2}``
- CONFIG ``{"config": AgentConfig.to_json(), "run": run_id, "protocol": 2, "timeout": s,
  "keys": sealed}`` (floats in JSON round-trip exactly, so the agent's matrices are
  bit-identical; ``keys``: :mod:`bipform.agents.peer.sealing`)
- READY ``{"agents": [...], "pid"}``; STATS ``{"agents": {"<i>": counts}, "process": counts,
  "pid"}`` (counts as returned by :meth:`Verifier.counts`); ERROR ``{"error": text, "step": k}``
- CONTROL ``{"cmd": "probe" | "start" | "stats" | "stop" | "abort", "reason": text}``

U payload: ``m_i`` floats u_i(k), ``h`` floats eta_i(k), then ``n_i`` floats xhat_i(k) for law
(50) only. MEAS payload: ``n_i`` floats x_i(k) (law 16), or ``p_i`` floats y_i(k-1) (law 50,
empty at k = 0). ETA payload: ``h`` floats.

Verification
------------
Each receiver owns a :class:`Verifier` (per receiver id). Checks, in this order (the first failure
drops the message and counts it under its reason): size >= 6 B and magic (``malformed``);
version (``version``); size >= 72 B and whole MAC entries after L bytes (``malformed``); run
tag (``foreign_run``); this receiver's entry and its MAC (``bad_mac``); flags
(``malformed``); kind (``wrong_kind``); sender and subject (``wrong_sender``); payload
(``malformed``); k (``future``, ``stale``, ``duplicate``).

=================  ================================================================
reason             when
=================  ================================================================
``malformed``      shorter than 72 B, wrong magic, L disagrees with the length, unknown
                   flag bits, float payload not a multiple of 8 B, wrong number of
                   floats, NaN or infinity, JSON that is not an object
``version``        version byte is not 2 (at a join this raises :class:`ProtocolError`
                   naming both versions instead)
``foreign_run``    run tag is not this run's
``bad_mac``        no entry for this receiver, no key of its channel, or its MAC does not
                   verify (wrong key, any byte changed, signed by someone else)
``wrong_kind``     kind not expected on the key it arrived on
``wrong_sender``   sender or subject is not the one the key belongs to
``future``         k beyond the receiver's window
``stale``          k older than the window, or older than the last accepted k of the stream
``duplicate``      same (kind, sender, subject) stream and same k as already accepted
=================  ================================================================

Windows used by the peers: an agent at step k accepts MEAS k..k+1 and ETA k..k+2 (the most
a neighbour can be ahead in the lock-step); the orchestrator accepts U of the current step
only.

A *stream* is (kind, sender, subject); its k must increase. A stale or duplicate message
that carries the REPEAT flag (join-time retransmissions of eta_i(0), READY) is dropped and
counted under ``repeats`` instead of being rejected. Accepted messages are counted under
``accepted``. :meth:`Verifier.counts` returns ``{"accepted": n, "repeats": n,
"rejected": {reason: n}}``.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import math
import os
import struct
import sys
from collections.abc import Callable, Sequence
from enum import IntEnum
from typing import Any, NamedTuple

import numpy as np

from ...errors import ProtocolError

__all__ = [
    "MAGIC",
    "VERSION",
    "HEADER_SIZE",
    "TAG_SIZE",
    "FLAG_REPEAT",
    "REASONS",
    "Kind",
    "Message",
    "Signer",
    "Verifier",
    "hkdf_sha256",
    "is_kind_at_step",
    "peek_kind",
    "peek_json_field",
    "step_tag",
    "run_tag",
    "FMU_BASE",
    "channel_of",
    "ENTRY_SIZE",
    "peek_version",
    "check_version",
    "secret_from_hex",
]

MAGIC = b"BIPF"
VERSION = 2
_HEADER = struct.Struct("<4sBBHIIQ8sI")
HEADER_SIZE = _HEADER.size  # 36
TAG_SIZE = 32
ENTRY_SIZE = 4 + TAG_SIZE  # one MAC: receiver (u32) | HMAC-SHA256
FLAG_REPEAT = 0x0001
_KNOWN_FLAGS = FLAG_REPEAT
MIN_SECRET = 16
#: receiver ids >= FMU_BASE name plant hosts: FMU_BASE + p is the host serving participant p
FMU_BASE = 0x8000_0000

REASONS = (
    "malformed",
    "version",
    "foreign_run",
    "bad_mac",
    "wrong_kind",
    "wrong_sender",
    "future",
    "stale",
    "duplicate",
)


class Kind(IntEnum):
    ETA = 1
    U = 2
    MEAS = 3
    JOIN = 4
    CONFIG = 5
    READY = 6
    CONTROL = 7
    STATS = 8
    ERROR = 9
    PLANT_JOIN = 10
    PLANT_CONFIG = 11
    PLANT_INIT = 12
    PLANT_OUT = 13
    PLANT_GET = 14
    PLANT_STEP = 15
    PLANT_END = 16
    PLANT_VALUES = 17
    PLANT_INFO = 18
    PLANT_ERROR = 19
    BEAT = 20


_FLOAT_KINDS = frozenset(
    {
        int(Kind.ETA),
        int(Kind.U),
        int(Kind.MEAS),
        int(Kind.PLANT_OUT),
        int(Kind.PLANT_GET),
        int(Kind.PLANT_STEP),
        int(Kind.PLANT_VALUES),
    }
)
_KINDS = {int(kd): kd for kd in Kind}
_MIN_SIZE = HEADER_SIZE + ENTRY_SIZE
_HEADER_UNPACK = _HEADER.unpack_from
try:  # OpenSSL's one-shot HMAC without the hmac module's Python frame (what hmac.digest calls)
    from _hashlib import hmac_digest as _hmac_digest
except ImportError:  # pragma: no cover - a Python built without OpenSSL
    _hmac_digest = hmac.digest  # type: ignore[assignment]
_compare_digest = hmac.compare_digest
_isfinite = np.isfinite
_all = np.logical_and.reduce
_K_PACK = struct.Struct("<Q").pack
_LEN = struct.Struct("<I")  # L, the header's last field (offset 32)
_K_UNPACK = struct.Struct("<Q").unpack_from
_U32 = struct.Struct("<I")
_LITTLE = sys.byteorder == "little"  # ndarray.tobytes() is then already "<f8"


def _native_wire() -> Any:
    """The compiled step path (agents/peer/_wirefast.c), or None: not built, turned off with
    ``BIPFORM_NATIVE_WIRE=0``, or a big-endian host. It gives the same bytes and verdicts as
    the Python path of FloatEncoder / FloatStream, which it hands every unusual case."""
    if os.environ.get("BIPFORM_NATIVE_WIRE", "1") == "0" or not _LITTLE:
        return None
    try:
        from . import _wirefast  # type: ignore[attr-defined]
    except ImportError:
        return None
    if getattr(_wirefast, "VERSION", 1) != VERSION:
        return None  # an extension built for another layout: the Python path
    return _wirefast


_NATIVE = _native_wire()
#: whether float streams built now sign and check in C (see _native_wire)
NATIVE = _NATIVE is not None


def hkdf_sha256(secret: bytes, info: bytes, *, salt: bytes = b"bipform", length: int = 32) -> bytes:
    """HKDF-SHA256 (RFC 5869): extract with ``salt``, expand to ``length`` bytes for ``info``.

    The one key-derivation function of the project: every key derived from a run secret (per
    process, per link, the log seal) is ``hkdf_sha256(secret, label)`` with a label that names
    what the key is for, so two uses never share a key.
    """
    if not 1 <= length <= 255 * 32:
        raise ValueError(f"hkdf length: expected 1..{255 * 32} bytes, got {length}")
    prk = hmac.digest(salt, secret, "sha256")
    out, block = b"", b""
    for counter in range(1, -(-length // 32) + 1):
        block = hmac.digest(prk, block + info + bytes([counter]), "sha256")
        out += block
    return out[:length]


def run_tag(run_id: str) -> bytes:
    """The 8-byte run tag of the header: ``SHA-256(run_id)[:8]``."""
    return hashlib.sha256(run_id.encode("ascii")).digest()[:8]


def secret_from_hex(text: str, *, source: str = "secret") -> bytes:
    """Parse a hex secret (whitespace ignored); at least 16 bytes."""
    s = "".join(text.split())
    try:
        raw = bytes.fromhex(s)
    except ValueError:
        raise ValueError(f"{source}: expected a hex string of {MIN_SECRET}+ bytes") from None
    if len(raw) < MIN_SECRET:
        raise ValueError(f"{source}: expected at least {MIN_SECRET} bytes, got {len(raw)}")
    return raw


def peek_version(data: bytes) -> int | None:
    """The protocol version byte of ``data``, or None when it is not a bipform message."""
    if len(data) < 6 or data[:4] != MAGIC:
        return None
    return data[4]


def peek_kind(data: bytes) -> int:
    """The kind byte of ``data`` (0 when it is too short to hold one), to route a message
    before it is verified: never trust it before :class:`Verifier` has."""
    return data[5] if len(data) > 6 else 0


def step_tag(k: int) -> bytes:
    """The bytes of step ``k`` as the header holds them (offset 16, u64), for
    :func:`is_kind_at_step`."""
    return _K_PACK(k)


def is_kind_at_step(data: bytes, kind: int, tag: bytes) -> bool:
    """True when the header of ``data`` says kind ``kind`` at the step of ``tag``
    (:func:`step_tag`): a cheap pre-filter on a receive thread, not a verification."""
    return len(data) > 24 and data[5] == kind and data[16:24] == tag


def peek_json_field(data: bytes, field: str) -> str | None:
    """The string ``field`` of the JSON payload of ``data``, read before it is verified (the
    ``"process"`` a JOIN / PLANT_JOIN claims says which process's join key verifies it);
    None when ``data`` is too short, its payload is not a JSON object or the field is not a
    string. Never trust it before :class:`Verifier` has."""
    if len(data) < HEADER_SIZE:
        return None
    (plen,) = _LEN.unpack_from(data, HEADER_SIZE - _LEN.size)
    try:
        obj = json.loads(data[HEADER_SIZE : HEADER_SIZE + plen].decode("utf-8"))
    except (UnicodeDecodeError, ValueError):
        return None
    if not isinstance(obj, dict) or not isinstance(obj.get(field), str):
        return None
    return str(obj[field])


def check_version(data: bytes, *, peer: str, me: str) -> None:
    """Raise :class:`ProtocolError` naming both versions when ``data`` is another version."""
    v = peek_version(data)
    if v is not None and v != VERSION:
        raise ProtocolError(
            f"{peer} speaks bipform wire protocol version {v}; this {me} speaks version {VERSION}"
        )


class Message(NamedTuple):
    """A verified message. ``values`` for float kinds (a read-only view), ``obj`` for JSON."""

    kind: Kind
    sender: int
    subject: int
    k: int
    flags: int
    payload: bytes
    values: np.ndarray | None = None
    obj: dict[str, Any] | None = None


_JOIN_KINDS = frozenset(
    {int(Kind.JOIN), int(Kind.CONFIG), int(Kind.PLANT_JOIN), int(Kind.PLANT_CONFIG)}
)
_PLANT_KINDS = frozenset(range(int(Kind.PLANT_INIT), int(Kind.PLANT_ERROR) + 1))
_TO_ORCH = frozenset(
    {int(Kind.U), int(Kind.READY), int(Kind.STATS), int(Kind.ERROR), int(Kind.BEAT)}
)


def channel_of(kind: int, sender: int, subject: int, receiver: int) -> str:
    """The channel (the label tail of its key, :mod:`bipform.agents.peer.keyring`) whose key
    signs ``kind`` from ``sender`` about ``subject`` for ``receiver``: ``"link/<j>-><i>"``
    (ETA), ``"orch/<i>"`` (between the orchestrator and agent i), ``"fmu/<p>"`` (plant
    kinds; CONTROL to the host of p) or ``"join"`` (the process's join key)."""
    if kind == 1:  # ETA
        return f"link/{sender}->{receiver}"
    if kind in _JOIN_KINDS:
        return "join"
    if kind in _PLANT_KINDS:
        return f"fmu/{subject}"
    if kind == 3:  # MEAS
        return f"orch/{subject}"
    if kind == 7:  # CONTROL
        return f"orch/{receiver}" if receiver < FMU_BASE else f"fmu/{receiver - FMU_BASE}"
    if kind in _TO_ORCH:
        return f"orch/{sender}"
    raise ValueError(f"kind {kind}: no channel")


_channel = channel_of


def _macs(
    ring: Any, kind: int, sender: int, subject: int, to: Sequence[int]
) -> list[tuple[bytes, bytes]]:
    """``(receiver as u32, key)`` of every receiver of a message, ascending."""
    out = []
    for r in sorted(set(int(x) for x in to)):
        key = ring.key(_channel(kind, sender, subject, r))
        if key is None:
            name = getattr(_KINDS.get(kind), "name", kind)
            raise ProtocolError(
                f"no key to sign {name} of {sender} for receiver {r} "
                f"(channel {_channel(kind, sender, subject, r)})"
            )
        out.append((_U32.pack(r), key))
    return out


class Signer:
    """Builds signed messages of one run with the keys of ``ring`` (one MAC per receiver)."""

    def __init__(self, ring: Any, run_id: str) -> None:
        self.run_id = run_id
        self.ring = ring
        self._tag = run_tag(run_id)

    def encode(
        self,
        kind: Kind,
        sender: int,
        subject: int,
        k: int,
        payload: bytes = b"",
        *,
        flags: int = 0,
        version: int = VERSION,
        to: Sequence[int] | None = None,
    ) -> bytes:
        """One message; ``payload`` is already serialised (see :meth:`floats`, :meth:`json`);
        ``to``: its receivers (default: the ring's receivers of the stream)."""
        body = (
            _HEADER.pack(
                MAGIC, version, int(kind), flags, sender, subject, k, self._tag, len(payload)
            )
            + payload
        )
        if to is None:
            to = self.ring.receivers(int(kind), sender, subject)
        return body + b"".join(
            rb + _hmac_digest(key, body, "sha256")
            for rb, key in _macs(self.ring, int(kind), sender, subject, to)
        )

    def floats(
        self,
        kind: Kind,
        sender: int,
        subject: int,
        k: int,
        *arrays: np.ndarray | None,
        flags: int = 0,
        to: Sequence[int] | None = None,
    ) -> bytes:
        """A float64 message whose payload is the concatenation of ``arrays`` (None skipped)."""
        payload = b"".join(
            np.ascontiguousarray(a, dtype="<f8").tobytes() for a in arrays if a is not None
        )
        return self.encode(kind, sender, subject, k, payload, flags=flags, to=to)

    def json(
        self,
        kind: Kind,
        sender: int,
        subject: int,
        k: int,
        obj: dict[str, Any],
        *,
        flags: int = 0,
        to: Sequence[int] | None = None,
    ) -> bytes:
        payload = json.dumps(obj, separators=(",", ":"), allow_nan=False).encode("utf-8")
        return self.encode(kind, sender, subject, k, payload, flags=flags, to=to)

    def float_stream(
        self, kind: Kind, sender: int, subject: int, n: int, *, to: Sequence[int] | None = None
    ) -> FloatEncoder:
        """The step-path encoder of one float stream with ``n`` values per message."""
        return FloatEncoder(self, kind, sender, subject, n, to=to)


def _stream_head(kind: Kind, sender: int, subject: int, tag: bytes, n: int) -> tuple[bytes, bytes]:
    """The fixed header bytes of a float stream with flags 0 and ``n`` values: bytes 0-15
    (magic to subject) and 24-35 (run tag, length); bytes 16-23 are k."""
    head = _HEADER.pack(MAGIC, VERSION, int(kind), 0, sender, subject, 0, tag, 8 * n)
    return head[:16], head[24:]


class FloatEncoder:
    """Builds the float messages of one stream ``(kind, sender, subject)`` with ``n`` values,
    flags 0: the same bytes as :meth:`Signer.floats`, with the fixed header fields packed and
    the receivers' keys looked up once (per step: one join and one HMAC per receiver), or,
    with the compiled step path, one C call."""

    __slots__ = (
        "_signer",
        "_kind",
        "_sender",
        "_subject",
        "_n",
        "_prefix",
        "_suffix",
        "_macs",
        "_seal",
        "receivers",
    )

    def __init__(
        self,
        signer: Signer,
        kind: Kind,
        sender: int,
        subject: int,
        n: int,
        *,
        to: Sequence[int] | None = None,
    ) -> None:
        self._signer = signer
        self._kind, self._sender, self._subject, self._n = kind, sender, subject, n
        self._prefix, self._suffix = _stream_head(kind, sender, subject, signer._tag, n)
        if to is None:
            to = signer.ring.receivers(int(kind), sender, subject)
        self._macs = _macs(signer.ring, int(kind), sender, subject, to)
        self.receivers = tuple(_U32.unpack(rb)[0] for rb, _ in self._macs)
        self._seal = (
            None
            if _NATIVE is None
            else _NATIVE.Sealer(
                [key for _, key in self._macs],
                [r for r in self.receivers],
                self._prefix,
                self._suffix,
                n,
            ).seal
        )

    def encode(self, k: int, *arrays: np.ndarray | None) -> bytes:
        """The message of step ``k``; ``arrays`` (float64, None skipped) hold ``n`` values."""
        seal = self._seal
        if seal is not None:
            out = seal(k, *arrays)
            if out is not None:
                return out  # type: ignore[no-any-return]
        if not _LITTLE:  # pragma: no cover - big-endian hosts take the general path
            return self._signer.floats(
                self._kind, self._sender, self._subject, k, *arrays, to=self.receivers
            )
        parts = [self._prefix, _K_PACK(k), self._suffix]
        size = 0
        for a in arrays:
            if a is not None:
                if a.dtype != np.float64:
                    a = a.astype(np.float64)
                b = a.tobytes()
                size += len(b)
                parts.append(b)
        if size != 8 * self._n:
            raise ValueError(
                f"{self._kind.name} message of {self._sender}: expected {self._n} values, "
                f"got {size // 8}"
            )
        body = b"".join(parts)
        return body + b"".join(rb + _hmac_digest(key, body, "sha256") for rb, key in self._macs)


def _find_tag(data: bytes, end: int, me: bytes) -> int:
    """The offset of receiver ``me``'s MAC in ``data`` (entries from ``end`` on), or -1."""
    for off in range(end, len(data), ENTRY_SIZE):
        if data[off : off + 4] == me:
            return off + 4
    return -1


class Verifier:
    """Checks messages of one run for one receiver (node ``me``; plant hosts: ``FMU_BASE +
    p``) with the keys of ``ring``, and counts what it drops (module docstring)."""

    def __init__(self, ring: Any, run_id: str, *, me: int, role: str = "receiver") -> None:
        self.run_id = run_id
        self.role = role
        self.ring = ring
        self.me = int(me)
        self._me = _U32.pack(self.me)
        self._tag = run_tag(run_id)
        self._last: dict[tuple[int, int, int], int] = {}
        self.accepted = 0
        self.repeats = 0
        self.rejected: dict[str, int] = {}
        self.last_reason: str | None = None

    def _reject(self, reason: str) -> Message | None:
        self.rejected[reason] = self.rejected.get(reason, 0) + 1
        self.last_reason = reason
        return None

    def counts(self) -> dict[str, Any]:
        return {"accepted": self.accepted, "repeats": self.repeats, "rejected": dict(self.rejected)}

    def forget(self, kind: Kind, sender: int, subject: int) -> None:
        """Reset the k tracking of one stream."""
        self._last.pop((int(kind), sender, subject), None)

    def authentic(
        self, data: bytes, kind: int, sender: int, subject: int, end: int, me: int | None = None
    ) -> bool:
        """Whether ``data`` carries a MAC for this receiver (or ``me``) that verifies (constant
        time)."""
        me = self.me if me is None else me
        off = _find_tag(data, end, self._me if me == self.me else _U32.pack(me))
        if off < 0:
            return False
        key = self.ring.key(_channel(kind, sender, subject, me))
        if key is None:
            return False
        return _compare_digest(_hmac_digest(key, data[:end], "sha256"), data[off : off + TAG_SIZE])

    def verify(
        self,
        data: bytes,
        *,
        kinds: Kind | frozenset[Kind] | set[Kind],
        sender: int | None = None,
        subject: int | None = None,
        min_k: int | None = None,
        max_k: int | None = None,
        n_floats: int | Callable[[int], int] | None = None,
        strict_version: str | None = None,
        me: int | None = None,
    ) -> Message | None:
        """The verified message, or None (dropped and counted).

        kinds : the kind(s) expected on the key the message arrived on.
        sender, subject : the ids the key belongs to (None: not checked).
        min_k, max_k : the receiver's window of acceptable k (None: open).
        n_floats : expected number of float64 values (float kinds; None: any), or a function
            of k giving it.
        strict_version : a peer description; a version mismatch then raises ProtocolError
            ("<peer> speaks ... version 1; this <role> speaks version 2").
        me : the receiver whose MAC is checked (default: this verifier's; a plant host serves
            several participants, ``FMU_BASE + p`` each).
        """
        self.last_reason = None
        n = len(data)
        if n < 6 or data[:4] != MAGIC:
            return self._reject("malformed")
        if data[4] != VERSION:
            if strict_version is not None:
                check_version(data, peer=strict_version, me=self.role)
            return self._reject("version")
        if n < _MIN_SIZE:
            return self._reject("malformed")
        _, _, kind, flags, snd, sub, k, tag, plen = _HEADER_UNPACK(data)
        end = HEADER_SIZE + plen
        if end > n - ENTRY_SIZE or (n - end) % ENTRY_SIZE:
            return self._reject("malformed")
        if tag != self._tag:
            return self._reject("foreign_run")
        try:
            ok = self.authentic(data, kind, snd, sub, end, me)
        except ValueError:  # a kind without a channel
            ok = False
        if not ok:
            return self._reject("bad_mac")
        if flags & ~_KNOWN_FLAGS:
            return self._reject("malformed")
        if (kind != kinds) if isinstance(kinds, Kind) else (kind not in kinds):
            return self._reject("wrong_kind")
        if (sender is not None and snd != sender) or (subject is not None and sub != subject):
            return self._reject("wrong_sender")
        values = obj = None
        if kind in _FLOAT_KINDS:
            if plen & 7:
                return self._reject("malformed")
            values = np.frombuffer(data, "<f8", plen >> 3, HEADER_SIZE)
            want = n_floats(k) if callable(n_floats) else n_floats
            if want is not None and values.size != want:
                return self._reject("malformed")
            if plen and not _isfinite(values).all():
                return self._reject("malformed")
        else:
            try:
                obj = json.loads(data[HEADER_SIZE:end].decode("utf-8"), parse_constant=_no_constant)
            except (UnicodeDecodeError, ValueError):
                return self._reject("malformed")
            if not isinstance(obj, dict):
                return self._reject("malformed")
        if max_k is not None and k > max_k:
            return self._reject("future")
        stream = (kind, snd, sub)
        last = self._last.get(stream)
        if (min_k is not None and k < min_k) or (last is not None and k < last):
            return self._repeat_or("stale", flags)
        if last is not None and k == last:
            return self._repeat_or("duplicate", flags)
        self._last[stream] = k
        self.accepted += 1
        return Message(_KINDS[kind], snd, sub, k, flags, data[HEADER_SIZE:end], values, obj)

    def float_stream(
        self,
        kind: Kind,
        sender: int,
        subject: int,
        n: int,
        *,
        n_floats: int | Callable[[int], int] | None = None,
    ) -> FloatStream:
        """The step-path checker of one float stream whose messages usually hold ``n`` values
        (``n_floats``: what :meth:`verify` is given for the others; default ``n``)."""
        return FloatStream(self, kind, sender, subject, n, n if n_floats is None else n_floats)

    def _repeat_or(self, reason: str, flags: int) -> Message | None:
        if flags & FLAG_REPEAT:
            self.repeats += 1
            self.last_reason = "repeat"
            return None
        return self._reject(reason)


class FloatStream:
    """:meth:`Verifier.verify` for one float stream ``(kind, sender, subject)``, fast when
    the message is the usual one (flags 0, ``n`` values): then one slice comparison stands
    for the magic, version, kind, flags, sender and subject checks and one for the run tag
    and the length (with the compiled step path: one C call for those, the MAC and the
    finite values). Any other message takes :meth:`Verifier.verify` itself, so verdicts,
    reasons and counts are exactly the same."""

    __slots__ = (
        "_v",
        "_kind",
        "_sender",
        "_subject",
        "_nf",
        "_stream",
        "_prefix",
        "_suffix",
        "_end",
        "_n",
        "_zero",
        "_key",
        "_me",
        "_last",
        "_check",
    )

    def __init__(
        self,
        verifier: Verifier,
        kind: Kind,
        sender: int,
        subject: int,
        n: int,
        n_floats: int | Callable[[int], int],
    ) -> None:
        self._v = verifier
        self._kind, self._sender, self._subject, self._nf = kind, sender, subject, n_floats
        self._stream = (int(kind), sender, subject)
        self._prefix, self._suffix = _stream_head(kind, sender, subject, verifier._tag, n)
        self._n = n
        self._end = HEADER_SIZE + 8 * n
        self._zero = np.zeros(n)
        self._key = verifier.ring.key(_channel(int(kind), sender, subject, verifier.me))
        self._me = verifier._me
        self._last = verifier._last
        self._check = (
            None
            if _NATIVE is None or self._key is None
            else _NATIVE.Checker(self._key, verifier.me, self._prefix, self._suffix, n).check
        )

    def verify(
        self, data: bytes, min_k: int | None = None, max_k: int | None = None
    ) -> tuple[int, np.ndarray] | None:
        """``(k, values)`` of the verified message, or None (dropped and counted)."""
        v = self._v
        check = self._check
        if check is not None:
            k = check(data)  # a usual, authentic message with finite values, or None
            if k is not None:
                v.last_reason = None
                n = self._n
                values = np.frombuffer(data, "<f8", n, HEADER_SIZE) if n else self._zero
                return self._window(k, values, min_k, max_k)
        end = self._end
        size = len(data)
        if (
            size < end + ENTRY_SIZE
            or (size - end) % ENTRY_SIZE
            or data[:16] != self._prefix
            or data[24:HEADER_SIZE] != self._suffix
            or self._key is None
            or not _LITTLE
        ):
            msg = v.verify(
                data,
                kinds=self._kind,
                sender=self._sender,
                subject=self._subject,
                min_k=min_k,
                max_k=max_k,
                n_floats=self._nf,
            )
            return None if msg is None else (msg.k, msg.values)  # type: ignore[return-value]
        v.last_reason = None
        off = _find_tag(data, end, self._me)
        if off < 0 or not _compare_digest(
            _hmac_digest(self._key, data[:end], "sha256"), data[off : off + TAG_SIZE]
        ):
            v._reject("bad_mac")
            return None
        if self._n:
            values = np.frombuffer(data, "<f8", self._n, HEADER_SIZE)
            if not _all(_isfinite(values)):
                v._reject("malformed")
                return None
        else:
            values = self._zero
        return self._window(_K_UNPACK(data, 16)[0], values, min_k, max_k)

    def _window(
        self, k: int, values: np.ndarray, min_k: int | None, max_k: int | None
    ) -> tuple[int, np.ndarray] | None:
        """The step checks of an authentic message (as :meth:`Verifier.verify` makes them)."""
        v = self._v
        if max_k is not None and k > max_k:
            v._reject("future")
            return None
        last = self._last.get(self._stream)
        if (min_k is not None and k < min_k) or (last is not None and k < last):
            v._reject("stale")
            return None
        if last == k:
            v._reject("duplicate")
            return None
        self._last[self._stream] = k
        v.accepted += 1
        return k, values


def _no_constant(name: str) -> float:
    if name in ("NaN", "Infinity", "-Infinity"):
        raise ValueError(f"non-finite JSON constant {name}")
    return math.nan  # pragma: no cover - json only calls this for the three names above

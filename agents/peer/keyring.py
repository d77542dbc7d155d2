"""The key schedule of protocol version 2: who holds which key, and which key signs what.

Every key of a run is derived from the run secret S (which never leaves the orchestrator) by
:func:`~bipform.agents.peer.wire.hkdf_sha256` with a label that names its use
(``specs/protocol.md`` section 4)::

    process secret  P_p  = HKDF(S,   "bipform/v2/<run>/process/<p>")  p: "agents/1,2", "plants/0"
    join key        J_p  = HKDF(P_p, "bipform/v2/<run>/join")          JOIN, CONFIG, PLANT_JOIN,
                                                                        PLANT_CONFIG
    seal key        E_p  = HKDF(P_p, "bipform/v2/<run>/seal")          AEAD of the keys in CONFIG
    link key        L_ji = HKDF(S,   "bipform/v2/<run>/link/<j>-><i>") ETA j -> i (j = 0: r)
    agent channel   O_i  = HKDF(S,   "bipform/v2/<run>/orch/<i>")      MEAS, U, READY, STATS, ERROR,
                                                                        BEAT, CONTROL to agent i
    plant channel   F_p  = HKDF(S,   "bipform/v2/<run>/fmu/<p>")       kinds 12-19 of participant p,
                                                                        CONTROL to its plant host

A remote process holds only its own P_p (its key file, or a pipe for spawned processes); the
orchestrator hands it the link and channel keys of its own agents (or participants) sealed
under E_p in the CONFIG (PLANT_CONFIG) reply. A message carries one MAC per receiver
(:func:`channel_of` says which key): an agent can sign only as itself.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Protocol

from ...errors import BipformError
from .wire import FMU_BASE, MIN_SECRET, Kind, channel_of, hkdf_sha256

__all__ = [
    "KeyRing",
    "RunKeyRing",
    "PeerKeyRing",
    "JoinKeyRing",
    "ProcessKey",
    "channel_of",
    "default_receivers",
    "derive",
    "label",
    "agents_label",
    "plants_label",
    "parse_process_label",
    "process_secret",
    "join_key",
    "seal_key",
    "KEY_FILE_FORMAT",
]

#: the ``"bipform_key"`` value of a protocol-2 key file
KEY_FILE_FORMAT = 2
_PLANT_KINDS = frozenset(range(int(Kind.PLANT_INIT), int(Kind.PLANT_ERROR) + 1))
_PROCESS = re.compile(r"^(agents|plants)/(\d+(?:,\d+)*)$")


def label(run_id: str, what: str) -> bytes:
    """The HKDF label ``b"bipform/v2/<run>/<what>"``."""
    return f"bipform/v2/{run_id}/{what}".encode("ascii")


def derive(secret: bytes, run_id: str, what: str) -> bytes:
    """``hkdf_sha256(secret, label(run_id, what))``: 32 bytes."""
    return hkdf_sha256(secret, label(run_id, what))


def agents_label(ids: Iterable[int]) -> str:
    """The process label of an agent process hosting ``ids``: ``"agents/1,2"``."""
    return "agents/" + ",".join(str(int(i)) for i in sorted(set(ids)))


def plants_label(participants: Iterable[int]) -> str:
    """The process label of a plant host serving participants ``participants``."""
    return "plants/" + ",".join(str(int(p)) for p in sorted(set(participants)))


def parse_process_label(text: str) -> tuple[str, frozenset[int]]:
    """``("agents" | "plants", ids)`` of a process label; ValueError when it is not one."""
    m = _PROCESS.match(str(text))
    if m is None:
        raise ValueError(f"process label: expected 'agents/1,2' or 'plants/0,6', got {text!r}")
    return m.group(1), frozenset(int(t) for t in m.group(2).split(","))


def process_secret(secret: bytes, run_id: str, process: str) -> bytes:
    """P_p: the secret of the remote process ``process`` (a process label)."""
    parse_process_label(process)
    if len(secret) < MIN_SECRET:
        raise ValueError(f"secret: expected at least {MIN_SECRET} bytes, got {len(secret)}")
    return derive(secret, run_id, "process/" + process)


def join_key(process_secret_: bytes, run_id: str) -> bytes:
    """J_p: the MAC key of the join messages of one process."""
    return derive(process_secret_, run_id, "join")


def seal_key(process_secret_: bytes, run_id: str) -> bytes:
    """E_p: the AEAD key of the keys the orchestrator hands one process."""
    return derive(process_secret_, run_id, "seal")


def default_receivers(
    kind: int,
    sender: int,
    subject: int,
    *,
    out: Mapping[int, tuple[int, ...]],
    control: tuple[int, ...],
) -> tuple[int, ...]:
    """Who a message is for, hence whose MACs it carries (ascending)."""
    if kind == Kind.ETA:
        return out.get(sender, ())
    if kind == Kind.CONTROL:
        return control
    if kind in (Kind.MEAS, Kind.CONFIG):
        return (subject,)
    if kind in _PLANT_KINDS:
        return (FMU_BASE + subject,) if kind <= Kind.PLANT_END else (0,)
    if kind == Kind.PLANT_CONFIG:
        return (FMU_BASE,)
    return (0,)


class KeyRing(Protocol):
    """What a :class:`~bipform.agents.peer.wire.Signer` / ``Verifier`` asks for."""

    def key(self, channel: str) -> bytes | None: ...

    def receivers(self, kind: int, sender: int, subject: int) -> tuple[int, ...]: ...


class RunKeyRing:
    """The orchestrator's ring: every channel key, derived from the run secret on demand.

    out : node j -> the agents i with an in-link from j (receivers of ETA j; j = 0: r).
    control : the receivers of CONTROL (every agent, ``FMU_BASE + p`` for every remote plant).
    """

    def __init__(
        self,
        secret: bytes,
        run_id: str,
        *,
        out: Mapping[int, Iterable[int]] | None = None,
        control: Iterable[int] = (),
    ) -> None:
        if len(secret) < MIN_SECRET:
            raise ValueError(f"secret: expected at least {MIN_SECRET} bytes, got {len(secret)}")
        self.run_id = run_id
        self._secret = secret
        self.out = {int(j): tuple(sorted(set(v))) for j, v in (out or {}).items()}
        self.control = tuple(sorted(set(control)))
        self._cache: dict[str, bytes] = {}

    def key(self, channel: str) -> bytes | None:
        if channel == "join":
            return None  # a process's join key: see join_ring()
        k = self._cache.get(channel)
        if k is None:
            k = self._cache[channel] = derive(self._secret, self.run_id, channel)
        return k

    def receivers(self, kind: int, sender: int, subject: int) -> tuple[int, ...]:
        return default_receivers(kind, sender, subject, out=self.out, control=self.control)

    def process_secret(self, process: str) -> bytes:
        return process_secret(self._secret, self.run_id, process)

    def join_ring(self, process: str) -> JoinKeyRing:
        """The ring of one process's join messages (JOIN / CONFIG, PLANT_JOIN / PLANT_CONFIG)."""
        return JoinKeyRing(join_key(self.process_secret(process), self.run_id))

    def agent_keys(self, i: int) -> dict[str, bytes]:
        """The keys agent i gets in its CONFIG: its channel and every link into or out of it."""
        keys = {f"orch/{i}": self.key(f"orch/{i}")}
        for j, targets in self.out.items():
            if i in targets:
                keys[f"link/{j}->{i}"] = self.key(f"link/{j}->{i}")
        for t in self.out.get(i, ()):
            keys[f"link/{i}->{t}"] = self.key(f"link/{i}->{t}")
        return {c: k for c, k in keys.items() if k is not None}


class JoinKeyRing:
    """A ring with one key: the join key of one process."""

    def __init__(self, key: bytes) -> None:
        self._key = key

    def key(self, channel: str) -> bytes | None:
        return self._key if channel == "join" else None

    def receivers(self, kind: int, sender: int, subject: int) -> tuple[int, ...]:
        return default_receivers(kind, sender, subject, out={}, control=())


@dataclass
class PeerKeyRing:
    """A remote process's ring: the keys the orchestrator handed it (CONFIG, PLANT_CONFIG)."""

    keys: dict[str, bytes] = field(default_factory=dict)
    out: dict[int, tuple[int, ...]] = field(default_factory=dict)

    def add(self, keys: Mapping[str, bytes], *, out: Mapping[int, Iterable[int]] = {}) -> None:
        self.keys.update(keys)
        for j, v in out.items():
            self.out[int(j)] = tuple(sorted(set(v)))

    def key(self, channel: str) -> bytes | None:
        return self.keys.get(channel)

    def receivers(self, kind: int, sender: int, subject: int) -> tuple[int, ...]:
        return default_receivers(kind, sender, subject, out=self.out, control=())


@dataclass(frozen=True)
class ProcessKey:
    """The content of one process's key file: run, process label, P_p (never the run secret).

    File form (JSON, mode 0600)::

        {"bipform_key": 2, "run": "<run>", "process": "agents/1,2", "secret": "<hex>"}
    """

    run_id: str
    process: str
    secret: bytes

    def __post_init__(self) -> None:
        parse_process_label(self.process)
        if len(self.secret) < MIN_SECRET:
            raise ValueError(f"process secret: expected at least {MIN_SECRET} bytes")

    @property
    def role(self) -> str:
        return parse_process_label(self.process)[0]

    @property
    def ids(self) -> frozenset[int]:
        return parse_process_label(self.process)[1]

    def to_text(self) -> str:
        obj = {
            "bipform_key": KEY_FILE_FORMAT,
            "run": self.run_id,
            "process": self.process,
            "secret": self.secret.hex(),
        }
        return json.dumps(obj) + "\n"

    @classmethod
    def from_text(cls, text: str, *, source: str = "key") -> ProcessKey:
        """Parse a key file; a ValueError names ``source`` and what is wrong."""
        stripped = text.strip()
        if stripped and all(c in "0123456789abcdefABCDEF \t\r\n" for c in stripped):
            raise ValueError(
                f"{source}: holds a bare hex run secret (bipform wire protocol version 1); "
                "protocol version 2 needs the process key file `bipform run` writes"
            )
        try:
            obj = json.loads(stripped)
        except ValueError:
            raise ValueError(f"{source}: not a bipform key file (expected JSON)") from None
        if not isinstance(obj, dict) or obj.get("bipform_key") != KEY_FILE_FORMAT:
            raise ValueError(
                f"{source}: expected a bipform key file of format {KEY_FILE_FORMAT} "
                f'("bipform_key": {KEY_FILE_FORMAT}), got {str(obj)[:60]!r}'
            )
        try:
            return cls(str(obj["run"]), str(obj["process"]), bytes.fromhex(str(obj["secret"])))
        except KeyError as exc:
            raise ValueError(f"{source}: key file lacks the field {exc.args[0]!r}") from None
        except ValueError as exc:
            raise ValueError(f"{source}: {exc}") from None

    def check_run(self, run_id: str, *, source: str = "key") -> None:
        if run_id != self.run_id:
            raise BipformError(f"{source}: key of run {self.run_id!r}, not of run {run_id!r}")

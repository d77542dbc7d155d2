"""A minimal bipform agent, written from ``specs/protocol.md`` alone.

It imports nothing from bipform: only zenoh, hashlib, hmac, struct, json, numpy (for the
matrix arithmetic of protocol.md section 11) and cryptography (ChaCha20-Poly1305 of the sealed
keys, section 7.2). One agent per process. It accepts the flags of
``bipform agent`` (protocol.md section 17), so it can run in place of one:

    python tests/conformance/minimal_agent.py --run RUN --agent 3 --connect tcp/HOST:PORT \
        --key-file run.key

``--protocol-version V`` makes it put V in byte 4 of every message it sends (and accept only
V): the version-refusal test uses 1.

Exit status (section 17): 0 the run ended normally, 1 error, 2 usage, 128 + signal.
"""

from __future__ import annotations

import argparse
import hashlib
import hmac
import json
import os
import queue
import signal
import socket
import struct
import sys
import time

import numpy as np
import zenoh
from cryptography.exceptions import InvalidTag
from cryptography.hazmat.primitives.ciphers.aead import ChaCha20Poly1305

# -- section 5: layout --------------------------------------------------------------------------
MAGIC = b"BIPF"
VERSION = 2
HEADER = struct.Struct("<4sBBHIIQ8sI")  # magic, version, kind, flags, sender, subject, k, tag, L
U32 = struct.Struct("<I")
TAG_SIZE = 32
ENTRY_SIZE = 4 + TAG_SIZE  # receiver, HMAC-SHA256
MIN_SIZE = HEADER.size + ENTRY_SIZE  # 72
FLAG_REPEAT = 0x0001

# -- section 6: kinds ---------------------------------------------------------------------------
ETA, U, MEAS, JOIN, CONFIG, READY, CONTROL, STATS, ERROR = range(1, 10)
BEAT = 20
FLOAT_KINDS = (ETA, U, MEAS)

# -- section 14: defaults -----------------------------------------------------------------------
HELLO_PERIOD = 0.05
BEAT_PERIOD = 0.1
ALIVE_TIMEOUT = 2.0
GET_TIMEOUT = 5.0
GET_RETRY = 0.05
LINGER = 5.0


class Refused(Exception):
    """The agent cannot take part (exit status 1, the message on stderr)."""


# -- section 4: secrets, keys, run tag -----------------------------------------------------------
def hkdf(ikm: bytes, label: bytes) -> bytes:
    """HKDF-SHA256 (RFC 5869), salt b"bipform", 32 bytes: one expand block."""
    prk = hmac.new(b"bipform", ikm, hashlib.sha256).digest()
    return hmac.new(prk, label + b"\x01", hashlib.sha256).digest()


def label(run: str, what: str) -> bytes:
    return f"bipform/v2/{run}/{what}".encode("ascii")


def run_tag(run: str) -> bytes:
    return hashlib.sha256(run.encode("ascii")).digest()[:8]


def read_key(key_file: str | None) -> dict:
    """The key file (JSON): run, process label, the process secret P."""
    if key_file is not None:
        with open(key_file, encoding="utf-8") as f:
            text = f.read()
    else:
        text = os.environ.get("BIPFORM_SECRET", "")
    try:
        obj = json.loads(text)
    except ValueError:
        raise ValueError("the key file is not a bipform key file (JSON)") from None
    if not isinstance(obj, dict) or obj.get("bipform_key") != 2:
        raise ValueError('the key file must be {"bipform_key": 2, ...}')
    secret = bytes.fromhex(obj["secret"])
    if len(secret) < 16:
        raise ValueError("the process secret must be at least 16 bytes")
    return {"run": obj["run"], "process": obj["process"], "secret": secret}


def channel(kind: int, sender: int, subject: int, receiver: int) -> str:
    """The channel whose key signs a message for ``receiver`` (section 5)."""
    if kind == ETA:
        return f"link/{sender}->{receiver}"
    if kind in (JOIN, CONFIG):
        return "join"
    if kind == MEAS:
        return f"orch/{subject}"
    if kind == CONTROL:
        return f"orch/{receiver}"
    return f"orch/{sender}"  # U, READY, STATS, ERROR, BEAT


class Wire:
    """Builds signed messages (section 5): one MAC entry per receiver."""

    def __init__(self, keys: dict[str, bytes], run: str, version: int) -> None:
        self.keys = keys  # channel -> key
        self.tag = run_tag(run)
        self.version = version

    def encode(self, kind, sender, subject, k, payload, receivers, flags=0) -> bytes:
        header = HEADER.pack(
            MAGIC, self.version, kind, flags, sender, subject, k, self.tag, len(payload)
        )
        body = header + payload
        out = [body]
        for r in sorted(receivers):
            key = self.keys[channel(kind, sender, subject, r)]
            out.append(U32.pack(r) + hmac.new(key, body, hashlib.sha256).digest())
        return b"".join(out)

    def floats(self, kind, sender, subject, k, *arrays, receivers, flags=0) -> bytes:
        payload = b"".join(np.asarray(a, dtype="<f8").tobytes() for a in arrays)
        return self.encode(kind, sender, subject, k, payload, receivers, flags)

    def json(self, kind, sender, subject, k, obj, receivers, flags=0) -> bytes:
        payload = json.dumps(obj, separators=(",", ":"), allow_nan=False).encode("utf-8")
        return self.encode(kind, sender, subject, k, payload, receivers, flags)


def _no_constant(name: str):
    raise ValueError(f"JSON constant {name} is not allowed")


class Verifier:
    """The checks of section 8.1, in order, with streams (8.2), REPEAT (8.3) and counts (8.4),
    as receiver ``me`` holding ``keys``."""

    def __init__(self, keys: dict[str, bytes], run: str, version: int, me: int) -> None:
        self.keys = keys
        self.me = me
        self.tag = run_tag(run)
        self.version = version
        self.last: dict[tuple[int, int, int], int] = {}
        self.accepted = 0
        self.repeats = 0
        self.rejected: dict[str, int] = {}

    def counts(self) -> dict:
        return {"accepted": self.accepted, "repeats": self.repeats, "rejected": dict(self.rejected)}

    def _reject(self, reason: str) -> None:
        self.rejected[reason] = self.rejected.get(reason, 0) + 1
        return None

    def verify(self, data, kinds, sender, subject, min_k=None, max_k=None, n_floats=None):
        """(kind, k, flags, values or obj) of an accepted message, else None."""
        n = len(data)
        if n < 6 or data[:4] != MAGIC:  # 1
            return self._reject("malformed")
        if data[4] != self.version:  # 2
            return self._reject("version")
        if n < MIN_SIZE:  # 3
            return self._reject("malformed")
        _, _, kind, flags, snd, sub, k, tag, length = HEADER.unpack_from(data)
        end = HEADER.size + length
        if end > n - ENTRY_SIZE or (n - end) % ENTRY_SIZE:  # 3
            return self._reject("malformed")
        if tag != self.tag:  # 4
            return self._reject("foreign_run")
        mine = None  # 5
        for at in range(end, n, ENTRY_SIZE):
            if U32.unpack_from(data, at)[0] == self.me:
                mine = data[at + 4 : at + ENTRY_SIZE]
                break
        key = self.keys.get(channel(kind, snd, sub, self.me))
        if mine is None or key is None:
            return self._reject("bad_mac")
        mac = hmac.new(key, data[:end], hashlib.sha256).digest()
        if not hmac.compare_digest(mac, mine):
            return self._reject("bad_mac")
        if flags & ~FLAG_REPEAT:  # 6
            return self._reject("malformed")
        if kind not in kinds:  # 7
            return self._reject("wrong_kind")
        if snd != sender or sub != subject:  # 8
            return self._reject("wrong_sender")
        payload = data[HEADER.size : end]  # 9
        if kind in FLOAT_KINDS:
            if length % 8:
                return self._reject("malformed")
            value = np.frombuffer(data, "<f8", length // 8, HEADER.size)
            want = n_floats(k) if callable(n_floats) else n_floats
            if want is not None and value.size != want:
                return self._reject("malformed")
            if not np.isfinite(value).all():
                return self._reject("malformed")
        else:
            try:
                value = json.loads(payload.decode("utf-8"), parse_constant=_no_constant)
            except (UnicodeDecodeError, ValueError):
                return self._reject("malformed")
            if not isinstance(value, dict):
                return self._reject("malformed")
        if max_k is not None and k > max_k:  # 10
            return self._reject("future")
        stream = (kind, snd, sub)
        last = self.last.get(stream)
        if (min_k is not None and k < min_k) or (last is not None and k < last):  # 11
            return self._repeat_or("stale", flags)
        if last is not None and k == last:  # 12
            return self._repeat_or("duplicate", flags)
        self.last[stream] = k
        self.accepted += 1
        return kind, k, flags, value

    def _repeat_or(self, reason: str, flags: int) -> None:
        if flags & FLAG_REPEAT:
            self.repeats += 1
            return None
        return self._reject(reason)


# -- sections 7.2 and 11: configuration and arithmetic ------------------------------------------
def _array(obj: dict, key: str) -> np.ndarray | None:
    v = obj.get(key)
    return None if v is None else np.array(v, dtype=np.float64)


class Controller:
    def __init__(self, cfg: dict) -> None:
        self.i = int(cfg["i"])
        self.law = cfg["law"]
        if self.law not in ("state", "output"):
            raise Refused(f"agent {self.i}: unknown law {self.law!r} in the configuration")
        self.K1, self.K2, self.K3 = _array(cfg, "K1"), _array(cfg, "K2"), _array(cfg, "K3")
        self.S, self.FH = _array(cfg, "S"), _array(cfg, "FH")
        self.A, self.B, self.C, self.D = (_array(cfg, n) for n in ("A", "B", "C", "D"))
        self.gGamma = _array(cfg, "gGamma")
        self.in_links = [(int(j), float(a)) for j, a in cfg["in_links"]]
        self.neighbours = [j for j, _ in self.in_links]
        self.m = self.K1.shape[0]
        self.h = len(cfg["eta0"])
        # once, at configuration
        self.K3delta = self.K3 @ _array(cfg, "delta")
        self.abs_sum = 0.0
        for _, a in self.in_links:
            self.abs_sum = self.abs_sum + abs(a)
        self.muFH = float(cfg["mu"]) * self.FH
        self.eta = _array(cfg, "eta0")
        self.xhat = _array(cfg, "xhat0") if self.law == "output" else None
        self.u_prev = np.zeros(self.m)
        self.k = 0

    def n_meas(self, k: int) -> int:
        if self.law == "state":
            return self.K1.shape[1]
        return 0 if k == 0 else self.C.shape[0]

    def u_floats(self) -> int:
        return self.m + self.h + (0 if self.xhat is None else self.xhat.size)

    def control(self, k: int, meas: np.ndarray | None) -> np.ndarray:
        if self.law == "state":
            u = self.K1 @ meas + self.K2 @ self.eta + self.K3delta
        else:
            if k > 0:
                ytilde = self.C @ self.xhat + self.D @ self.u_prev - meas
                self.xhat = self.A @ self.xhat + self.B @ self.u_prev - self.gGamma @ ytilde
            u = self.K1 @ self.xhat + self.K2 @ self.eta + self.K3delta
        self.u_prev = u
        return u

    def observe(self, k: int, states: dict[int, np.ndarray]) -> np.ndarray:
        xi = self.abs_sum * self.eta
        for j, a in self.in_links:
            xi = xi - a * states[j]
        self.eta = self.S @ self.eta - self.muFH @ xi
        self.k = k + 1
        return self.eta


# -- sections 9, 10, 12: the peer -----------------------------------------------------------------
class MinimalAgent:
    def __init__(self, args: argparse.Namespace, key: dict) -> None:
        self.run = args.run
        self.i = args.agent
        self.version = args.protocol_version
        self.join_timeout = args.join_timeout
        self.quiet = args.quiet
        self.root = f"bipform/{self.run}"
        self.process = key["process"]
        secret = key["secret"]
        self.seal_key = hkdf(secret, label(self.run, "seal"))
        self.join_keys = {"join": hkdf(secret, label(self.run, "join"))}
        self.keys: dict[str, bytes] = {}  # the channel keys of the CONFIG (section 7.2)
        self.out: list[int] = []  # the receivers of this agent's ETA
        self.wire = Wire(self.keys, self.run, self.version)
        self.agent_v = Verifier(self.keys, self.run, self.version, self.i)  # ETA, MEAS
        self.process_v = Verifier(self.keys, self.run, self.version, self.i)  # CONTROL
        self.orch_seen = time.monotonic()
        self.q: queue.SimpleQueue = queue.SimpleQueue()
        self.keep: list = []
        self.ctl: Controller | None = None

    def say(self, text: str) -> None:
        if not self.quiet:
            print(f"minimal agent {self.i}: {text}", file=sys.stderr, flush=True)

    def _queue(self, tag: str, slot: int = 0):
        put = self.q.put

        def on_sample(sample: zenoh.Sample) -> None:
            put((tag, slot, sample.payload.to_bytes()))

        return on_sample

    def _next(self, deadline: float | None):
        try:
            if deadline is None:
                return self.q.get()
            return self.q.get(timeout=max(deadline - time.monotonic(), 0.0))
        except queue.Empty:
            return None

    def main(self, conf: zenoh.Config) -> int:
        with zenoh.open(conf) as session:
            try:
                return self._main(session)
            finally:
                for obj in reversed(self.keep):
                    obj.undeclare()

    def _main(self, s: zenoh.Session) -> int:
        deadline = time.monotonic() + self.join_timeout
        self.keep.append(s.declare_subscriber(f"{self.root}/control", self._queue("ctl")))

        def on_token(sample: zenoh.Sample) -> None:
            self.q.put(("alive", int(sample.kind == zenoh.SampleKind.PUT), b""))

        self.keep.append(
            s.liveliness().declare_subscriber(
                f"{self.root}/alive/orchestrator", on_token, history=True
            )
        )
        # 9.1: wait for the orchestrator's token
        while True:
            ev = self._next(deadline)
            if ev is None:
                raise Refused(
                    f"agent {self.i}: no orchestrator for run {self.run!r} within "
                    f"{self.join_timeout:g} s"
                )
            if ev[0] == "signal":
                return 128 + ev[1]
            if ev[0] == "alive" and ev[1] == 1:
                break
        # 9.2: configuration
        self.ctl = ctl = Controller(self._fetch_config(s, deadline))
        # 9.3: publishers, subscriptions, token
        block = zenoh.CongestionControl.BLOCK
        pub_eta = s.declare_publisher(f"{self.root}/agent/{self.i}/eta", congestion_control=block)
        pub_u = s.declare_publisher(f"{self.root}/agent/{self.i}/u", congestion_control=block)
        self.keep += [pub_eta, pub_u]
        self.keep.append(
            s.declare_subscriber(f"{self.root}/plant/{self.i}/meas", self._queue("meas"))
        )
        for j in ctl.neighbours:
            self.keep.append(
                s.declare_subscriber(f"{self.root}/agent/{j}/eta", self._queue("eta", j))
            )
        self.keep.append(s.liveliness().declare_token(f"{self.root}/alive/agent/{self.i}"))
        self.say(f"joined run {self.run} (in-links {ctl.in_links})")
        return self._loop(pub_eta, pub_u)

    def _fetch_config(self, s: zenoh.Session, deadline: float) -> dict:
        join = Wire(self.join_keys, self.run, self.version).json(
            JOIN,
            self.i,
            self.i,
            0,
            {
                "agent": self.i,
                "agents": [self.i],
                "process": self.process,
                "pid": os.getpid(),
                "host": socket.gethostname(),
                "protocol": self.version,
            },
            receivers=[0],
        )
        key = f"{self.root}/config/agent/{self.i}"
        forged = 0
        last = ""
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise Refused(
                    f"agent {self.i}: no authentic configuration from {key} within "
                    f"{self.join_timeout:g} s ({forged} forged or unauthenticated replies"
                    + (f"; last: {last}" if last else "")
                    + ")"
                )
            # section 9.2: every reply (consolidation off); only a verifying one counts
            replies = s.get(
                key,
                payload=join,
                timeout=min(left, GET_TIMEOUT),
                consolidation=zenoh.ConsolidationMode.NONE,
            )
            for reply in replies:
                sample = reply.ok if reply.ok is not None else reply.err
                data = sample.payload.to_bytes() if sample is not None else b""
                if len(data) >= 6 and data[:4] == MAGIC and data[4] != self.version:
                    raise Refused(
                        f"orchestrator speaks bipform wire protocol version {data[4]}; this "
                        f"agent {self.i} speaks version {self.version}"
                    )
                msg = Verifier(self.join_keys, self.run, self.version, self.i).verify(
                    data, (CONFIG,), 0, self.i
                )
                if msg is None:
                    forged += 1  # plain text, garbage or a MAC that fails: not the orchestrator
                    if reply.err is not None:
                        last = "unauthenticated refusal: " + data.decode("utf-8", "replace")
                    continue
                obj = msg[3]
                if "error" in obj:
                    raise Refused(
                        f"agent {self.i}: orchestrator refused to configure it: {obj['error']}"
                    )
                cfg = obj["config"]
                if int(cfg["i"]) != self.i:
                    raise Refused(
                        f"agent {self.i}: orchestrator sent the configuration of agent {cfg['i']}"
                    )
                self._open_keys(obj["keys"])
                return cfg
            time.sleep(GET_RETRY)  # no authentic reply yet: the orchestrator is coming up

    def _open_keys(self, sealed: dict) -> None:
        """Section 7.2: the channel keys, sealed with ChaCha20-Poly1305 under E."""
        aead = ChaCha20Poly1305(self.seal_key)
        try:
            plain = aead.decrypt(
                bytes.fromhex(sealed["nonce"]),
                bytes.fromhex(sealed["box"]),
                label(self.run, f"config/{self.i}"),
            )
        except InvalidTag:
            raise Refused(f"agent {self.i}: the sealed keys do not open with this key") from None
        obj = json.loads(plain.decode("utf-8"))
        self.keys.update({c: bytes.fromhex(h) for c, h in obj["keys"].items()})
        self.out[:] = sorted(obj["out"].get(str(self.i), []))

    def _loop(self, pub_eta, pub_u) -> int:
        ctl = self.ctl
        assert ctl is not None
        w = self.wire
        i = self.i
        started = probed = ready_sent = u_sent = False
        meas: dict[int, np.ndarray | None] = {}
        etas: dict[int, dict[int, np.ndarray]] = {}
        next_hello = next_beat = time.monotonic()
        beats = 0

        def maybe_ready() -> None:
            nonlocal ready_sent
            if started or not probed or ctl.k != 0:
                return
            have = etas.get(0, {})
            if all(j in have for j in ctl.neighbours if j != 0):
                flags = FLAG_REPEAT if ready_sent else 0
                obj = {"agents": [i], "pid": os.getpid()}
                pub_u.put(w.json(READY, i, i, 0, obj, [0], flags))
                ready_sent = True

        def advance() -> None:
            nonlocal u_sent
            while True:
                k = ctl.k
                if not u_sent:
                    if k not in meas:
                        return
                    u = self._guard(pub_u, ctl.control, k, meas.pop(k))
                    extra = [] if ctl.xhat is None else [ctl.xhat]
                    pub_u.put(w.floats(U, i, i, k, u, ctl.eta, *extra, receivers=[0]))
                    u_sent = True
                have = etas.get(k, {})
                if not all(j in have for j in ctl.neighbours):
                    return
                eta = self._guard(pub_u, ctl.observe, k, have)
                del etas[k]
                u_sent = False
                if self.out:  # section 10: no out-neighbour, no ETA
                    pub_eta.put(w.floats(ETA, i, i, k + 1, eta, receivers=self.out))

        while True:
            now = time.monotonic()
            if now >= self.orch_seen + ALIVE_TIMEOUT:  # section 12.1
                raise Refused(
                    f"orchestrator of run {self.run} silent for {ALIVE_TIMEOUT:g} s at step "
                    f"{ctl.k}: no signed message (its liveliness token is someone else's)"
                )
            if not started:
                if now >= next_hello:
                    if ctl.k == 0 and self.out:
                        pub_eta.put(
                            w.floats(ETA, i, i, 0, ctl.eta, receivers=self.out, flags=FLAG_REPEAT)
                        )
                    next_hello = now + HELLO_PERIOD
                due = next_hello
            else:
                if now >= next_beat:  # section 12.1
                    beats += 1
                    pub_u.put(w.json(BEAT, i, i, beats, {}, [0]))
                    next_beat = now + BEAT_PERIOD
                due = next_beat
            ev = self._next(min(due, self.orch_seen + ALIVE_TIMEOUT))
            if ev is None:
                continue
            tag, slot, data = ev
            if tag == "eta":
                k = ctl.k
                msg = self.agent_v.verify(data, (ETA,), slot, slot, k, k + 2, ctl.h)
                if msg is not None:
                    etas.setdefault(msg[1], {})[slot] = msg[3]
                    if msg[1] == 0:
                        maybe_ready()
                    advance()
            elif tag == "meas":
                k = ctl.k
                msg = self.agent_v.verify(data, (MEAS,), 0, i, k, k + 1, ctl.n_meas)
                if msg is not None:
                    started = True
                    self.orch_seen = time.monotonic()
                    meas[msg[1]] = msg[3] if msg[3].size else None
                    advance()
            elif tag == "ctl":
                msg = self.process_v.verify(data, (CONTROL,), 0, 0)
                if msg is None:
                    continue
                self.orch_seen = time.monotonic()
                cmd = msg[3].get("cmd")
                if cmd == "probe":
                    probed = True
                    maybe_ready()
                elif cmd == "start":
                    started = True
                elif cmd == "stats":
                    stats = {
                        "agents": {str(i): self.agent_v.counts()},
                        "process": self.process_v.counts(),
                        "pid": os.getpid(),
                    }
                    pub_u.put(w.json(STATS, i, i, msg[1], stats, [0]))
                elif cmd == "stop":
                    self.say(f"run stopped by the orchestrator after step {ctl.k}")
                    return 0
                elif cmd == "abort":
                    raise Refused(f"run aborted by the orchestrator: {msg[3].get('reason', '')}")
            elif tag == "alive" and slot == 0:
                raise Refused(
                    f"orchestrator of run {self.run} left (liveliness token lost) at step {ctl.k}"
                )
            elif tag == "signal":
                self.say(f"stopped by signal {slot}")
                return 128 + slot

    def _guard(self, pub_u, compute, k: int, arg):
        """``compute(k, arg)``; on failure put ERROR(k) and linger (section 13)."""
        try:
            return compute(k, arg)
        except Exception as exc:  # noqa: BLE001 - reported to the orchestrator, then exit 1
            text = f"{type(exc).__name__}: {exc}"
            obj = {"error": text, "step": k}
            pub_u.put(self.wire.json(ERROR, self.i, self.i, k, obj, [0]))
            end = time.monotonic() + LINGER
            while (ev := self._next(end)) is not None:
                if (ev[0] == "alive" and ev[1] == 0) or ev[0] == "signal":
                    break
                if ev[0] == "ctl":
                    msg = self.process_v.verify(ev[2], (CONTROL,), 0, 0)
                    if msg is not None and msg[3].get("cmd") in ("stop", "abort"):
                        break
            raise Refused(f"agent {self.i}: step {k}: {text}") from exc


# -- sections 1 and 17: command line and session ---------------------------------------------------
def zenoh_config(args: argparse.Namespace) -> zenoh.Config:
    if args.config:
        conf = zenoh.Config.from_file(args.config)
    else:
        conf = zenoh.Config()
        conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("mode", json.dumps(args.mode))
    if args.connect:
        conf.insert_json5("connect/endpoints", json.dumps(args.connect))
    listen = args.listen
    if listen is None and args.mode == "peer" and not args.config:
        hosts = [ep.split("/", 1)[-1].rsplit(":", 1)[0] for ep in args.connect]
        loop = hosts and all(h in ("127.0.0.1", "localhost", "[::1]") for h in hosts)
        listen = ["tcp/127.0.0.1:0" if loop else "tcp/0.0.0.0:0"]
    if listen is not None:
        conf.insert_json5("listen/endpoints", json.dumps(listen))
    return conf


def parse(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="minimal_agent.py", description=__doc__.splitlines()[0])
    p.add_argument("--run", required=True)
    p.add_argument("--agent", "-a", required=True, type=int, help="one agent id (>= 1)")
    p.add_argument("--connect", "-e", action="append", default=[])
    p.add_argument("--listen", "-l", action="append", default=None)
    p.add_argument("--mode", "-m", choices=("peer", "client"), default="peer")
    p.add_argument("--config", "-c", default=None)
    p.add_argument("--key-file", default=None)
    p.add_argument("--join-timeout", type=float, default=60.0)
    p.add_argument("--protocol-version", type=int, default=VERSION)
    p.add_argument("--quiet", "-q", action="store_true")
    args = p.parse_args(argv)
    if args.agent < 1:
        p.error("--agent: expected an id >= 1")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse(argv)
    try:
        key = read_key(args.key_file)
    except (OSError, ValueError, KeyError) as exc:
        print(f"minimal_agent.py: error: {exc}", file=sys.stderr)
        return 2
    agent = MinimalAgent(args, key)
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda signum, frame: agent.q.put(("signal", signum, b"")))
    try:
        return agent.main(zenoh_config(args))
    except Refused as exc:
        print(f"error: {exc}", file=sys.stderr, flush=True)
        return 1


if __name__ == "__main__":
    sys.exit(main())

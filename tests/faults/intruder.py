"""An intruder peer for bipform's fault tests: captures, duplicates, replays and forges messages.

    python tests/faults/intruder.py --mode record|dup|outsider|insider|squatter|tokens --run RUN
        [--capture FILE] [--replay FILE]          (driven by JSON lines on stdin)

It opens its own Zenoh session (peer, 127.0.0.1, multicast scouting off) to the run's
endpoint, meshes with every peer of the run, subscribes to ``bipform/<run>/**`` (remote
origin only) and captures the genuine ETA / U / MEAS messages it sees. It holds no key of
the run, except in ``insider`` mode (``BIPFORM_INSIDER_KEYS``: the keys agent 2's CONFIG
hands a compromised agent 2 process, protocol v2: its links and its channel, never the
run's secret). Commands (one JSON object per line, one JSON reply per command):

``connect``       endpoints, peers (how many sessions to mesh with), keys {key: receivers},
                  ids {key: [receiver ids]}, sizes {h, u: {i: floats}, meas: {i: floats}}
                  -> ``ready``
``squat``         (mode squatter) a queryable on ``config/agent/*`` that answers every JOIN
                  with forged replies (garbage, a plain-text refusal, a CONFIG and a refusal
                  MACed with a wrong key) -> ``squatting``; ``squat_off`` -> how many queries
``tokens``        (mode tokens) agents: ids -> liveliness tokens ``alive/orchestrator`` and
                  ``alive/agent/<i>`` declared by this outsider -> ``tokens``
``dup_on``        from now on re-put every captured genuine message on its key at once
``dup_off``       stop; reply with what was put
``replay_steps``  k: re-put, on every key, the newest captured message of a step <= k - 2
``attack``        k: the forged set of the mode (below), then the messages of ``--replay``
                  (an earlier run) moved onto this run's keys
``save``          write the captured messages to ``--capture`` (JSON lines)
``quit``

Every reply lists ``puts``: ``{"key", "reason", "n", "what"}`` -- the reason each receiver on
that key must count (``replay`` = stale or duplicate, depending on when it arrives).

outsider  wrong secret (bad_mac) on every eta/u/meas key and a forged ``abort`` on the
          control key; another run's tag (foreign_run); unsigned garbage and short frames
          (malformed); NaN values under a wrong MAC (bad_mac); the right layout with a zero
          MAC (bad_mac).
insider   agent 2's keys (v2: a MAC per receiver, keyed per link): (a) every message kind
          as someone else -- eta of 0, 1, 3, 4, 5, 6, u / READY / ERROR / STATS / BEAT of
          other agents, measurements of other plants, a CONTROL abort -- MACed with the keys
          it holds (bad_mac everywhere: it holds no key of those channels); (b) with its own
          channel and link keys: wrong number of floats, NaN / +inf, another run id
          (foreign_run), version 1 (version), the wrong sender for the key (wrong_sender),
          the wrong kind for the key (wrong_kind), a step far ahead (future), a length field
          that disagrees, unknown flag bits, a cut frame (malformed), a CONTROL whose payload
          is not a JSON object (malformed at process 2, the only receiver it has a key of).

A put's ``reason`` holds for every receiver of its key unless ``reasons`` {receiver name:
reason} says otherwise (v2: receivers of one message check different keys).
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import struct
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import zenoh
from bipform.agents.peer.keyring import PeerKeyRing, RunKeyRing
from bipform.agents.peer.keys import RunKeys
from bipform.agents.peer.session import make_zenoh_config
from bipform.agents.peer.wire import (
    ENTRY_SIZE,
    HEADER_SIZE,
    MAGIC,
    VERSION,
    Kind,
    Signer,
    run_tag,
)

WRONG_SECRET = b"a guessed secret, not the run's one"
OTHER_RUN = "another-run"
_FLOAT_KINDS = {int(Kind.ETA), int(Kind.U), int(Kind.MEAS)}
_HEADER = struct.Struct("<4sBBHIIQ8sI")


def _wait(pred, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > deadline:
            raise TimeoutError(f"timed out after {timeout:g} s waiting for {what}")
        time.sleep(0.01)


class Intruder:
    def __init__(self, mode: str, run_id: str, capture: str | None, replay: str | None) -> None:
        self.mode = mode
        self.keys = RunKeys(run_id)
        self.run_id = run_id
        self.capture_path = capture
        self.replay_path = replay
        self.session: zenoh.Session | None = None
        self.pubs: dict[str, Any] = {}
        self.receivers: dict[str, int] = {}
        self.sizes: dict[str, Any] = {}
        self.captured: dict[str, list[tuple[int, bytes]]] = {}
        self.dup = False
        self.dup_puts: dict[str, int] = {}
        self._q: queue.Queue = queue.Queue()
        self._keep: list[Any] = []
        self.ring = PeerKeyRing()  # insider: agent 2's keys, as its CONFIG hands them
        text = os.environ.get("BIPFORM_INSIDER_KEYS")
        if mode == "insider":
            if not text:
                raise SystemExit("intruder: insider mode needs BIPFORM_INSIDER_KEYS")
            got = json.loads(text)
            self.ring.add(
                {ch: bytes.fromhex(k) for ch, k in got["keys"].items()},
                out={int(j): v for j, v in got["out"].items()},
            )
        self.ids: dict[str, list[int]] = {}
        self.squat_queries = 0
        self._worker = threading.Thread(target=self._work, daemon=True)
        self._worker.start()

    # -- zenoh ---------------------------------------------------------------------------
    def connect(
        self,
        endpoints: list[str],
        peers: int,
        keys: dict[str, int],
        sizes: dict[str, Any],
        ids: dict[str, list[int]] | None = None,
    ) -> dict[str, Any]:
        self.receivers = dict(keys)
        self.ids = dict(ids or {})
        self.sizes = sizes
        s = self.session = zenoh.open(
            make_zenoh_config(connect=endpoints, listen=["tcp/127.0.0.1:0"])
        )
        _wait(lambda: len(list(s.info.peers_zid())) >= peers, 20, f"{peers} peers to mesh with")
        put = self._q.put

        def on_sample(sample: zenoh.Sample) -> None:
            put((str(sample.key_expr), sample.payload.to_bytes()))

        self._keep.append(
            s.declare_subscriber(
                f"{self.keys.root}/**",
                zenoh.handlers.Callback(on_sample, indirect=False),
                allowed_origin=zenoh.Locality.REMOTE,
            )
        )
        for key in keys:
            self.pubs[key] = s.declare_publisher(
                key,
                congestion_control=zenoh.CongestionControl.BLOCK,
                allowed_destination=zenoh.Locality.REMOTE,
            )
        _wait(
            lambda: all(self.pubs[k].matching_status.matching for k, n in keys.items() if n),
            20,
            "the subscribers of the run's keys",
        )
        return {"event": "ready", "peers": len(list(s.info.peers_zid()))}

    def _work(self) -> None:
        while True:
            item = self._q.get()
            try:
                if item is None:
                    return
                key, data = item
                if len(data) < HEADER_SIZE + ENTRY_SIZE or data[:4] != MAGIC:
                    continue
                _, _, kind, flags, _, _, k, _, _ = _HEADER.unpack_from(data)
                if kind not in _FLOAT_KINDS or flags:
                    continue  # join-time repeats, control traffic: not captured
                self.captured.setdefault(key, []).append((k, data))
                if self.dup and key in self.pubs:
                    self.pubs[key].put(data)
                    self.dup_puts[key] = self.dup_puts.get(key, 0) + 1
            finally:
                self._q.task_done()

    def close(self) -> None:
        self._q.put(None)
        self._worker.join(5)
        for obj in reversed(self._keep):
            try:
                obj.undeclare()
            except Exception:  # noqa: BLE001 - the session may be gone
                pass
        for pub in self.pubs.values():
            try:
                pub.undeclare()
            except Exception:  # noqa: BLE001
                pass
        if self.session is not None:
            self.session.close()
            self.session = None

    # -- commands ------------------------------------------------------------------------
    def dup_on(self) -> dict[str, Any]:
        self.dup = True
        return {"event": "dup_on"}

    def dup_off(self) -> dict[str, Any]:
        self._q.join()  # what was queued while on is put before the flag goes down
        self.dup = False
        self._q.join()
        puts = [
            {"key": k, "reason": "replay", "n": n, "what": "duplicate of a genuine message"}
            for k, n in sorted(self.dup_puts.items())
        ]
        return {"event": "dup_off", "puts": puts, "seen": self._seen()}

    def _seen(self) -> list[str]:
        return sorted(self.captured)

    def _put(
        self, puts: list[dict[str, Any]], key: str, data: bytes, reason: str, what: str
    ) -> None:
        self.pubs[key].put(data)
        puts.append({"key": key, "reason": reason, "n": 1, "what": what})

    def replay_steps(self, k: int) -> dict[str, Any]:
        self._q.join()
        puts: list[dict[str, Any]] = []
        for key, msgs in sorted(self.captured.items()):
            old = [m for m in msgs if m[0] <= k - 2]
            if old and key in self.pubs:
                kk, data = max(old, key=lambda m: m[0])
                self._put(puts, key, data, "replay", f"genuine message of step {kk} replayed")
        return {"event": "replayed", "puts": puts, "seen": self._seen()}

    def save(self) -> dict[str, Any]:
        self._q.join()
        assert self.capture_path is not None
        n = 0
        with open(self.capture_path, "w", encoding="utf-8") as f:
            for key, msgs in sorted(self.captured.items()):
                for k, data in msgs:
                    f.write(
                        json.dumps({"run": self.run_id, "key": key, "k": k, "data": data.hex()})
                        + "\n"
                    )
                    n += 1
        return {"event": "saved", "messages": n, "seen": self._seen()}

    def attack(self, k: int) -> dict[str, Any]:
        self._q.join()
        puts: list[dict[str, Any]] = []
        if self.mode == "outsider":
            self._outsider(k + 1, puts)
        elif self.mode == "insider":
            self._insider(k + 1, puts)
        else:
            raise ValueError(f"attack: not in mode {self.mode}")
        self._replay_run(puts)
        return {"event": "attacked", "puts": puts, "seen": self._seen()}

    def _ids(self) -> list[int]:
        return sorted(int(i) for i in self.sizes["u"])

    def _to(self, key: str) -> list[int]:
        """The receiver ids of ``key`` (each gets a MAC entry)."""
        return self.ids.get(key) or [0]

    def _outsider(self, now: int, puts: list[dict[str, Any]]) -> None:
        K = self.keys
        h = int(self.sizes["h"])
        to = self._to
        wrong = _Forge(RunKeyRing(WRONG_SECRET, self.run_id), self.run_id, to)
        other = _Forge(RunKeyRing(WRONG_SECRET, OTHER_RUN), OTHER_RUN, to)
        ids = self._ids()
        put = self._put
        for j in [0, *ids]:
            put(
                puts,
                K.eta(j),
                wrong.floats(K.eta(j), Kind.ETA, j, j, now, np.full(h, 1e3)),
                "bad_mac",
                f"eta_{j}({now}) under a wrong secret",
            )
        for i in ids:
            nu, nm = int(self.sizes["u"][str(i)]), int(self.sizes["meas"][str(i)])
            put(
                puts,
                K.u(i),
                wrong.floats(K.u(i), Kind.U, i, i, now, np.zeros(nu)),
                "bad_mac",
                f"u_{i}({now}) under a wrong secret",
            )
            put(
                puts,
                K.meas(i),
                wrong.floats(K.meas(i), Kind.MEAS, 0, i, now, np.full(nm, -5.0)),
                "bad_mac",
                f"measurement of plant {i} under a wrong secret",
            )
        put(
            puts,
            K.control,
            wrong.json(K.control, Kind.CONTROL, 0, 0, 10**6, {"cmd": "abort", "reason": "forged"}),
            "bad_mac",
            "a forged abort under a wrong secret",
        )
        put(
            puts,
            K.eta(4),
            other.floats(K.eta(4), Kind.ETA, 4, 4, now, np.zeros(h)),
            "foreign_run",
            "eta_4 with another run's tag",
        )
        put(
            puts,
            K.u(1),
            other.floats(K.u(1), Kind.U, 1, 1, now, np.zeros(int(self.sizes["u"]["1"]))),
            "foreign_run",
            "u_1 with another run's tag",
        )
        put(
            puts,
            K.control,
            other.json(K.control, Kind.CONTROL, 0, 0, 1, {"cmd": "stop"}),
            "foreign_run",
            "a stop with another run's tag",
        )
        put(puts, K.eta(1), b"\x00" + os.urandom(99), "malformed", "100 random bytes")
        put(puts, K.u(3), b"\x00" * 10, "malformed", "a 10-byte frame")
        put(puts, K.meas(2), MAGIC + b"\x01", "malformed", "a bare magic")
        put(
            puts,
            K.eta(4),
            wrong.floats(K.eta(4), Kind.ETA, 4, 4, now, np.full(h, np.nan)),
            "bad_mac",
            "NaN values under a wrong secret",
        )
        for key, kind, snd, sub, n in (
            (K.meas(2), Kind.MEAS, 0, 2, 4),
            (K.u(4), Kind.U, 4, 4, int(self.sizes["u"]["4"])),
        ):
            payload = np.zeros(n).tobytes()
            body = (
                _HEADER.pack(
                    MAGIC, VERSION, int(kind), 0, snd, sub, now, run_tag(self.run_id), len(payload)
                )
                + payload
            )
            zeros = b"".join(struct.pack("<I", r) + bytes(ENTRY_SIZE - 4) for r in to(key))
            put(puts, key, body + zeros, "bad_mac", "the right layout, zero MACs")

    def _insider(self, now: int, puts: list[dict[str, Any]]) -> None:
        K = self.keys
        h = int(self.sizes["h"])
        ids = self._ids()
        put = self._put
        own = self.ring.key("orch/2")
        assert own is not None, "the insider holds no keys of agent 2"
        # (a) as someone else, on every message kind: the best it can do is to MAC with a key
        # it holds; never an entry for agent 2's own process (that would be lying to itself)
        fake = _Forge(_OneKey(own), self.run_id, lambda key: [r for r in self._to(key) if r != 2])
        eta = np.full(h, 0.25)
        for j in [0, *ids]:
            if j == 2:
                continue
            put(
                puts,
                K.eta(j),
                fake.floats(K.eta(j), Kind.ETA, j, j, now, eta),
                "bad_mac",
                f"eta_{j}({now}) forged by agent 2",
            )
        for i in ids:
            if i == 2:
                continue
            nu, nm = int(self.sizes["u"][str(i)]), int(self.sizes["meas"][str(i)])
            put(
                puts,
                K.u(i),
                fake.floats(K.u(i), Kind.U, i, i, now, np.zeros(nu)),
                "bad_mac",
                f"u_{i}({now}) forged by agent 2",
            )
            put(
                puts,
                K.meas(i),
                fake.floats(K.meas(i), Kind.MEAS, 0, i, now, np.full(nm, 3.0)),
                "bad_mac",
                f"measurement of plant {i} forged by agent 2",
            )
        for kind, i, obj, what in (
            (Kind.ERROR, 3, {"error": "forged", "step": now}, "an ERROR of agent 3"),
            (Kind.READY, 5, {"agents": [5]}, "a READY of agent 5"),
            (Kind.STATS, 6, {"agents": {}}, "a STATS of agent 6"),
            (Kind.BEAT, 1, {}, "a BEAT of agent 1"),
        ):
            put(puts, K.u(i), fake.json(K.u(i), kind, i, i, now, obj), "bad_mac", what + " forged")
        put(
            puts,
            K.control,
            fake.json(K.control, Kind.CONTROL, 0, 0, 10**6, {"cmd": "abort", "reason": "forged"}),
            "bad_mac",
            "a CONTROL abort forged by agent 2",
        )
        # (b) with its own keys (its channel orch/2, its link 2 -> 3): malformed in every way
        S = Signer(self.ring, self.run_id)
        other = Signer(self.ring, OTHER_RUN)
        nu2 = int(self.sizes["u"]["2"])
        e2 = K.eta(2)
        put(puts, e2, S.floats(Kind.ETA, 2, 2, now, np.zeros(h + 1)), "malformed", "eta_2 +1 float")
        put(puts, e2, S.floats(Kind.ETA, 2, 2, now, np.full(h, np.nan)), "malformed", "eta_2 NaN")
        put(puts, K.u(2), S.floats(Kind.U, 2, 2, now, np.zeros(nu2 - 1)), "malformed", "u_2 -1")
        put(puts, K.u(2), S.floats(Kind.U, 2, 2, now, np.full(nu2, np.inf)), "malformed", "u_2 inf")
        put(puts, e2, other.floats(Kind.ETA, 2, 2, now, eta), "foreign_run", "eta_2, another run")
        put(
            puts,
            K.u(2),
            S.encode(Kind.U, 2, 2, now, bytes(8 * nu2), version=1),
            "version",
            "u_2 in wire protocol version 1",
        )
        put(
            puts,
            K.u(3),
            S.floats(Kind.U, 2, 2, now, np.zeros(nu2)),
            "wrong_sender",
            "u_2 on agent 3's key",
        )
        put(
            puts,
            K.u(2),
            S.floats(Kind.MEAS, 0, 2, now, np.zeros(4), to=[0]),
            "wrong_kind",
            "a MEAS message (channel orch/2) on agent 2's u key",
        )
        put(puts, e2, S.floats(Kind.ETA, 2, 2, now + 50, eta), "future", f"eta_2({now + 50})")
        put(
            puts,
            K.u(2),
            S.floats(Kind.U, 2, 2, now + 50, np.zeros(nu2)),
            "future",
            f"u_2({now + 50})",
        )
        put(puts, e2, S.floats(Kind.ETA, 2, 2, now, eta) + b"\x00", "malformed", "1 byte more")
        put(
            puts,
            e2,
            S.floats(Kind.ETA, 2, 2, now, eta, flags=0x0100),
            "malformed",
            "unknown flag bits",
        )
        put(puts, e2, S.floats(Kind.ETA, 2, 2, now, eta)[:60], "malformed", "a frame cut at 60")
        others = {f"process {i}": "bad_mac" for i in ids if i != 2}
        for n, payload, what in (
            (0, b"\xff\xfe", "a CONTROL that is not UTF-8 JSON"),
            (1, b"[1]", "a CONTROL whose JSON is not an object"),
        ):
            # one key for every entry: valid only for process 2 (orch/2), bad_mac elsewhere
            data = Signer(_OneKey(own), self.run_id).encode(
                Kind.CONTROL, 0, 0, 10**6 + n, payload, to=self._to(K.control)
            )
            puts.append(
                {"key": K.control, "reason": "malformed", "n": 1, "what": what, "reasons": others}
            )
            self.pubs[K.control].put(data)

    # -- the join and liveliness attacks ---------------------------------------------------
    def squat(self) -> dict[str, Any]:
        """A queryable on every agent's configuration key that answers with forgeries."""
        assert self.session is not None
        wrong = Signer(_OneKey(b"w" * 32), self.run_id)

        def on_query(query: zenoh.Query) -> None:
            try:
                i = int(str(query.key_expr).rsplit("/", 1)[-1])
                self.squat_queries += 1
                query.reply(query.key_expr, b"\x00garbage instead of a configuration")
                fake = {"config": {"i": i}, "run": self.run_id, "protocol": VERSION}
                query.reply(query.key_expr, wrong.json(Kind.CONFIG, 0, i, 0, fake, to=[i]))
                query.reply_err(f"run {self.run_id} has no agent {i} (a forged refusal)")
            except Exception:  # noqa: BLE001 - a bad query: ignore
                pass
            finally:
                query.drop()

        self._keep.append(
            self.session.declare_queryable(
                f"{self.keys.root}/config/agent/*",
                zenoh.handlers.Callback(on_query, indirect=False),
            )
        )
        return {"event": "squatting"}

    def squat_off(self) -> dict[str, Any]:
        return {"event": "squat_off", "queries": self.squat_queries}

    def tokens(self, agents: list[int]) -> dict[str, Any]:
        """Liveliness tokens for the orchestrator and the given agents: anyone can declare
        them; a run that trusts them keeps a dead peer alive."""
        assert self.session is not None
        names = [self.keys.alive_orchestrator, *[self.keys.alive_agent(i) for i in agents]]
        for key in names:
            self._keep.append(self.session.liveliness().declare_token(key))
        return {"event": "tokens", "tokens": names}

    def _replay_run(self, puts: list[dict[str, Any]]) -> None:
        """The newest captured message per key of an earlier run, on this run's keys."""
        if not self.replay_path:
            return
        newest: dict[str, tuple[int, str, bytes]] = {}
        for line in Path(self.replay_path).read_text(encoding="utf-8").splitlines():
            rec = json.loads(line)
            old_root = RunKeys(rec["run"]).root
            key = self.keys.root + rec["key"][len(old_root) :]
            if key not in newest or rec["k"] > newest[key][0]:
                newest[key] = (rec["k"], rec["run"], bytes.fromhex(rec["data"]))
        for key, (k, run, data) in sorted(newest.items()):
            if key in self.pubs:
                same = run == self.run_id
                self._put(
                    puts,
                    key,
                    data,
                    "bad_mac" if same else "foreign_run",
                    f"genuine message of step {k} of run {run}"
                    + (" (same run id, another secret)" if same else ""),
                )


class _OneKey:
    """A forger's ring: one key it holds, used for whatever channel it signs."""

    def __init__(self, key: bytes) -> None:
        self._key = key

    def key(self, channel: str) -> bytes:
        return self._key

    def receivers(self, kind: int, sender: int, subject: int) -> tuple[int, ...]:
        return (0,)


class _Forge:
    """A Signer whose messages carry MAC entries for the receivers of the key they go to."""

    def __init__(self, ring: Any, run_id: str, to: Any) -> None:
        self._s = Signer(ring, run_id)
        self._to = to

    def floats(self, key: str, kind: Kind, snd: int, sub: int, k: int, *arrays: Any) -> bytes:
        return self._s.floats(kind, snd, sub, k, *arrays, to=self._to(key))

    def json(self, key: str, kind: Kind, snd: int, sub: int, k: int, obj: Any) -> bytes:
        return self._s.json(kind, snd, sub, k, obj, to=self._to(key))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--mode",
        choices=("record", "dup", "outsider", "insider", "squatter", "tokens"),
        required=True,
    )
    ap.add_argument("--run", required=True)
    ap.add_argument("--capture", default=None)
    ap.add_argument("--replay", default=None)
    args = ap.parse_args(argv)
    it = Intruder(args.mode, args.run, args.capture, args.replay)
    reply = print
    try:
        for line in sys.stdin:
            if not line.strip():
                continue
            cmd = json.loads(line)
            name = cmd.pop("cmd")
            if name == "quit":
                break
            try:
                out = getattr(it, name)(**cmd)
            except Exception as exc:  # reported to the harness, which fails the run
                out = {"error": f"{name}: {type(exc).__name__}: {exc}"}
            reply(json.dumps(out), flush=True)
    finally:
        it.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())

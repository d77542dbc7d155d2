"""An intruder peer for bipform's fault tests: captures, duplicates, replays and forges messages.

    python tests/faults/intruder.py --mode record|dup|outsider|insider --run RUN
        [--capture FILE] [--replay FILE]          (driven by JSON lines on stdin)

It opens its own Zenoh session (peer, 127.0.0.1, multicast scouting off) to the run's
endpoint, meshes with every peer of the run, subscribes to ``bipform/<run>/**`` (remote
origin only) and captures the genuine ETA / U / MEAS messages it sees. It does not know the
run's secret, except in ``insider`` mode (``BIPFORM_SECRET``: a peer that holds the key but
sends malformed data). Commands (one JSON object per line, one JSON reply per command):

``connect``       endpoints, peers (how many sessions to mesh with), keys {key: receivers},
                  sizes {h, u: {i: floats}, meas: {i: floats}} -> ``ready``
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
insider   signed with the run's secret, but: wrong number of floats, NaN / +inf / -inf,
          another run id (foreign_run), version 2 (version), the wrong sender for the key
          (wrong_sender), the wrong kind for the key (wrong_kind), a step far ahead (future),
          a length field that disagrees (malformed), unknown flag bits (malformed), a
          control message whose payload is not a JSON object (malformed).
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
from bipform.agents.peer.keys import RunKeys
from bipform.agents.peer.session import make_zenoh_config
from bipform.agents.peer.wire import HEADER_SIZE, MAGIC, TAG_SIZE, Kind, Signer, run_tag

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
        secret = os.environ.get("BIPFORM_SECRET")
        self.secret = bytes.fromhex(secret) if secret else None
        if mode == "insider" and self.secret is None:
            raise SystemExit("intruder: insider mode needs BIPFORM_SECRET")
        self._worker = threading.Thread(target=self._work, daemon=True)
        self._worker.start()

    # -- zenoh ---------------------------------------------------------------------------
    def connect(
        self, endpoints: list[str], peers: int, keys: dict[str, int], sizes: dict[str, Any]
    ) -> dict[str, Any]:
        self.receivers = dict(keys)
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
                if len(data) < HEADER_SIZE + TAG_SIZE or data[:4] != MAGIC:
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

    def _outsider(self, now: int, puts: list[dict[str, Any]]) -> None:
        K = self.keys
        h = int(self.sizes["h"])
        wrong = Signer(WRONG_SECRET, self.run_id)
        other = Signer(WRONG_SECRET, OTHER_RUN)
        ids = self._ids()
        put = self._put
        for j in [0, *ids]:
            put(
                puts,
                K.eta(j),
                wrong.floats(Kind.ETA, j, j, now, np.full(h, 1e3)),
                "bad_mac",
                f"eta_{j}({now}) under a wrong secret",
            )
        for i in ids:
            nu, nm = int(self.sizes["u"][str(i)]), int(self.sizes["meas"][str(i)])
            put(
                puts,
                K.u(i),
                wrong.floats(Kind.U, i, i, now, np.zeros(nu)),
                "bad_mac",
                f"u_{i}({now}) under a wrong secret",
            )
            put(
                puts,
                K.meas(i),
                wrong.floats(Kind.MEAS, 0, i, now, np.full(nm, -5.0)),
                "bad_mac",
                f"measurement of plant {i} under a wrong secret",
            )
        put(
            puts,
            K.control,
            wrong.json(Kind.CONTROL, 0, 0, 10**6, {"cmd": "abort", "reason": "forged"}),
            "bad_mac",
            "a forged abort under a wrong secret",
        )
        put(
            puts,
            K.eta(4),
            other.floats(Kind.ETA, 4, 4, now, np.zeros(h)),
            "foreign_run",
            "eta_4 with another run's tag",
        )
        put(
            puts,
            K.u(1),
            other.floats(Kind.U, 1, 1, now, np.zeros(int(self.sizes["u"]["1"]))),
            "foreign_run",
            "u_1 with another run's tag",
        )
        put(
            puts,
            K.control,
            other.json(Kind.CONTROL, 0, 0, 1, {"cmd": "stop"}),
            "foreign_run",
            "a stop with another run's tag",
        )
        put(puts, K.eta(1), b"\x00" + os.urandom(99), "malformed", "100 random bytes")
        put(puts, K.u(3), b"\x00" * 10, "malformed", "a 10-byte frame")
        put(puts, K.meas(2), MAGIC + b"\x01", "malformed", "a bare magic")
        put(
            puts,
            K.eta(4),
            wrong.floats(Kind.ETA, 4, 4, now, np.full(h, np.nan)),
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
                    MAGIC, 1, int(kind), 0, snd, sub, now, run_tag(self.run_id), len(payload)
                )
                + payload
            )
            put(puts, key, body + bytes(TAG_SIZE), "bad_mac", "the right layout, a zero MAC")

    def _insider(self, now: int, puts: list[dict[str, Any]]) -> None:
        K = self.keys
        h = int(self.sizes["h"])
        assert self.secret is not None
        S = Signer(self.secret, self.run_id)
        other = Signer(self.secret, OTHER_RUN)
        ids = self._ids()
        put = self._put
        eta = np.full(h, 0.25)
        for j in [0, *ids]:
            put(
                puts,
                K.eta(j),
                S.floats(Kind.ETA, j, j, now, np.zeros(h + 1)),
                "malformed",
                f"eta_{j} with {h + 1} floats",
            )
        put(
            puts,
            K.eta(4),
            S.floats(Kind.ETA, 4, 4, now, np.array([0, np.nan, 0, 0.0])),
            "malformed",
            "eta_4 with a NaN",
        )
        put(
            puts,
            K.eta(1),
            S.floats(Kind.ETA, 1, 1, now, np.full(h, np.inf)),
            "malformed",
            "eta_1 = +inf",
        )
        put(
            puts,
            K.eta(0),
            S.floats(Kind.ETA, 0, 0, now, np.full(h, -np.inf)),
            "malformed",
            "r = -inf",
        )
        for i in ids:
            nu, nm = int(self.sizes["u"][str(i)]), int(self.sizes["meas"][str(i)])
            put(
                puts,
                K.u(i),
                S.floats(Kind.U, i, i, now, np.zeros(nu - 1)),
                "malformed",
                f"u_{i} with {nu - 1} floats",
            )
            put(
                puts,
                K.meas(i),
                S.floats(Kind.MEAS, 0, i, now, np.full(nm, np.inf)),
                "malformed",
                f"measurement of plant {i} = +inf",
            )
        nu2 = int(self.sizes["u"]["2"])
        put(
            puts,
            K.u(2),
            S.floats(Kind.U, 2, 2, now, np.full(nu2, np.nan)),
            "malformed",
            "u_2 = NaN",
        )
        nm3 = int(self.sizes["meas"]["3"])
        put(
            puts,
            K.meas(3),
            S.floats(Kind.MEAS, 0, 3, now, np.zeros(nm3 + 2)),
            "malformed",
            f"measurement of plant 3 with {nm3 + 2} floats",
        )
        put(
            puts,
            K.eta(4),
            other.floats(Kind.ETA, 4, 4, now, eta),
            "foreign_run",
            "eta_4 signed for another run id",
        )
        put(
            puts,
            K.u(1),
            other.floats(Kind.U, 1, 1, now, np.zeros(int(self.sizes["u"]["1"]))),
            "foreign_run",
            "u_1 signed for another run id",
        )
        put(
            puts,
            K.eta(4),
            S.encode(Kind.ETA, 4, 4, now, eta.tobytes(), version=2),
            "version",
            "eta_4 in wire protocol version 2",
        )
        put(
            puts,
            K.u(6),
            S.encode(Kind.U, 6, 6, now, bytes(8 * int(self.sizes["u"]["6"])), version=2),
            "version",
            "u_6 in wire protocol version 2",
        )
        put(
            puts,
            K.eta(4),
            S.floats(Kind.ETA, 5, 5, now, eta),
            "wrong_sender",
            "eta_5 on agent 4's key",
        )
        put(
            puts,
            K.u(3),
            S.floats(Kind.U, 4, 4, now, np.zeros(int(self.sizes["u"]["4"]))),
            "wrong_sender",
            "u_4 on agent 3's key",
        )
        put(
            puts,
            K.meas(2),
            S.floats(Kind.MEAS, 1, 2, now, np.zeros(int(self.sizes["meas"]["2"]))),
            "wrong_sender",
            "a measurement of plant 2 signed by agent 1",
        )
        put(
            puts,
            K.eta(4),
            S.floats(Kind.U, 4, 4, now, eta),
            "wrong_kind",
            "a U message on agent 4's eta key",
        )
        put(
            puts,
            K.meas(1),
            S.floats(Kind.ETA, 1, 1, now, eta),
            "wrong_kind",
            "an ETA message on plant 1's measurement key",
        )
        put(
            puts,
            K.u(5),
            S.floats(Kind.MEAS, 0, 5, now, np.zeros(4)),
            "wrong_kind",
            "a MEAS message on agent 5's u key",
        )
        put(puts, K.eta(4), S.floats(Kind.ETA, 4, 4, now + 50, eta), "future", f"eta_4({now + 50})")
        put(
            puts,
            K.u(5),
            S.floats(Kind.U, 5, 5, now + 50, np.zeros(int(self.sizes["u"]["5"]))),
            "future",
            f"u_5({now + 50})",
        )
        put(
            puts,
            K.meas(6),
            S.floats(Kind.MEAS, 0, 6, now + 50, np.zeros(int(self.sizes["meas"]["6"]))),
            "future",
            f"measurement of plant 6 at step {now + 50}",
        )
        put(
            puts,
            K.eta(4),
            S.floats(Kind.ETA, 4, 4, now, eta) + b"\x00",
            "malformed",
            "a length field that disagrees with the frame",
        )
        put(
            puts,
            K.eta(4),
            S.floats(Kind.ETA, 4, 4, now, eta, flags=0x0100),
            "malformed",
            "unknown flag bits",
        )
        put(
            puts,
            K.eta(4),
            S.floats(Kind.ETA, 4, 4, now, eta)[:60],
            "malformed",
            "a frame cut at 60 bytes",
        )
        put(
            puts,
            K.control,
            S.encode(Kind.CONTROL, 0, 0, 10**6, b"\xff\xfe"),
            "malformed",
            "a control message that is not UTF-8 JSON",
        )
        put(
            puts,
            K.control,
            S.encode(Kind.CONTROL, 0, 0, 10**6 + 1, b"[1]"),
            "malformed",
            "a control message whose JSON is not an object",
        )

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


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mode", choices=("record", "dup", "outsider", "insider"), required=True)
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

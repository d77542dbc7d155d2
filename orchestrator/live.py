"""``bipform run --live``: the run's Foxglove channels over the Foxglove WebSocket protocol.

:class:`LiveView` is an observer of the lock-step master. It serves, through the Foxglove
SDK's WebSocket server (``foxglove-sdk``), the channels the log holds for a viewer:
``/formation/scene`` (``foxglove.SceneUpdate``), ``/formation/events`` (``foxglove.Log``),
``/formation/status``, ``/formation/errors``, ``/formation/max_error`` and every
``/agent/<i>/e``, with the log's
schemas and payloads (:mod:`~bipform.orchestrator.log.foxglove`). Open it in Foxglove with
"Open connection" -> Foxglove WebSocket -> ``ws://HOST:PORT``.

Bounded rate: a step is sent when ``1 / rate`` seconds have passed since the last step sent
(``rate = 0``: every step), the last step always; events and status changes are always
sent. The scene's trails still take every step. Sending a step costs a scene payload and
N + 1 small JSON messages handed to the SDK, whose server thread (Rust) writes them to the
clients, so at the default 30 steps/s the lock-step loses well under a per cent.

After the run the final state (scene, errors, status) is sent again every ``repeat``
seconds, so a viewer that connects late sees it, until :meth:`close` (``bipform run`` waits
for Ctrl-C). ``wait`` seconds: before step 0, wait for a client to subscribe to every
channel (a viewer, or a test client that must see every step).
"""

from __future__ import annotations

import json
import math
import threading
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from ..errors import BipformError
from .log.foxglove import (
    DEFAULT_TRAIL,
    ERRORS_TOPIC,
    EVENTS_TOPIC,
    SCENE_TOPIC,
    STATUS_TOPIC,
    FormationScene,
    RunEvents,
    SceneGeometry,
    errors_payload,
    errors_schema,
    foxglove_schema,
    max_abs_error,
    status_schema,
)
from .log.mcaplog import MAX_ERROR_TOPIC, _schema, encode_values
from .observers import RunInfo, RunResult, StepRecord

__all__ = ["LiveError", "LiveView", "parse_live_address", "DEFAULT_LIVE", "DEFAULT_RATE"]

DEFAULT_LIVE = "127.0.0.1:8765"
DEFAULT_RATE = 30.0


class LiveError(BipformError, ValueError):
    """The live view cannot start (bad address, port taken, SDK missing)."""


def parse_live_address(text: str) -> tuple[str, int]:
    """``HOST:PORT`` (or ``PORT``, or ``:PORT``) -> (host, port); host defaults to 127.0.0.1."""
    host, sep, port = text.rpartition(":")
    if not sep:
        host, port = "", text
    host = host.strip("[]") or "127.0.0.1"
    try:
        num = int(port)
    except ValueError:
        raise LiveError(f"--live: expected HOST:PORT, got {text!r}") from None
    if not 0 <= num <= 65535:
        raise LiveError(f"--live: port {num} outside 0..65535")
    return host, num


def _json(obj: Any) -> bytes:
    return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()


class LiveView:
    """Serve a run's view channels to Foxglove while it steps (an observer).

    Parameters
    ----------
    host, port : where the WebSocket server listens (port 0: any free port; see ``port``).
    rate : steps sent per second at most (0: every step).
    wait : seconds to wait at ``start`` for a client subscribed to every channel (0: none).
    repeat : seconds between re-sends of the final state after the run.
    trail : steps of each vehicle's trail in the scene.
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 8765,
        *,
        rate: float = DEFAULT_RATE,
        wait: float = 0.0,
        repeat: float = 1.0,
        trail: int = DEFAULT_TRAIL,
    ) -> None:
        if rate < 0 or not math.isfinite(rate):
            raise LiveError(f"--live-rate: expected steps per second >= 0, got {rate}")
        if wait < 0:
            raise LiveError(f"--live-wait: expected seconds >= 0, got {wait}")
        self.host, self.requested_port = host, int(port)
        self.rate, self.wait, self.repeat, self.trail = float(rate), float(wait), repeat, trail
        self.port: int | None = None
        self.sent_steps = 0
        self._min_gap = 0.0 if rate == 0 else 1.0 / rate
        self._last_sent = -math.inf
        self._server: Any = None
        self._ctx: Any = None
        self._channels: dict[str, Any] = {}
        self._subscribed: set[str] = set()
        self._all_subscribed = threading.Event()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._repeater: threading.Thread | None = None
        self._info: RunInfo | None = None
        self._scene: FormationScene | None = None
        self._events: RunEvents | None = None
        self._pending: tuple[int, StepRecord, bool] | None = None
        self._final: list[tuple[str, bytes, int]] = []

    @property
    def serving(self) -> bool:
        """True from a successful ``start`` until :meth:`close`."""
        return self._server is not None

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    # -- observer protocol --------------------------------------------------------------
    def start(self, info: RunInfo) -> None:
        try:
            import foxglove
        except ImportError as exc:
            raise LiveError(
                f"--live needs the Foxglove SDK (pip install foxglove-sdk): {exc}"
            ) from None
        self._info = info
        sc = info.scenario
        self._scene = FormationScene(SceneGeometry.of(sc, info.design), trail=self.trail)
        self._events = RunEvents(info)
        self._Cr = np.asarray(sc.leader.C, dtype=float)
        self._d = np.asarray(info.design.graph.d, dtype=float)
        # the context binds the channels to the server: kept, or the channels close
        self._ctx = ctx = foxglove.Context()

        def channel(topic: str, name: str, data: bytes) -> None:
            schema = foxglove.Schema(name=name, encoding="jsonschema", data=data)
            self._channels[topic] = foxglove.Channel(
                topic, schema=schema, message_encoding="json", context=ctx
            )

        channel(SCENE_TOPIC, "foxglove.SceneUpdate", foxglove_schema("foxglove.SceneUpdate"))
        channel(EVENTS_TOPIC, "foxglove.Log", foxglove_schema("foxglove.Log"))
        channel(STATUS_TOPIC, "bipform.RunStatus", _json(status_schema()))
        channel(ERRORS_TOPIC, "bipform.ErrorNorms", _json(errors_schema()))
        channel(MAX_ERROR_TOPIC, "bipform.MaxFormationError", _json(_schema("max_error")))
        for i in range(1, sc.N + 1):
            channel(f"/agent/{i}/e", "bipform.FormationError", _json(_schema("e")))

        view = self

        class _Listener(foxglove.ServerListener):  # type: ignore[misc]
            def on_subscribe(self, client: Any, channel: Any) -> None:
                with view._lock:
                    view._subscribed.add(channel.topic)
                    if view._subscribed >= set(view._channels):
                        view._all_subscribed.set()

        try:
            self._server = foxglove.start_server(
                name=f"bipform {info.run_id}",
                host=self.host,
                port=self.requested_port,
                context=ctx,
                server_listener=_Listener(),
            )
        except Exception as exc:  # noqa: BLE001 - the SDK raises its own error types
            raise LiveError(
                f"--live {self.host}:{self.requested_port}: cannot serve: {exc}"
            ) from None
        self.port = int(self._server.port)
        self._stop.clear()
        self._send(self._events.started(), 0)
        if self.wait > 0 and not self._all_subscribed.wait(self.wait):
            missing = sorted(set(self._channels) - self._subscribed)
            self.close()
            raise LiveError(
                f"--live-wait: no client subscribed to {missing[:3]} within {self.wait:g} s "
                f"at {self.url}"
            )

    def step_complete(self, k: int, rec: StepRecord) -> None:
        assert self._scene is not None and self._events is not None
        yr = self._Cr @ np.asarray(rec.r, dtype=float)
        drawn = self._scene.update(k, self._t_ns(k), yr, rec.y)
        news = self._events.step(k, max_abs_error(rec.e), drawn=drawn)
        if news:
            self._send(news, self._t_ns(k))
        now = time.monotonic()
        if now - self._last_sent >= self._min_gap:
            self._last_sent = now
            self._send_step(k, rec, drawn)
            self._pending = None
        else:
            self._pending = (k, rec, drawn)

    def finish(self, result: RunResult) -> None:
        if self._server is None or self._events is None:
            return
        if self._pending is not None:
            k, rec, drawn = self._pending
            self._send_step(k, rec, drawn)
            self._pending = None
        k = max(self._scene.k if self._scene is not None else 0, 0)
        closing = self._events.finished(result)
        self._send(closing, self._t_ns(k))
        # the state a late viewer gets: the last scene, errors and status
        self._final = [m for m in self._final if m[0] != STATUS_TOPIC]
        self._final += [(t, p, self._t_ns(k)) for t, p in closing if t == STATUS_TOPIC]
        self._repeater = threading.Thread(target=self._repeat, name="bipform-live", daemon=True)
        self._repeater.start()

    # -- serving ------------------------------------------------------------------------
    def serve_forever(self) -> None:
        """Keep serving the final state until Ctrl-C (then close)."""
        try:
            while not self._stop.wait(0.5):
                pass
        except KeyboardInterrupt:
            pass
        finally:
            self.close()

    def close(self) -> None:
        """Stop re-sending and stop the server (idempotent)."""
        self._stop.set()
        if self._repeater is not None:
            self._repeater.join()
            self._repeater = None
        if self._server is not None:
            self._server.stop()
            self._server = None

    def _repeat(self) -> None:
        while not self._stop.wait(self.repeat):
            self._send([(t, p) for t, p, _ in self._final], None, times=self._final)

    def _t_ns(self, k: int) -> int:
        assert self._info is not None
        return self._info.time_ns(k)

    def _send(
        self,
        messages: Sequence[tuple[str, bytes]],
        t_ns: int | None,
        *,
        times: Sequence[tuple[str, bytes, int]] = (),
    ) -> None:
        for j, (topic, payload) in enumerate(messages):
            when = times[j][2] if times else t_ns
            self._channels[topic].log(payload, log_time=when)

    def _send_step(self, k: int, rec: StepRecord, drawn: bool) -> None:
        assert self._info is not None and self._scene is not None
        t_ns, t = self._t_ns(k), k * self._info.Ts
        out: list[tuple[str, bytes]] = []
        if drawn and self._scene.k == k:
            out.append((SCENE_TOPIC, self._scene.payload()))
        worst = 0.0
        for i, e in enumerate(rec.e, start=1):
            val, bad = encode_values(e)
            el = np.asarray(e, dtype=float).reshape(-1)
            norm = float(np.linalg.norm(el))
            msg: dict[str, Any] = {"k": k, "t": t, "value": val}
            msg["norm"] = norm if math.isfinite(norm) else None
            if bad:
                msg["nonfinite"] = bad
            out.append((f"/agent/{i}/e", _json(msg)))
            worst = max(worst, float(np.max(np.abs(el)))) if el.size else worst
        me: dict[str, Any] = {"k": k, "t": t, "value": worst if math.isfinite(worst) else None}
        out.append((MAX_ERROR_TOPIC, _json(me)))
        out.append((ERRORS_TOPIC, errors_payload(k, t, rec.e, rec.eta, rec.r, self._d)))
        self._send(out, t_ns)
        self.sent_steps += 1
        self._final = [(topic, payload, t_ns) for topic, payload in out]

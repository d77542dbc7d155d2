"""Zenoh sessions of the bipform peers: the one config builder, callbacks, a bounded close.

Every process of a run (orchestrator, agent processes, plant hosts, router) builds its Zenoh
config with :func:`make_zenoh_config` (from the connection flags of
:mod:`bipform.agents.peer.cli_common`, or from the transport's options) and closes its session
with :func:`close_session`. The callbacks here run on Zenoh's own threads and only put
``(tag, value, bytes)`` onto a queue read by the process's worker.
"""

from __future__ import annotations

import json
import os
import queue
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import zenoh

from ...errors import BipformError

__all__ = [
    "ConfigFiles",
    "close_session",
    "default_listen",
    "endpoint_host",
    "load_zenoh_configs",
    "make_zenoh_config",
    "queue_callback",
    "reply_callback",
    "token_callback",
]

_LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "[::1]")


def endpoint_host(endpoint: str) -> str:
    """The host part of a Zenoh endpoint (``tcp/10.0.0.1:7447`` -> ``10.0.0.1``)."""
    return endpoint.split("/", 1)[-1].rsplit(":", 1)[0]


def default_listen(connect: Sequence[str]) -> list[str]:
    """The listen endpoint of a peer that was given none: an ephemeral port on loopback when
    every connect endpoint is loopback, else on all interfaces (peers must listen so that
    Zenoh's gossip can mesh them; peers do not route for each other)."""
    hosts = [endpoint_host(ep) for ep in connect]
    if hosts and all(h in _LOOPBACK_HOSTS for h in hosts):
        return ["tcp/127.0.0.1:0"]
    return ["tcp/0.0.0.0:0"]


#: one Zenoh JSON5 config file, or several layered in order
ConfigFiles = str | os.PathLike | Sequence[str | os.PathLike]


def _config_paths(config_file: ConfigFiles | None) -> list[Path]:
    if config_file is None:
        return []
    if isinstance(config_file, (str, os.PathLike)):
        return [Path(config_file)]
    return [Path(f) for f in config_file]


def _read_config(path: Path) -> zenoh.Config:
    if not path.is_file():
        raise BipformError(f"zenoh config {path}: no such file")
    try:
        return zenoh.Config.from_file(str(path))
    except Exception as exc:  # zenoh raises its own ZError
        raise BipformError(f"zenoh config {path}: {exc}") from exc


def _differences(value: Any, default: Any, path: str) -> list[tuple[str, Any]]:
    """(path, value) of every leaf of ``value`` that differs from ``default``."""
    if isinstance(value, dict) and isinstance(default, dict):
        out: list[tuple[str, Any]] = []
        for key, sub in value.items():
            out += _differences(sub, default.get(key), f"{path}/{key}" if path else key)
        return out
    return [] if value == default else [(path, value)]


def load_zenoh_configs(config_file: ConfigFiles) -> zenoh.Config:
    """Zenoh's parse of one JSON5 config file, or of several layered in order.

    One file is passed to Zenoh unchanged (``zenoh.Config.from_file``). With several, each
    later file sets what it changes from Zenoh's defaults on top of the earlier ones (e.g.
    a TLS file, then ``specs/zenoh/acl_agents.json5``).
    """
    paths = _config_paths(config_file)
    if not paths:
        raise BipformError("zenoh config: expected at least one file")
    conf = _read_config(paths[0])
    if len(paths) > 1:
        default = json.loads(str(zenoh.Config()))
        for path in paths[1:]:
            layer = json.loads(str(_read_config(path)))
            for key, value in _differences(layer, default, ""):
                try:
                    conf.insert_json5(key, json.dumps(value))
                except Exception as exc:  # zenoh.ZError
                    raise BipformError(f"zenoh config {path}: {key}: {exc}") from exc
    return conf


def make_zenoh_config(
    *,
    mode: str | None = None,
    connect: Sequence[str] = (),
    listen: Sequence[str] | None = None,
    config_file: ConfigFiles | None = None,
    multicast_scouting: bool | None = None,
) -> zenoh.Config:
    """A Zenoh config following zenoh-python's example flags.

    Without a config file: ``mode`` (default "peer"), multicast scouting off unless asked
    for, ``listen`` as given. With a config file (or several, layered in order: see
    :func:`load_zenoh_configs`), only what is given here overrides it. ``listen=None``
    leaves listening to the file (or Zenoh's default); pass a list to set it.
    """
    if _config_paths(config_file):
        conf = load_zenoh_configs(config_file)  # type: ignore[arg-type]
    else:
        conf = zenoh.Config()
        mode = mode or "peer"
        if multicast_scouting is None:
            multicast_scouting = False
    if mode is not None:
        if mode not in ("peer", "client", "router"):
            raise BipformError(f"zenoh mode: expected peer, client or router, got {mode!r}")
        conf.insert_json5("mode", json.dumps(mode))
    if multicast_scouting is not None:
        conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast_scouting)))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if listen is not None:
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    return conf


def close_session(session: zenoh.Session, wait: float = 1.0) -> None:
    """Close ``session``, waiting at most ``wait`` seconds.

    With a link that went down (a host cut off) Zenoh's close waits for the lease (10 s by
    default); the run is over by then, so the rest of the close is left to a daemon thread
    and the process may exit."""
    done = threading.Event()

    def close() -> None:
        try:
            session.close()
        except Exception:  # noqa: BLE001 - already closed / runtime gone
            pass
        finally:
            done.set()

    threading.Thread(target=close, name="zenoh-close", daemon=True).start()
    done.wait(wait)


def queue_callback(q: queue.SimpleQueue, tag: int, slot: int) -> zenoh.handlers.Callback:
    """A subscriber callback on Zenoh's own thread: ``(tag, slot, payload bytes)`` onto ``q``."""
    put = q.put

    def on_sample(sample: zenoh.Sample) -> None:
        put((tag, slot, sample.payload.to_bytes()))

    return zenoh.handlers.Callback(on_sample, indirect=False)


def stamped_callback(q: queue.SimpleQueue, tag: int) -> zenoh.handlers.Callback:
    """Like :func:`queue_callback`, with the arrival time (``time.monotonic()``) in the slot:
    ``(tag, arrived, payload bytes)``, so a message that waits in a backlog still counts from
    when it came (the agents' silence rule, specs/protocol.md 12.1)."""
    put, clock = q.put, time.monotonic

    def on_sample(sample: zenoh.Sample) -> None:
        put((tag, clock(), sample.payload.to_bytes()))

    return zenoh.handlers.Callback(on_sample, indirect=False)


def token_callback(q: queue.SimpleQueue, tag: int) -> zenoh.handlers.Callback:
    """A liveliness callback: ``(tag, 1 | 0, key)`` onto ``q`` as a token appears | goes."""
    put, PUT = q.put, zenoh.SampleKind.PUT

    def on_token(sample: zenoh.Sample) -> None:
        put((tag, 1 if sample.kind == PUT else 0, str(sample.key_expr)))

    return zenoh.handlers.Callback(on_token, indirect=False)


def reply_callback(q: queue.SimpleQueue, tag: int, done_tag: int) -> zenoh.handlers.Callback:
    """A query's reply handler: ``(tag, 0, b"O" + payload | b"E" + error text)`` onto ``q``
    for every reply, then ``(done_tag, 0, b"")`` when the query is over."""
    put = q.put

    def on_reply(reply: zenoh.Reply) -> None:
        put((tag, 0, _reply_bytes(reply)))

    def on_done() -> None:
        put((done_tag, 0, b""))

    return zenoh.handlers.Callback(on_reply, on_done, indirect=False)


def _reply_bytes(reply: zenoh.Reply) -> bytes:
    """b"O" + payload for an ok reply, b"E" + error text for an error reply."""
    if reply.ok is not None:
        return b"O" + reply.ok.payload.to_bytes()
    err = reply.err
    return b"E" + (err.payload.to_bytes() if err is not None else b"error")

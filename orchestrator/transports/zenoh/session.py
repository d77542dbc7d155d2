"""The orchestrator's Zenoh session: opened on a free loopback port unless told otherwise.

The config comes from :func:`bipform.agents.peer.session.make_zenoh_config`, the one config
builder of every bipform process; this module only picks the listen endpoint of the embedded
default (peer, ``tcp/127.0.0.1:<free port>``, multicast scouting off; a port taken since it
was found free is retried) and the endpoints the other processes are told to connect to.
"""

from __future__ import annotations

import os
import socket
from collections.abc import Sequence

import zenoh

from ....agents.peer.session import ConfigFiles, endpoint_host, make_zenoh_config
from ....errors import BipformError

__all__ = ["child_connect", "free_port", "is_loopback", "open_orchestrator_session"]

_ATTEMPTS = 3


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def is_loopback(endpoint: str) -> bool:
    """True when ``endpoint`` is on this host only (other hosts cannot reach it)."""
    host = endpoint_host(endpoint)
    return host in ("127.0.0.1", "localhost", "[::1]") or host.startswith("127.")


def open_orchestrator_session(
    *,
    mode: str | None,
    connect: Sequence[str],
    listen: Sequence[str] | None,
    config: ConfigFiles | None,
    multicast_scouting: bool | None,
) -> tuple[zenoh.Session, list[str]]:
    """The open session and its listen endpoints (as asked; empty when left to the file).

    A client does not listen; a peer without ``listen`` and ``config`` listens on a free
    loopback port. Raises BipformError naming the endpoints when Zenoh cannot open it."""
    auto = listen is None and config is None and mode != "client"
    for attempt in range(_ATTEMPTS):
        chosen = [f"tcp/127.0.0.1:{free_port()}"] if auto else listen
        conf = make_zenoh_config(
            mode=mode,
            connect=connect,
            listen=None if chosen is None else list(chosen),
            config_file=config,
            multicast_scouting=multicast_scouting,
        )
        try:
            return zenoh.open(conf), list(chosen or [])
        except Exception as exc:  # zenoh.ZError; a free port may have been taken since
            if not auto or attempt == _ATTEMPTS - 1:
                raise BipformError(
                    f"cannot open the orchestrator's zenoh session (listen {chosen}): {exc}"
                ) from exc
    raise AssertionError("unreachable")  # pragma: no cover


def child_connect(
    agent_connect: Sequence[str] | None, endpoints: Sequence[str], connect: Sequence[str]
) -> list[str]:
    """The endpoints agents and plant hosts connect to: ``agent_connect`` if given, else
    this session's listen endpoints (a wildcard address made loopback), else its connect
    endpoints."""
    if agent_connect is not None:
        return list(agent_connect)
    if endpoints:
        return [ep.replace("0.0.0.0", "127.0.0.1").replace("[::]", "[::1]") for ep in endpoints]
    return list(connect)


def config_args(
    endpoints: Sequence[str], mode: str | None, config: ConfigFiles | None
) -> list[str]:
    """The connection flags (:func:`bipform.agents.peer.cli_common.add_session_args`) of a
    process told to connect to ``endpoints``."""
    args: list[str] = []
    for ep in endpoints:
        args += ["--connect", ep]
    if mode is not None:
        args += ["--mode", mode]
    if config is not None:
        for f in [config] if isinstance(config, (str, os.PathLike)) else config:
            args += ["--config", str(f)]
    return args

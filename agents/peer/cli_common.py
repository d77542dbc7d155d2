"""What the bipform peers' command lines share (``bipform agent``, ``bipform plant-host``,
``bipform router``; ``bipform run`` takes the Zenoh config flags): the Zenoh config flags and
the serve loop of the long-lived peers. The connection flags are defined here only."""

from __future__ import annotations

import argparse
import signal
import sys
import traceback
from collections.abc import Sequence
from typing import Any, Protocol

from ...errors import BipformError

__all__ = [
    "add_session_args",
    "add_zenoh_config_args",
    "require_endpoint",
    "serve",
    "zenoh_config_from_args",
]


class _Server(Protocol):
    @property
    def name(self) -> str: ...

    def run(self) -> int: ...

    def request_stop(self, signum: int) -> None: ...


def add_session_args(
    p: argparse.ArgumentParser,
    *,
    connect_example: str = "tcp/127.0.0.1:7447",
    listen_help: str,
    connect_help: str | None = None,
    modes: Sequence[str] = ("peer", "client"),
    mode_help: str = "zenoh session mode (default: peer)",
) -> None:
    """The connection flags of every bipform process, defined here only: ``-m/--mode``
    (one of ``modes``; none when empty), ``-e/--connect``, ``-l/--listen`` and
    :func:`add_zenoh_config_args` (the flags follow zenoh-python's examples).
    :func:`zenoh_config_from_args` turns them into a Zenoh config."""
    if modes:
        p.add_argument("--mode", "-m", choices=tuple(modes), default=None, help=mode_help)
    p.add_argument(
        "--connect",
        "-e",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help=connect_help or f"endpoint to connect to, e.g. {connect_example} (repeatable)",
    )
    p.add_argument(
        "--listen", "-l", action="append", default=None, metavar="ENDPOINT", help=listen_help
    )
    add_zenoh_config_args(p)


def require_endpoint(args: argparse.Namespace) -> None:
    """ValueError (usage) unless the flags say how to find the others."""
    if not args.connect and args.config is None and not args.multicast:
        raise ValueError("--connect ENDPOINT is required (or -c CONFIG, or --multicast-scouting)")


def zenoh_config_from_args(args: argparse.Namespace) -> Any:
    """The Zenoh config of a peer (agent process, plant host) from its connection flags: a
    peer given no ``-l`` and no ``-c`` listens where
    :func:`~bipform.agents.peer.session.default_listen` says. Imports Zenoh (call it after
    the usage checks)."""
    from .session import default_listen, make_zenoh_config

    listen = args.listen
    if listen is None and args.config is None and (args.mode or "peer") == "peer":
        listen = default_listen(args.connect)
    return make_zenoh_config(
        mode=args.mode,
        connect=args.connect,
        listen=listen,
        config_file=args.config,
        multicast_scouting=args.multicast,
    )


def add_zenoh_config_args(p: argparse.ArgumentParser) -> None:
    """``-c/--config FILE`` (repeatable, layered) and the multicast scouting switches."""
    p.add_argument(
        "--config",
        "-c",
        action="append",
        default=None,
        metavar="FILE",
        help="Zenoh JSON5 config (TLS / mTLS, user-password, access control), passed to Zenoh "
        "unchanged; repeatable: later files layer what they change on top",
    )
    ms = p.add_mutually_exclusive_group()
    ms.add_argument(
        "--no-multicast-scouting",
        dest="multicast",
        action="store_false",
        default=None,
        help="disable multicast scouting (the default without -c)",
    )
    ms.add_argument("--multicast-scouting", dest="multicast", action="store_true", help="enable it")


def serve(server: _Server, *, debug: bool) -> int:
    """Run ``server`` until it ends; SIGINT / SIGTERM ask it to stop. A BipformError prints
    ``error: ...`` (exit 1); anything else is an internal error (traceback with ``--debug``)."""
    previous = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        previous[sig] = signal.signal(sig, lambda signum, frame: server.request_stop(signum))
    try:
        return server.run()
    except BipformError as exc:
        if debug:
            traceback.print_exc()
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except Exception as exc:  # a bug: say so, with the traceback under --debug
        if debug:
            traceback.print_exc()
        print(f"error: {server.name}: internal error: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)

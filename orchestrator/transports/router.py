"""``bipform router``: a Zenoh router for sites where peers cannot reach each other directly.

    bipform router [-l ENDPOINT ...] [-e ENDPOINT ...] [-c CONFIG ...]

A zenoh-python session in ``router`` mode (no ``zenohd`` binary is needed): the
orchestrator, the agents and the plant hosts connect to it as clients (``--mode client -e
ENDPOINT``) and it routes every message between them. TLS / mutual TLS, user-password
authentication and access control come from Zenoh JSON5 config files, passed to Zenoh
unchanged (several ``-c`` are layered in order, e.g. ``specs/zenoh/router_mtls.json5`` then
``specs/zenoh/acl_agents.json5``); ``-l`` / ``-e`` override the files' endpoints.

Without ``-l`` and ``-c`` the router listens on Zenoh's router default ``tcp/[::]:7447``.
Multicast scouting is off unless ``--multicast-scouting`` (or a config file) turns it on.
Once the session is open the router prints one line on stdout::

    bipform router: ready, zid <zid>, listening on <endpoints>

and then serves until SIGINT / SIGTERM (exit 0). Exit status 1: the session could not be
opened (e.g. the port is taken, a certificate is missing); 2: usage.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import traceback
from collections.abc import Callable, Sequence
from typing import Any

from ...agents.peer.cli_common import add_session_args
from ...agents.peer.keys import ANY_RUN, EVERY_RUN
from ...errors import BipformError

__all__ = ["Router", "acl_agents", "router_main", "build_parser"]


_ALL_MESSAGES = [
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "reply",
    "declare_queryable",
    "liveliness_token",
    "liveliness_query",
    "declare_liveliness_subscriber",
]


def acl_agents(agents: Sequence[int]) -> dict[str, Any]:
    """Zenoh ``access_control`` for a router: each agent may publish only on its own keys.

    Subjects are certificate common names (mutual TLS) and, as separate subjects, user names
    (user-password authentication): ``orchestrator`` (everything under ``bipform/**``),
    ``plant-host`` (the plant-hosting keys), ``agent-<i>`` for each ``i`` in ``agents``. What
    reaches the router from a subject (ingress) is filtered; what the router sends to it
    (egress) is allowed. Anything else (unknown subjects, other keys) is denied.
    ``specs/zenoh/acl_agents.json5`` is this for agents 1..6 (the paper's example).
    """

    def rule(rid: str, messages: list[str], keys: list[str], flows: list[str]) -> dict[str, Any]:
        return {
            "id": rid,
            "permission": "allow",
            "flows": flows,
            "messages": messages,
            "key_exprs": keys,
        }

    ing = ["ingress"]
    k = ANY_RUN  # key expressions of every run: agents/peer/keys.py
    rules = [
        rule("orchestrator", _ALL_MESSAGES, [EVERY_RUN], ["ingress", "egress"]),
        rule("to-every-subject", _ALL_MESSAGES, [EVERY_RUN], ["egress"]),
        rule(
            "agent-subscriptions",
            ["declare_subscriber"],
            [k.all_eta, k.control],
            ing,
        ),
        rule(
            "watch-orchestrator",
            ["declare_liveliness_subscriber", "liveliness_query"],
            [k.alive_orchestrator],
            ing,
        ),
        rule("plant-host-put", ["put"], [k.all_fmu_replies], ing),
        rule(
            "plant-host-subscriptions",
            ["declare_subscriber"],
            [k.all_fmu_calls, k.control],
            ing,
        ),
        rule("plant-host-join", ["query"], [k.plant_config], ing),
        rule("plant-host-token", ["liveliness_token"], [k.all_alive_fmus], ing),
    ]
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []

    def subject(sid: str, name: str) -> list[str]:
        subjects.append({"id": sid, "cert_common_names": [name]})
        subjects.append({"id": f"{sid}-user", "usernames": [name]})
        return [sid, f"{sid}-user"]

    orchestrator = subject("orchestrator", "orchestrator")
    policies.append({"rules": ["orchestrator"], "subjects": orchestrator})
    policies.append(
        {
            "rules": [
                "to-every-subject",
                "watch-orchestrator",
                "plant-host-put",
                "plant-host-subscriptions",
                "plant-host-join",
                "plant-host-token",
            ],
            "subjects": subject("plant-host", "plant-host"),
        }
    )
    for i in agents:
        i = int(i)
        rules.append(
            rule(
                f"agent-{i}-own",
                ["put"],
                [k.eta(i), k.u(i)],
                ing,
            )
        )
        rules.append(rule(f"agent-{i}-join", ["query"], [k.config(i)], ing))
        rules.append(rule(f"agent-{i}-token", ["liveliness_token"], [k.alive_agent(i)], ing))
        rules.append(rule(f"agent-{i}-meas", ["declare_subscriber"], [k.meas(i)], ing))
        policies.append(
            {
                "rules": [
                    "to-every-subject",
                    "agent-subscriptions",
                    "watch-orchestrator",
                    f"agent-{i}-own",
                    f"agent-{i}-join",
                    f"agent-{i}-token",
                    f"agent-{i}-meas",
                ],
                "subjects": subject(f"agent-{i}", f"agent-{i}"),
            }
        )
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


class Router:
    """A running Zenoh router session (context manager).

    Parameters (keyword only) as :func:`bipform.agents.peer.session.make_zenoh_config`; the mode is
    always ``router``.
    """

    def __init__(
        self,
        *,
        listen: Sequence[str] | None = None,
        connect: Sequence[str] = (),
        config_file: Any = None,
        multicast_scouting: bool | None = None,
    ) -> None:
        import zenoh

        from ...agents.peer.session import make_zenoh_config

        conf = make_zenoh_config(
            mode="router",
            connect=connect,
            listen=listen,
            config_file=config_file,
            multicast_scouting=multicast_scouting,
        )
        if listen is None:
            try:
                raw = conf.get_json("listen/endpoints")
            except Exception:  # noqa: BLE001 - only used for the ready line
                raw = "null"
            self.endpoints = _endpoints_text(raw)
        else:
            self.endpoints = list(listen)
        try:
            self.session: zenoh.Session | None = zenoh.open(conf)
        except Exception as exc:  # zenoh.ZError
            raise BipformError(
                f"cannot open the router session (listen {', '.join(self.endpoints) or '-'}): {exc}"
            ) from exc
        self.zid = str(self.session.info.zid())  # type: ignore[union-attr]

    def close(self) -> None:
        s, self.session = self.session, None
        if s is not None:
            s.close()

    def __enter__(self) -> Router:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _endpoints_text(raw: str) -> list[str]:
    import json

    try:
        val = json.loads(raw)
    except ValueError:
        return []
    if isinstance(val, dict):
        val = val.get("router", [])
    return [str(v) for v in val] if isinstance(val, list) else []


def serve(router: Router, stop: threading.Event, log: Callable[[str], None]) -> int:
    """Print the ready line, serve until ``stop`` is set; exit status 0."""
    log(
        f"bipform router: ready, zid {router.zid}, listening on "
        + (", ".join(router.endpoints) or "(config file's endpoints)")
    )
    while not stop.wait(0.5):
        pass
    log("bipform router: stopped")
    return 0


def build_parser(prog: str = "bipform router") -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=prog,
        description="Run a Zenoh router (zenoh-python, router mode) for bipform runs whose "
        "peers cannot reach each other: the orchestrator, agents and plant hosts connect to "
        "it with --mode client -e ENDPOINT.",
    )
    add_session_args(
        p,
        modes=(),  # always a router
        connect_help="another router to connect to (repeatable)",
        listen_help="endpoint to listen on, e.g. tcp/0.0.0.0:7447 or tls/0.0.0.0:7447 "
        "(repeatable; default: the config file's, else tcp/[::]:7447)",
    )
    p.add_argument("--quiet", "-q", action="store_true", help="no ready / stopped lines")
    p.add_argument("--debug", action="store_true", help="show tracebacks")
    return p


def router_main(argv: Sequence[str] | None = None, *, prog: str = "bipform router") -> int:
    """Parse ``argv``, run the router until SIGINT / SIGTERM; return the exit status."""
    try:
        args = build_parser(prog).parse_args(argv)
    except SystemExit as exc:  # usage error (2) or --help (0)
        return int(exc.code or 0)
    stop = threading.Event()

    def log(line: str) -> None:
        if not args.quiet:
            print(line, flush=True)

    try:
        router = Router(
            listen=args.listen,
            connect=args.connect,
            config_file=args.config,
            multicast_scouting=args.multicast,
        )
    except BipformError as exc:
        if args.debug:
            traceback.print_exc()
        print(f"error: {exc}", file=sys.stderr)
        return 1
    previous = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        previous[sig] = signal.signal(sig, lambda signum, frame: stop.set())
    try:
        return serve(router, stop, log)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        router.close()


if __name__ == "__main__":
    sys.exit(router_main(prog="python -m bipform.orchestrator.transports.router"))

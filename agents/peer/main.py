"""``bipform agent``: host one or more controller peers of a run in this process.

    bipform agent --run RUN --agent 3            [-e tcp/HOST:PORT] [-l tcp/HOST:PORT]
    bipform agent --run RUN --agent 1,2,5-8      [-c zenoh.json5 ...] [--mode peer|client]
                                                 [--host-name NAME]
                                                 [--inject delay=MS,jitter=MS,...]
    python -m bipform.agents.peer.main ...       (the same)

The agent needs only the run id, an endpoint and its process's key: it fetches its
configuration (and the keys of its links, sealed) from the orchestrator. The key is the key
file ``bipform run`` prints next to the command (``--key-file F``; JSON, protocol 2: the
process's own secret, never the run's), or its text read whole from an inherited file
descriptor (``--key-fd N``, how ``bipform run`` hands it to the agents it spawns), or from
the environment variable ``BIPFORM_SECRET``. Connection flags follow zenoh-python's examples;
without ``-c`` the session is a peer with multicast scouting off, listening on an ephemeral
port on loopback when every ``--connect`` endpoint is loopback (all interfaces otherwise).

``--inject SPEC`` (default ``$BIPFORM_INJECT``) is fault injection for tests and robustness
demonstrations: this process's outgoing messages are delayed, reordered and duplicated
(:class:`~bipform.agents.peer.faults.InjectSpec`); off by default.

Exit status: 0 the run ended normally, 1 runtime error (``error: ...`` on stderr), 2 usage,
128 + signal when stopped by SIGINT / SIGTERM.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence
from pathlib import Path

from ...argtypes import positive_float
from ...errors import BipformError
from .cli_common import add_session_args, require_endpoint, serve, zenoh_config_from_args
from .faults import INJECT_ENV
from .keyring import ProcessKey
from .keys import validate_run_id

__all__ = ["agent_main", "build_parser", "parse_agent_ids", "load_process_key", "SECRET_ENV"]

SECRET_ENV = "BIPFORM_SECRET"
#: ``--step-path`` when not given (ZenohTransport sets it for the agents it spawns)
STEP_PATH_ENV = "BIPFORM_STEP_PATH"


def parse_agent_ids(text: str) -> list[int]:
    """``"1,2,5-8"`` -> ``[1, 2, 5, 6, 7, 8]`` (ids >= 1, no repeats)."""
    out: list[int] = []
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        lo, sep, hi = part.partition("-")
        if not lo.isdigit() or (sep and not hi.isdigit()):
            raise ValueError(f"--agent: expected ids like 1,2,5-8, got {text!r}")
        a, b = int(lo), int(hi) if sep else int(lo)
        if b < a:
            raise ValueError(f"--agent: empty range {part!r}")
        out.extend(range(a, b + 1))
    if not out or min(out) < 1 or len(set(out)) != len(out):
        raise ValueError(f"--agent: expected distinct ids >= 1, got {text!r}")
    return out


def build_parser(prog: str = "bipform agent") -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=prog,
        description="Host controller peers of a bipform run (configuration comes from the "
        "orchestrator).",
    )
    p.add_argument("--run", required=True, help="run id to join")
    p.add_argument(
        "--agent",
        "-a",
        required=True,
        metavar="I[,J,...]",
        help="agent id(s) hosted by this process, e.g. 3 or 1,2,5-8",
    )
    add_session_args(
        p,
        connect_example="tcp/127.0.0.1:7447",
        listen_help="endpoint to listen on (repeatable; peer default: tcp/127.0.0.1:0 when every "
        "--connect is loopback, else tcp/0.0.0.0:0)",
    )
    p.add_argument(
        "--key-file",
        default=None,
        metavar="F",
        help="this process's key file (written by bipform run; holds no run secret)",
    )
    p.add_argument(
        "--key-fd",
        type=int,
        default=None,
        metavar="N",
        help="read the key from the inherited file descriptor N (how bipform run passes it)",
    )
    p.add_argument(
        "--join-timeout",
        type=positive_float,
        default=60.0,
        metavar="S",
        help="seconds to wait for the orchestrator and the configuration (default 60)",
    )
    p.add_argument(
        "--host-name",
        default=None,
        metavar="NAME",
        help="how the orchestrator names this host in its messages (default: the host name)",
    )
    p.add_argument(
        "--inject",
        default=None,
        metavar="SPEC",
        help="fault injection on this process's outgoing messages: delay=MS[,jitter=MS]"
        "[,reorder=P][,duplicate=P][,seed=S][,stop=K[,resume=MS]] or off "
        f"(default: ${INJECT_ENV}, else off)",
    )
    p.add_argument(
        "--step-path",
        choices=("direct", "worker"),
        default=None,
        help="where MEAS / ETA are handled once the run started: in the Zenoh callback "
        f"(direct, the default) or on the worker thread (default: ${STEP_PATH_ENV}, else direct)",
    )
    p.add_argument("--quiet", "-q", action="store_true", help="no progress lines")
    p.add_argument("--debug", action="store_true", help="show tracebacks")
    return p


def load_process_key(
    key_file: str | os.PathLike[str] | None, key_fd: int | None = None
) -> ProcessKey:
    """This process's key (protocol v2): from ``key_file``, else read whole from the inherited
    file descriptor ``key_fd`` (how ``bipform run`` hands it to the processes it spawns), else
    from ``$BIPFORM_SECRET`` (the key file's text).

    Raises ValueError (usage: no key, not a key file) or BipformError (unreadable or binary
    file, or a file that group or others may read: refused, as ssh refuses such a private
    key)."""
    if key_file is not None:
        path = Path(key_file)
        try:
            st = path.stat()
            raw = path.read_bytes()
        except OSError as exc:
            raise BipformError(f"--key-file {path}: cannot read: {exc.strerror or exc}") from None
        if os.name == "posix" and st.st_mode & 0o077:
            raise BipformError(
                f"--key-file {path}: permissions {st.st_mode & 0o777:04o} are too open: the "
                f"process key must be readable by its owner only (chmod 600 {path}); refused, "
                "as ssh refuses such a key"
            )
        try:
            text = raw.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise BipformError(
                f"--key-file {path}: not a key file: expected the JSON key file bipform run "
                f"writes, found binary data (byte {exc.start} is 0x{raw[exc.start]:02x})"
            ) from None
        return ProcessKey.from_text(text, source=f"--key-file {path}")
    if key_fd is not None:
        try:
            with os.fdopen(key_fd, "rb", closefd=True) as f:
                text = f.read(1 << 16).decode("utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            raise BipformError(f"--key-fd {key_fd}: {exc}") from exc
        return ProcessKey.from_text(text, source=f"--key-fd {key_fd}")
    env = os.environ.get(SECRET_ENV)
    if env is None:
        raise ValueError("no key: pass --key-file F (the key file bipform run wrote)")
    return ProcessKey.from_text(env, source=SECRET_ENV)


def _key(args: argparse.Namespace) -> ProcessKey:
    return load_process_key(args.key_file, args.key_fd)


def _parse_inject(text: str | None, source: str):
    """The InjectSpec of ``text`` (None: off); ValueError on a bad spec."""
    if text is None or text.strip().lower() in ("", "off", "none"):
        return None
    from .faults import InjectSpec

    return InjectSpec.parse(text, source=source)


def agent_main(argv: Sequence[str] | None = None, *, prog: str = "bipform agent") -> int:
    """Parse ``argv`` and run the hosted peers until the run ends; return the exit status."""
    parser = build_parser(prog)
    args = parser.parse_args(argv)  # exits 2 on usage errors
    try:
        validate_run_id(args.run)
        ids = parse_agent_ids(args.agent)
        if args.join_timeout <= 0:
            raise ValueError("--join-timeout: expected a positive number of seconds")
        require_endpoint(args)
        key = _key(args)
        key.check_run(args.run, source="key")
        if key.role != "agents" or not set(ids) <= key.ids:
            raise ValueError(
                f"key: the key of process {key.process!r} cannot host agents "
                f"{','.join(map(str, ids))}"
            )
        inject_text = args.inject if args.inject is not None else os.environ.get(INJECT_ENV)
        source = "--inject" if args.inject is not None else INJECT_ENV
        inject = _parse_inject(inject_text, source)
        step_path = args.step_path or os.environ.get(STEP_PATH_ENV) or "direct"
        if step_path not in ("direct", "worker"):
            raise ValueError(f"{STEP_PATH_ENV}: expected direct or worker, got {step_path!r}")
    except ValueError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    except BipformError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1

    # imported here so that usage errors stay fast and zenoh-free
    from .runtime import PeerProcess

    try:
        conf = zenoh_config_from_args(args)
        log = (lambda msg: None) if args.quiet else None
        proc = PeerProcess(
            args.run,
            ids,
            key,
            config=conf,
            join_timeout=args.join_timeout,
            log=log,
            host_name=args.host_name,
            inject=inject,
            step_path=step_path,
        )
    except BipformError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1

    return serve(proc, debug=args.debug)


if __name__ == "__main__":
    code = agent_main(prog="python -m bipform.agents.peer.main")
    # the session is closed and every output flushed: skip the interpreter's teardown, where
    # zenoh's runtime can take seconds (measured up to 2 s), longer than an orchestrator's
    # grace after stop
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)

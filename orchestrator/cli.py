"""The ``bipform`` command line: one console script, one subcommand per job.

Each subcommand parses its arguments and calls one library function. Errors print
``error: ...`` on stderr (a traceback only with ``--debug``); exit status 0 = success,
1 = the job failed (run error, certificate or verification failure), 2 = usage error.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ..agents.peer.cli_common import add_session_args
from ..argtypes import nonnegative_float, nonnegative_int, positive_float, positive_int
from ..errors import BipformError, UsageError

__all__ = ["main"]

DESCRIPTION = """\
bipform: distributed bipartite output formation control as a real co-simulation.
Follower plants and the leader are FMUs, every controller is a Zenoh peer on the signed
graph's keyed links, and a lock-step orchestrator records every signal to MCAP.

typical session:
  bipform design specs/paper_example.toml          gains + stability certificate
  bipform run specs/paper_example.toml             co-simulate (FMUs + Zenoh peers) -> runs/*.mcap
  bipform verify runs/paper_example.mcap           prove from the log what the paper promises
  bipform plot runs/paper_example.mcap --out figs  figures like the paper's Figs 4-7
  bipform foxglove-layout runs/paper_example.mcap -o layout.json   open the log in Foxglove
  bipform run specs/paper_example.toml --live      watch it live in Foxglove (ws://127.0.0.1:8765)
  bipform recover runs/x.mcap --out fixed.mcap     a killed run's log, readable by every tool

across hosts (README.md, "Across hosts"):
  bipform router -l tcp/0.0.0.0:7447               a Zenoh router, if peers cannot meet
  bipform agent --run RUN --agent 1,2 -e ENDPOINT  controllers on another machine
  bipform plant-host --run RUN --participant NAME --fmu F.fmu -e ENDPOINT   an FMU there
"""


#: exit status by error type, first match wins (bipform/errors.py has the tree); anything
#: else is an internal error: exit 1 with its type named, a traceback with --debug
EXIT_CODES: tuple[tuple[type[BaseException], int], ...] = (
    (UsageError, 2),
    (BipformError, 1),
    (OSError, 1),
)


def exit_code(exc: BaseException) -> int | None:
    """The exit status of ``exc`` by its type (None: not an error bipform raises on purpose)."""
    for kind, code in EXIT_CODES:
        if isinstance(exc, kind):
            return code
    return None


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="bipform",
        description=DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--debug", action="store_true", help="show tracebacks on errors")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")

    d = sub.add_parser(
        "design",
        help="design the gains and print the stability certificate",
        description="Check Assumptions 2-5, solve the regulator equations (15), design K1, F, "
        "Gamma by the spec's settings and print every spectral radius of the certificate. "
        "Exit 1 when the certificate fails.",
    )
    d.add_argument("spec", help="scenario file (specs/*.toml)")
    d.add_argument(
        "--law",
        "--controller",
        dest="law",
        choices=["state", "output"],
        help="law (16) state feedback or (50) output feedback (default: the spec's run.law)",
    )
    d.add_argument("--json", action="store_true", help="print the design and certificate as JSON")

    s = sub.add_parser(
        "simulate",
        help="run the numpy reference simulation (no FMUs, no network)",
        description="Run the centralised closed loop (27)/(62) in numpy and print the "
        "formation error.",
    )
    s.add_argument("spec")
    s.add_argument("--law", "--controller", dest="law", choices=["state", "output"])
    s.add_argument("--steps", type=positive_int)
    s.add_argument("--force", action="store_true", help="simulate even if the certificate fails")

    sc = sub.add_parser("scenario", help="scenario tools (generate)")
    scs = sc.add_subparsers(dest="scenario_command", metavar="ACTION")
    g = scs.add_parser(
        "generate",
        help="write a random structurally balanced scenario",
        description="Generate a structurally balanced signed digraph with cycles, heterogeneous "
        "plants and offsets; the generated scenario passes its certificate.",
    )
    g.add_argument("--agents", "-N", type=positive_int, required=True, help="number of followers")
    g.add_argument("--seed", type=nonnegative_int, default=0)
    g.add_argument(
        "--extra-links", type=nonnegative_float, default=1.0, help="extra links per agent (cycles)"
    )
    g.add_argument(
        "--feedthrough", type=nonnegative_int, default=0, help="agents with D != 0 plants"
    )
    g.add_argument("--leader", choices=["ramp", "circle"], default="ramp")
    g.add_argument("--law", choices=["state", "output"], default="state")
    g.add_argument(
        "--steps",
        type=positive_int,
        default=None,
        help="run length (default: chosen from the certificate, so the formation converges "
        "within the run; the scenario's description says how)",
    )
    g.add_argument("--out", "-o", help="file to write (default: stdout)")

    f = sub.add_parser("fmus", help="FMU tools (build)")
    fs = f.add_subparsers(dest="fmus_command", metavar="ACTION")
    b = fs.add_parser(
        "build",
        help="build leader.fmu and one FMU per follower",
        description="Compile the generic LTI plant FMU for every follower and the leader with the "
        "scenario's matrices (machine's C compiler; identical plants are reused from a cache).",
    )
    b.add_argument("spec")
    b.add_argument("--out", "-o", required=True, help="output folder")
    b.add_argument("--fmi", type=int, choices=[2, 3], default=2, help="FMI version (default 2)")
    fs.add_parser(
        "inspect",
        help="what bipform sees in an FMU, and whether it can be a follower",
        add_help=False,
    )

    r = sub.add_parser(
        "run",
        help="co-simulate a scenario in lock step and record it to MCAP",
        description="Build the FMUs if needed, start the controllers, advance every FMU in "
        "lock-step discrete time and log every signal to an MCAP file (opens in Foxglove). "
        "Refuses to start when the certificate fails, unless --force.",
    )
    r.add_argument("spec")
    r.add_argument(
        "--out",
        "-o",
        help="MCAP log to write (default runs/<scenario>.mcap); written as OUT.<pid>.partial "
        "and renamed when the run ends",
    )
    r.add_argument(
        "--overwrite", action="store_true", help="replace the log if the file exists already"
    )
    r.add_argument(
        "--scene-every",
        type=positive_int,
        default=1,
        metavar="N",
        help="write the Foxglove scene (/formation/scene) every N-th step and at the last "
        "step (default 1: every step); the signals, errors, events and status stay per step",
    )
    r.add_argument(
        "--key-file",
        help="where the run's key file goes (the run secret, hex, mode 0600; default: the log's "
        "path with .key): bipform verify --key FILE checks the log's seals with it",
    )
    r.add_argument(
        "--steps", type=positive_int, help="number of steps (default: the spec's run.steps)"
    )
    r.add_argument(
        "--controller",
        "--law",
        dest="law",
        choices=["state", "output"],
        help="law (16) or law (50) (default: the spec's run.law)",
    )
    r.add_argument(
        "--transport",
        choices=["zenoh", "local"],
        default="zenoh",
        help="zenoh: every controller a separate Zenoh peer (default); "
        "local: all controllers in this process",
    )
    r.add_argument(
        "--agents",
        choices=["spawn", "external"],
        default="spawn",
        help="spawn the agent processes here, or print the commands and wait for them",
    )
    r.add_argument(
        "--agents-per-process",
        type=positive_int,
        default=1,
        metavar="K",
        help="controller peers hosted per agent process (default 1)",
    )
    add_session_args(
        r,
        connect_help="Zenoh endpoint to connect to (repeatable), e.g. a router's",
        listen_help="Zenoh endpoint to listen on (default tcp/127.0.0.1:<free port>)",
        mode_help="Zenoh session mode (default peer; client: through a router)",
    )
    r.add_argument(
        "--agent-connect",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help="endpoint(s) agents and plant hosts are told to connect to (default: the "
        "listen endpoints, else the connect endpoints); needed with -l tcp/0.0.0.0:PORT",
    )
    r.add_argument(
        "--agent-mode",
        choices=["peer", "client"],
        default=None,
        help="session mode of agents and plant hosts (default: peer; client with --mode client)",
    )
    r.add_argument(
        "--agent-config",
        action="append",
        default=None,
        metavar="FILE",
        help="Zenoh config file(s) passed as -c to agents and plant hosts (repeatable)",
    )
    r.add_argument(
        "--plant-host",
        action="append",
        default=[],
        metavar="NAME",
        help="participant (follower name or leader) whose FMU a plant host serves "
        "(bipform plant-host; repeatable; in addition to the scenario's [[hosts]])",
    )
    r.add_argument(
        "--one-host",
        action="store_true",
        help="ignore the scenario's [[hosts]]: every participant runs here",
    )
    r.add_argument(
        "--join-timeout",
        type=positive_float,
        default=None,
        metavar="S",
        help="seconds for agents and plant hosts to join (default 60; 300 with other hosts)",
    )
    r.add_argument(
        "--timeout",
        type=positive_float,
        default=10.0,
        help="lock-step barrier timeout, seconds: the orchestrator's wait for every u_i(k) "
        "(always aborts; agent link timeouts, graph.link_timeout, must be shorter)",
    )
    r.add_argument(
        "--inject",
        default=None,
        metavar="SPEC",
        help="fault injection: delay=MS[,jitter=MS][,reorder=P][,duplicate=P][,seed=S] on the "
        "orchestrator's outgoing messages and, unless --agent-inject, the agents' "
        "(default: $BIPFORM_INJECT, else off)",
    )
    r.add_argument(
        "--agent-inject",
        action="append",
        default=None,
        metavar="[IDS:]SPEC",
        help="fault injection of the agent processes instead of --inject's (as --inject, plus "
        "stop=K[,resume=MS]; off: none); with IDS (e.g. 2 or 1,3-5:) only the processes "
        "hosting those agents; repeatable",
    )
    r.add_argument("--fmi", type=int, choices=[2, 3], default=2, help="FMI version of built FMUs")
    r.add_argument("--fmu-dir", help="where to build the FMUs (default: a cache folder)")
    r.add_argument("--run-id", help="run id (default: generated)")
    r.add_argument("--force", action="store_true", help="run even if the certificate fails")
    r.add_argument("--no-progress", action="store_true", help="no progress bar")
    r.add_argument(
        "--live",
        nargs="?",
        const="127.0.0.1:8765",
        default=None,
        metavar="HOST:PORT",
        help="serve the scene, errors, events and status over the Foxglove WebSocket protocol "
        "while the run steps (default 127.0.0.1:8765), then the final state until Ctrl-C",
    )
    r.add_argument(
        "--live-rate",
        type=float,
        default=30.0,
        metavar="HZ",
        help="steps sent to the live view per second at most (0: every step; default 30)",
    )
    r.add_argument(
        "--live-wait",
        type=float,
        default=0.0,
        metavar="S",
        help="wait up to S seconds before step 0 for a live client subscribed to every channel",
    )

    a = sub.add_parser(
        "agent",
        help="start controller peer(s) of a run (for agents on other machines)",
        add_help=False,
    )
    a.add_argument("rest", nargs=argparse.REMAINDER)
    ro = sub.add_parser(
        "router", help="run a Zenoh router (for sites where peers cannot meet)", add_help=False
    )
    ro.add_argument("rest", nargs=argparse.REMAINDER)
    ph = sub.add_parser(
        "plant-host",
        help="serve FMUs of a run to an orchestrator on another machine",
        add_help=False,
    )
    ph.add_argument("rest", nargs=argparse.REMAINDER)

    sp = sub.add_parser("ssp", help="SSP tools (export the plants, check an .ssp)")
    sps = sp.add_subparsers(dest="ssp_command", metavar="ACTION")
    sps.add_parser(
        "export", help="write the scenario's plants as an SSP 1.0 archive", add_help=False
    )
    sps.add_parser("check", help="read and validate an .ssp, list what it holds", add_help=False)
    v = sub.add_parser("verify", help="verify a recorded MCAP log", add_help=False)
    v.add_argument("rest", nargs=argparse.REMAINDER)
    rc = sub.add_parser(
        "recover",
        help="rewrite the readable part of a truncated log as a complete one",
        add_help=False,
    )
    rc.add_argument("rest", nargs=argparse.REMAINDER)
    pl = sub.add_parser("plot", help="plot a recorded MCAP log (paper's Figs 4-7)", add_help=False)
    pl.add_argument("rest", nargs=argparse.REMAINDER)
    for name, text in (
        (
            "foxglove-layout",
            "write a Foxglove layout for a log (scene, error plots, status, events)",
        ),
        ("scene-png", "draw a log's formation scene (the /formation/scene data) to a PNG"),
    ):
        sub.add_parser(name, help=text, add_help=False).add_argument(
            "rest", nargs=argparse.REMAINDER
        )

    dm = sub.add_parser(
        "demo",
        help="the main job: the paper's example end to end (both laws), verified and plotted",
        description="Design, co-simulate over Zenoh with FMUs (law 16 and law 50), verify the logs "
        "and plot them. Writes runs/paper_example*.mcap and runs/figs/.",
    )
    dm.add_argument("--out-dir", default="runs")
    dm.add_argument("--transport", choices=["zenoh", "local"], default="zenoh")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = _parser()
    # delegated subcommands keep their own parsers (and --help)
    for name, target in (
        ("agent", "bipform.agents.peer.main:agent_main"),
        ("router", "bipform.orchestrator.transports.router:router_main"),
        ("plant-host", "bipform.orchestrator.plants.host:plant_host_main"),
        ("verify", "bipform.orchestrator.log.verify:verify_main"),
        ("recover", "bipform.orchestrator.log.recover:recover_main"),
        ("plot", "bipform.orchestrator.log.plot:plot_main"),
        ("foxglove-layout", "bipform.orchestrator.log.layout:layout_main"),
        ("scene-png", "bipform.orchestrator.log.sceneplot:scene_png_main"),
        ("fmus inspect", "bipform.orchestrator.plants.thirdparty:inspect_main"),
        ("ssp export", "bipform.orchestrator.ssp.writer:export_main"),
        ("ssp check", "bipform.orchestrator.ssp.parser:check_main"),
    ):
        words = name.split()
        debug = argv[:1] == ["--debug"]
        args0 = argv[1:] if debug else argv
        if args0[: len(words)] == words:
            mod, fn = target.split(":")
            import importlib

            rest = args0[len(words) :]
            if debug and "--debug" not in rest:
                rest = [*rest, "--debug"]  # every delegated parser takes --debug
            try:
                return int(getattr(importlib.import_module(mod), fn)(rest))
            except BrokenPipeError:  # output piped into head & co.
                return 0
            except SystemExit as exc:  # a delegated parser's usage error: exit 2
                return exc.code if isinstance(exc.code, int) else 2
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:
        return int(exc.code or 0)
    if not args.command:
        parser.print_help()
        return 2
    try:
        return int(_dispatch(args))
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 1
    except Exception as exc:
        code = exit_code(exc)
        if args.debug and code != 2:
            raise
        if code is not None:
            print(f"error: {exc}", file=sys.stderr)
            return code
        print(
            f"error: unexpected {type(exc).__name__}: {exc} (run with --debug for a traceback)",
            file=sys.stderr,
        )
        return 1


def shipped_specs() -> Path:
    """The example scenarios shipped with the package (``specs/`` of the source tree)."""
    from importlib.resources import files

    return Path(str(files("bipform.specs")))


def resolve_spec(spec: str) -> str:
    """``spec`` itself if it exists; else, for ``specs/NAME.toml``, ``NAME.toml`` or ``NAME``,
    the scenario of that name shipped with the package (so README's examples work from an
    installed package in any folder). Said on stderr when the shipped file is used."""
    p = Path(spec)
    if p.exists() or p.parent not in (Path("."), Path("specs")):
        return spec
    name = p.name if p.suffix == ".toml" else f"{p.name}.toml"
    shipped = shipped_specs() / name
    if not shipped.is_file():
        return spec
    print(f"{spec}: not here; using the scenario shipped with bipform: {shipped}", file=sys.stderr)
    return str(shipped)


def _dispatch(args: argparse.Namespace) -> int:
    if isinstance(getattr(args, "spec", None), str):
        args.spec = resolve_spec(args.spec)
    if args.command == "design":
        return _design(args)
    if args.command == "simulate":
        return _simulate(args)
    if args.command == "scenario":
        if args.scenario_command != "generate":
            raise UsageError("bipform scenario: expected the action 'generate'")
        return _generate(args)
    if args.command == "fmus":
        if args.fmus_command == "build":
            return _fmus_build(args)
        raise UsageError("bipform fmus: expected the action 'build' or 'inspect'")
    if args.command == "ssp":
        raise UsageError("bipform ssp: expected the action 'export' or 'check'")
    if args.command == "run":
        return _run(args)
    if args.command == "demo":
        return _demo(args)
    raise UsageError(f"unknown command {args.command!r}")


def load_resolved(spec: str, *, quiet: bool = False):
    """Load a spec; identify the linear models of third-party follower FMUs if needed."""
    from .spec import load_scenario

    sc = load_scenario(spec)
    if any(f.fmu is not None for f in sc.followers):
        from .plants.thirdparty import resolve_scenario

        sc = resolve_scenario(sc)
        if not quiet:
            for f in sc.followers:
                if f.fit and f.fmu is not None:
                    print(
                        f"{f.name}: {f.fmu.label} model {f.fmu.model}, order {f.n}, "
                        f"fit error {f.fit.get('fit_error', float('nan')):.3g}",
                        file=sys.stderr,
                    )
    return sc


def _design(args: argparse.Namespace) -> int:
    from ..agents.control.design import design

    sc = load_resolved(args.spec)
    d = design(sc, args.law)
    if args.json:
        print(json.dumps(d.to_json(), indent=2))
    else:
        print(f"scenario {sc.name} ({args.spec}): {sc.N} followers, p = {sc.p}, h = {sc.h}")
        print(d.report())
    return 0 if d.ok else 1


def _simulate(args: argparse.Namespace) -> int:
    import numpy as np

    from ..agents.control.design import design
    from ..agents.control.refsim import simulate

    sc = load_resolved(args.spec)
    d = design(sc, args.law)
    if not d.ok and not args.force:
        print(
            "error: certificate fails: "
            + "; ".join(c.label() for c in d.failures)
            + " (use --force)",
            file=sys.stderr,
        )
        return 1
    tr = simulate(sc, d, args.steps)
    me = tr.max_error()
    obs = np.max(np.abs(tr.eta - d.graph.d[None, :, None] * tr.r[:, None, :]), axis=(1, 2))
    print(
        f"reference simulation of {sc.name}: law ({'16' if d.law == 'state' else '50'}), "
        f"{tr.steps} steps"
    )
    for k in sorted({0, 10, 25, 50, 100, tr.steps - 1} & set(range(tr.steps))):
        print(f"  k = {k:4d}: max_i |e_i| = {me[k]:.3e}   max_i |eta_i - d_i r| = {obs[k]:.3e}")
    below = np.flatnonzero(me < 1e-9)
    if below.size:
        print(f"  max_i |e_i(k)| < 1e-9 from k = {below[0]}")
    ok = bool(np.isfinite(me[-1]) and me[-1] < 1e-6)
    print("formation: " + ("converged" if ok else "NOT converged"))
    return 0 if ok else 1


def _generate(args: argparse.Namespace) -> int:
    from ..agents.control.generate import generate_scenario
    from .spec import scenario_to_toml

    sc = generate_scenario(
        args.agents,
        args.seed,
        extra_links=args.extra_links,
        feedthrough=args.feedthrough,
        leader=args.leader,
        law=args.law,
        steps=args.steps,
    )
    comment = "".join(f"# {line}\n" for line in sc.description.splitlines() or [""])
    text = comment + scenario_to_toml(sc)
    if args.out:
        Path(args.out).write_text(text, encoding="utf-8")
        print(
            f"wrote {args.out}: {sc.N} followers, {len(sc.links)} links, {sc.run.steps} steps",
            file=sys.stderr,
        )
    else:
        sys.stdout.write(text)
    return 0


def _fmus_build(args: argparse.Namespace) -> int:
    from .master import build_plants

    sc = load_resolved(args.spec)
    parts = build_plants(sc, args.out, fmi_version=args.fmi)
    for info in parts.fmus:
        print(f"{info.participant:>16}: {info.path}  sha256 {info.sha256[:16]}...")
    return 0


def make_transport(args: argparse.Namespace):
    from .transport import LocalTransport

    opt = vars(args).get
    agent_hosts: dict[int, str] = {}
    plants: dict[str, str | None] = {name: None for name in opt("plant_host") or []}
    if opt("spec") and not opt("one_host"):
        from .spec import load_scenario, placement_of

        placement = placement_of(load_scenario(args.spec))
        agent_hosts = placement.agent_hosts
        plants.update(placement.plant_hosts)
    if args.transport == "local":
        if agent_hosts or plants:
            raise UsageError(
                "--transport local runs everything here, but participants are placed on other "
                "hosts (the scenario's [[hosts]] or --plant-host): use --one-host"
            )
        if opt("inject") is not None or opt("agent_inject") is not None:
            raise UsageError("--inject / --agent-inject need --transport zenoh (messages to delay)")
        return LocalTransport()
    from .transports.zenoh import ZenohTransport

    inject, agent_inject = _inject_options(args)
    link_policy = None
    if opt("spec"):
        from .spec import link_policy_of, load_scenario

        link_policy = link_policy_of(load_scenario(args.spec)) or None
    return ZenohTransport(
        agents=args.agents,
        agents_per_process=args.agents_per_process,
        connect=args.connect or None,
        listen=args.listen or None,
        config=args.config,
        mode=opt("mode"),
        multicast_scouting=opt("multicast"),
        agent_connect=opt("agent_connect"),
        agent_mode=opt("agent_mode"),
        agent_config=opt("agent_config"),
        join_timeout=opt("join_timeout"),
        agent_hosts=agent_hosts,
        plants=plants,
        link_policy=link_policy,
        inject=inject,
        agent_inject=agent_inject,
    )


def _inject_options(
    args: argparse.Namespace,
) -> tuple[str | None, str | dict[int, str] | None]:
    """(orchestrator's, agents') fault-injection texts of ``bipform run`` (None: off); the
    agents' is a text for all, or ``{agent id: text}`` with 0 = every agent not named."""
    import os

    opt = vars(args).get
    text = opt("inject")
    source = "--inject"
    if text is None:
        text, source = os.environ.get("BIPFORM_INJECT"), "BIPFORM_INJECT"
    given = opt("agent_inject")
    if text is None and not given:
        return None, None
    from ..agents.peer.faults import InjectSpec
    from ..agents.peer.main import parse_agent_ids

    try:
        spec = InjectSpec.parse(text, source=source)
        if spec is not None and spec.stop is not None:
            raise ValueError(
                f"{source}: stop=K stops an agent process: give it with --agent-inject"
            )
        if not given:
            return text, text
        agents: dict[int, str] = {}
        for item in given:
            ids_text, sep, sub = item.rpartition(":")
            ids = parse_agent_ids(ids_text) if sep else [0]
            InjectSpec.parse(sub, source="--agent-inject")
            for i in ids:
                if i in agents:
                    who = f"agent {i}" if i else "the agents without IDS:"
                    raise ValueError(f"--agent-inject: {who} given twice")
                agents[i] = sub
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    if list(agents) == [0]:
        return text, agents[0]
    agents.setdefault(0, text or "off")
    return text, agents


def default_log_path(sc, law: str) -> Path:
    """``runs/<scenario>.mcap`` (``runs/<scenario>_<law>.mcap`` for the other law)."""
    suffix = "" if law == sc.run.law else f"_{law}"
    return Path("runs") / f"{sc.name}{suffix}.mcap"


def run_to_log(
    spec: str,
    out: str | None,
    *,
    law=None,
    steps=None,
    transport=None,
    force=False,
    fmi=2,
    fmu_dir=None,
    run_id=None,
    timeout=10.0,
    progress=True,
    key_file=None,
    extra_observers=(),
    overwrite=False,
    scene_every=1,
):
    """Load, run with the sealing MCAP logger (and a progress bar), return (result, log path).

    The run secret is made here and written to ``key_file`` (default: the log's path with
    ``.key``, mode 0600) before the run starts; the log is sealed with it (``res.key_file``).
    The log is written to a ``.partial`` file beside ``out`` and renamed at the end; an
    existing ``out`` is refused (:class:`UsageError`) unless ``overwrite``. The returned path
    is where the log went (``<stem>-<run id>.mcap`` if another run took ``out`` meanwhile).
    """
    from .log.logproc import ProcessLogger
    from .log.seal import write_key_file
    from .master import run
    from .progress import ProgressBar

    bar = ProgressBar() if progress else None
    if bar is not None:
        bar.phase("load", f"loading {spec}")
    sc = load_resolved(spec)
    law = law or sc.run.law
    out = str(default_log_path(sc, law) if out is None else out)
    if Path(out).exists() and not overwrite:
        raise UsageError(
            f"{out}: a log of that name exists: --overwrite replaces it, --out names another file"
        )
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    secret = os.urandom(32)
    key_path = Path(key_file) if key_file is not None else Path(out).with_suffix(".key")
    write_key_file(key_path, secret)
    # the log is written in a process of its own: the lock-step's thread only hands each
    # step's arrays over (logproc.py)
    logger = ProcessLogger(
        out,
        threaded=True,
        atomic=True,
        overwrite=overwrite,
        seal_secret=secret,
        scene_every=scene_every,
    )
    observers: list[Any] = [logger]
    if bar is not None:
        observers.append(bar)
    observers.extend(extra_observers)
    try:
        res = run(
            sc,
            law=law,
            steps=steps,
            transport=transport,
            observers=observers,
            force=force,
            fmi_version=fmi,
            fmu_dir=fmu_dir,
            run_id=run_id,
            secret=secret,
            timeout=timeout,
            plant_factory=getattr(transport, "plant_factory", None),
            on_phase=None if bar is None else bar.phase,
        )
    finally:
        logger.close()  # a run that never started its observers: the log process ends
        if bar is not None:
            bar.close()
    out = str(logger.final_path)
    res.log_path = out
    res.key_file = str(key_path)
    return res, out


def _summary(res, out: str) -> str:
    lines = [f"steps completed: {res.completed}   status: {res.status}"]
    if res.steps_per_second:
        lines.append(f"rate: {res.steps_per_second:,.0f} steps/s")
    if res.max_error_final is not None:
        from .observers import FORMATION_TOL, THIRDPARTY_TOL

        lines.append(
            f"final max_i |e_i|: {res.max_error_final:.3e}   formation "
            + ("converged" if res.converged else "NOT converged")
            + f" (max|e_i| < {FORMATION_TOL:g}; third-party plants < {THIRDPARTY_TOL:g}, as "
            "bipform verify)"
        )
    rej = res.stats.get("rejected") if isinstance(res.stats, dict) else None
    if rej:
        lines.append("rejected messages: " + ", ".join(f"{k} {v}" for k, v in rej.items()))
    lines.append(f"log: {out}")
    key = getattr(res, "key_file", None)
    if key:
        lines.append(f"key: {key} (bipform verify --key {key} {out} checks the log's seals)")
    return "\n".join(lines)


def _live(args: argparse.Namespace):
    """The --live observer of ``bipform run`` (None without --live)."""
    if args.live is None:
        return None
    from importlib.util import find_spec

    from .live import LiveError, LiveView, parse_live_address

    if find_spec("foxglove") is None:
        raise UsageError("--live needs the Foxglove SDK: pip install 'bipform[live]'")
    try:
        host, port = parse_live_address(args.live)
        return LiveView(host, port, rate=args.live_rate, wait=args.live_wait)
    except LiveError as exc:
        raise UsageError(str(exc)) from None


def _run(args: argparse.Namespace) -> int:
    live = _live(args)
    from .master import sigterm_interrupts

    with sigterm_interrupts():
        res, out = run_to_log(
            args.spec,
            args.out,
            law=args.law,
            steps=args.steps,
            transport=make_transport(args),
            force=args.force,
            fmi=args.fmi,
            fmu_dir=args.fmu_dir,
            run_id=args.run_id,
            timeout=args.timeout,
            progress=not args.no_progress,
            key_file=args.key_file,
            extra_observers=[live] if live is not None else [],
            overwrite=args.overwrite,
            scene_every=args.scene_every,
        )
    print(_summary(res, out), flush=True)
    if res.error:
        print(f"error: {res.error}", file=sys.stderr)
    if live is not None and live.serving and res.status == "interrupted":
        live.close()
    elif live is not None and live.serving:
        print(
            f"live: {live.url} serves the final state; Ctrl-C to stop", file=sys.stderr, flush=True
        )
        live.serve_forever()
    return 1 if res.error else 0


def _demo(args: argparse.Namespace) -> int:
    """The paper's example end to end: design, co-simulate both laws, verify, plot."""
    from ..agents.control.design import design
    from .master import sigterm_interrupts
    from .spec import load_scenario

    specs = shipped_specs()
    status = 0
    out_dir = Path(args.out_dir)
    for name in ("paper_example", "paper_example_output"):
        spec = specs / f"{name}.toml"
        sc = load_scenario(spec)
        d = design(sc)
        print(
            f"=== {name}: law ({'16' if d.law == 'state' else '50'}), certificate "
            f"{'PASS' if d.ok else 'FAIL'}, slowest mode {d.slowest_mode:.4f}"
        )
        ns = argparse.Namespace(
            transport=args.transport,
            agents="spawn",
            agents_per_process=1,
            connect=[],
            listen=[],
            config=None,
        )
        with sigterm_interrupts():
            res, out = run_to_log(
                str(spec),
                str(out_dir / f"{name}.mcap"),
                transport=make_transport(ns),
                overwrite=True,  # the demo's own folder: each demo replaces the last one's
            )
        print(_summary(res, out))
        if res.error:
            print(f"error: {res.error}", file=sys.stderr)
            status = 1
            continue
        try:
            from .log.verify import verify_log
        except ImportError:
            continue
        from .log.verify import read_key_file

        rep = verify_log(out, secret=read_key_file(res.key_file))
        print(rep.table())
        status |= 0 if rep.ok else 1
        try:
            from .log.plot import plot_log

            figs = plot_log(out, out_dir / "figs" / name)
            print("figures: " + ", ".join(str(f) for f in figs))
        except ImportError as exc:
            print(f"(no plots: {exc})")
    return status


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

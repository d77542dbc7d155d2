"""The processes of a run that the orchestrator starts or asks for.

:class:`Launcher` spawns the local agent processes (``sys.executable -m
bipform.agents.peer.main --run R --agent I,J --connect EP --key-fd N``: the process's own
key over a pipe, never the environment; fault injection in ``BIPFORM_INJECT``), prints (or
hands to ``on_command``) the command of every process that runs on another host (external
agents and plant hosts, grouped by host; each gets its own 0600 key file holding that
process's key only, never the run's secret), watches the spawned children and ends them
(grace, terminate, kill). It knows no Zenoh and no wire format.
"""

from __future__ import annotations

import hashlib
import os
import shlex
import shutil
import subprocess
import sys
import threading
import time
import weakref
from collections import deque
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from ....agents.peer.faults import INJECT_ENV, InjectSpec
from ....agents.peer.keyring import ProcessKey, agents_label, plants_label
from ....agents.peer.main import SECRET_ENV, STEP_PATH_ENV
from ....agents.peer.session import ConfigFiles
from ....errors import PeerError
from ... import scratch
from .session import config_args, is_loopback

__all__ = ["Child", "Launcher", "kill_children"]

#: longest key-file name part made of a process's agent ids (then shortened by a hash)
_KEY_NAME_MAX = 96
#: agents of a failed process named one by one in the error (more: the first, the last, a count)
_NAMED_AGENTS = 8


class Child:
    """A spawned agent process; a daemon thread keeps the last lines of its output."""

    def __init__(self, agents: tuple[int, ...], proc: subprocess.Popen) -> None:
        self.agents = agents
        self.proc = proc
        self.lines: deque[str] = deque(maxlen=20)
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for raw in self.proc.stdout:
            self.lines.append(raw.decode("utf-8", "replace").rstrip())
        self.proc.stdout.close()

    def tail(self, lines: int = 6) -> str:
        if self.proc.poll() is not None:
            self._reader.join(0.5)  # the pipe ends with the process
        return " | ".join(list(self.lines)[-lines:])


def kill_children(children: list[Child]) -> None:
    """Kill every child still running and reap it (bounded)."""
    for c in children:
        if c.proc.poll() is None:
            c.proc.kill()
    for c in children:
        try:
            c.proc.wait(timeout=5)
        except subprocess.TimeoutExpired:  # pragma: no cover
            pass


class Launcher:
    """Starts, announces, watches and ends the processes of one run.

    Parameters (keyword only): as the :class:`~bipform.orchestrator.transports.zenoh.ZenohTransport`
    options of the same names (``python``, ``agent_command``, ``plant_command``,
    ``on_command``, ``key_file``, ``agent_config``); ``agents_per_process`` splits the agent
    ids into processes; ``external`` puts every agent not in ``agent_hosts`` on "any host".
    """

    def __init__(
        self,
        *,
        python: str,
        agent_command: Sequence[str],
        plant_command: Sequence[str],
        on_command: Callable[[str], None] | None,
        key_file: Path | None,
        agent_config: ConfigFiles | None,
        agents_per_process: int,
        external: bool,
        agent_hosts: dict[int, str],
        step_path: str | None = None,
    ) -> None:
        self._python = python
        self._agent_command = list(agent_command)
        self._plant_command = list(plant_command)
        self._on_command = on_command
        self._key_file = key_file
        self._agent_config = agent_config
        self.agents_per_process = agents_per_process
        self.external = external
        self.agent_hosts = agent_hosts
        self.step_path = step_path  # None: the agents' default (direct)
        self.agent_mode: str | None = None
        self.connect: list[str] = []  # what the children are told to connect to
        self.children: list[Child] = []
        self.commands: list[str] = []
        self.host_commands: list[tuple[str | None, str]] = []
        self.key_file: Path | None = None  # the base name of the key files
        self.key_files: dict[str, Path] = {}  # process label -> its key file
        self._tmp: Path | None = None
        self._finalizer: weakref.finalize | None = None

    # -- who runs where --------------------------------------------------------------------
    def _chunks(self, ids: list[int]) -> list[tuple[int, ...]]:
        k = self.agents_per_process
        return [tuple(ids[n : n + k]) for n in range(0, len(ids), k)]

    def external_groups(self, ids: Sequence[int]) -> list[tuple[str | None, tuple[int, ...]]]:
        """(host, agent ids) of every agent process started by hand on another host."""
        out: list[tuple[str | None, tuple[int, ...]]] = []
        hosts: dict[str, list[int]] = {}
        rest: list[int] = []
        for i in ids:
            host = self.agent_hosts.get(i)
            if host is not None:
                hosts.setdefault(host, []).append(i)
            else:
                rest.append(i)
        for host, group in hosts.items():
            out += [(host, g) for g in self._chunks(group)]
        if self.external:
            out += [(None, g) for g in self._chunks(rest)]
        return out

    def spawn_groups(self, ids: Sequence[int]) -> list[tuple[int, ...]]:
        """The agent ids of every process spawned here."""
        if self.external:
            return []
        return self._chunks([i for i in ids if i not in self.agent_hosts])

    def connection_args(self) -> list[str]:
        return config_args(self.connect, self.agent_mode, self._agent_config)

    def _agent_args(
        self, run_id: str, group: tuple[int, ...], join_timeout: float, *, spawn: bool = True
    ) -> list[str]:
        args = ["--run", run_id, "--agent", ",".join(str(i) for i in group)]
        args += self.connection_args()
        if spawn:
            args += ["--join-timeout", f"{join_timeout:g}"]
        return args

    def _tmpdir(self, run_id: str) -> Path:
        if self._tmp is None:
            self._tmp = Path(scratch.mkdtemp(prefix=f"bipform-{run_id}-"))
        return self._tmp

    # -- start -------------------------------------------------------------------------------
    def spawn(
        self,
        owner: object,
        run_id: str,
        groups: list[tuple[int, ...]],
        key_of: Callable[[str], ProcessKey],
        join_timeout: float,
        inject_of: Callable[[tuple[int, ...]], str | None],
    ) -> None:
        """Start one agent process per group, each handed its key (``key_of(label)``) over a
        pipe; they are killed at interpreter exit if ``owner`` is collected without
        :meth:`kill`."""
        env = dict(os.environ)
        env.pop(SECRET_ENV, None)  # keys go over a pipe, never the environment
        env.pop(STEP_PATH_ENV, None)  # only what this transport was asked for
        if self.step_path is not None:
            env[STEP_PATH_ENV] = self.step_path
        self._finalizer = weakref.finalize(owner, kill_children, self.children)
        for group in groups:
            rfd, wfd = os.pipe()
            try:
                # the key (< 200 B) fits the pipe's buffer: written whole before the child runs
                os.write(wfd, key_of(agents_label(group)).to_text().encode())
                os.close(wfd)
                wfd = -1
                argv = [
                    self._python,
                    "-m",
                    "bipform.agents.peer.main",
                    *self._agent_args(run_id, group, join_timeout),
                    "--key-fd",
                    str(rfd),
                ]
                # only what this transport was asked for: an inherited variable does not leak
                env[INJECT_ENV] = inject_of(group) or "off"
                proc = subprocess.Popen(
                    argv,
                    stdin=subprocess.DEVNULL,
                    stdout=subprocess.PIPE,
                    stderr=subprocess.STDOUT,
                    env=dict(env),
                    close_fds=True,
                    pass_fds=(rfd,),
                )
            finally:
                os.close(rfd)
                if wfd >= 0:
                    os.close(wfd)
            self.children.append(Child(group, proc))
            self.commands.append(shlex.join(argv))

    def announce(
        self,
        run_id: str,
        ids: Sequence[int],
        plants: Sequence[Any],
        key_of: Callable[[str], ProcessKey],
        join_timeout: float,
        inject_of: Callable[[tuple[int, ...]], str | None],
    ) -> None:
        """Write one key file per process on another host (its own key ``key_of(label)``
        only, never the run's secret); print the command of every such process
        (``plants``: the RemotePlants, each with ``name``, ``path``, ``host``, ``index``)."""
        base = self._key_file or (self._tmpdir(run_id) / "run.key")
        self.key_file = base

        def write_key(label: str) -> Path:
            tail = label.replace("/", "-")
            if len(tail) > _KEY_NAME_MAX:  # many agents in one process: a name the file
                # system takes (the label itself is inside the file)
                digest = hashlib.sha256(label.encode()).hexdigest()[:16]
                tail = f"{tail[: _KEY_NAME_MAX - 17]}-{digest}"
            path = base.with_name(f"{base.stem}.{tail}{base.suffix or '.key'}")
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
            os.fchmod(fd, 0o600)  # an existing file keeps its mode through O_CREAT: set it
            with os.fdopen(fd, "w") as f:
                f.write(key_of(label).to_text())
            self.key_files[label] = path
            return path

        printing = self._on_command is None

        def say(text: str) -> None:
            print(text, file=sys.stderr, flush=True)

        emit = self._on_command or say
        lines: list[tuple[str | None, str]] = []
        for host, group in self.external_groups(ids):
            argv = [
                *self._agent_command,
                *self._agent_args(run_id, group, join_timeout, spawn=False),
            ]
            if host is not None:
                argv += ["--host-name", host]
            if self.step_path is not None:
                argv += ["--step-path", self.step_path]
            text = inject_of(group)
            if text is not None and InjectSpec.parse(text) is not None:
                argv += ["--inject", text]
            path = write_key(agents_label(group))
            lines.append((host, shlex.join([*argv, "--key-file", str(path)])))
        by_host: dict[str, list[Any]] = {}
        for rp in sorted(plants, key=lambda r: r.index or 0):
            # plants without a host: one plant-host process each
            by_host.setdefault(rp.host if rp.host is not None else "\0" + rp.name, []).append(rp)
        for host, rps in by_host.items():
            argv = [*self._plant_command, "--run", run_id]
            for rp in rps:
                argv += ["--participant", rp.name, "--fmu", str(rp.path)]
            argv += self.connection_args()
            label = None if host.startswith("\0") else host
            if label is not None:
                argv += ["--host-name", label]
            path = write_key(plants_label(rp.index or 0 for rp in rps))
            lines.append((label, shlex.join([*argv, "--key-file", str(path)])))
        if printing:
            say(
                f"bipform: run {run_id}: start these on the other hosts (each with its "
                "own key file: copy it there, mode 0600; it holds that process's key only):"
            )
            loop = [ep for ep in self.connect if is_loopback(ep)]
            if loop and any(h is not None for h, _ in lines):
                say(
                    f"# note: they connect to {', '.join(loop)}, which other hosts cannot "
                    "reach: give --agent-connect ENDPOINT (this host's address) or -l with it"
                )
        last: object = object()
        for host, line in sorted(lines, key=lambda hl: (hl[0] is None, hl[0] or "")):
            if printing and host != last:
                say(f"# host {host}" if host is not None else "# any host")
                last = host
            self.commands.append(line)
            self.host_commands.append((host, line))
            emit(line)

    # -- watch -------------------------------------------------------------------------------
    def check(self, where: str, name_of: Callable[[int], str]) -> None:
        """PeerError naming the agents, the status and the last output of a child that
        exited (``where``: "during step k", "while joining", ...)."""
        for c in self.children:
            rc = c.proc.poll()
            if rc is not None:
                ids = list(c.agents)
                if len(ids) <= _NAMED_AGENTS:
                    names = ", ".join(f"{i} ({name_of(i)})" for i in ids)
                else:  # a packed process: its first and last agent, and how many
                    names = (
                        f"{ids[0]} ({name_of(ids[0])}) ... {ids[-1]} ({name_of(ids[-1])}), "
                        f"{len(ids)} agents"
                    )
                tail = c.tail()
                raise PeerError(
                    f"agent process of agent {names} (pid {c.proc.pid}) exited with status "
                    f"{rc} {where}" + (f": {tail}" if tail else ""),
                )

    def note(self, i: int) -> str:
        """``; its process N running | exited with status S: last lines`` for agent i."""
        for c in self.children:
            if i in c.agents:
                rc = c.proc.poll()
                state = "running" if rc is None else f"exited with status {rc}"
                tail = c.tail()
                return f"; its process {c.proc.pid} {state}" + (f": {tail}" if tail else "")
        return ""

    # -- end ---------------------------------------------------------------------------------
    def reap(self, deadline: float) -> None:
        """Wait until ``deadline`` (monotonic) for the children, then terminate, then kill."""
        for c in self.children:
            try:
                c.proc.wait(timeout=max(deadline - time.monotonic(), 0.0))
            except subprocess.TimeoutExpired:
                pass
        alive = [c for c in self.children if c.proc.poll() is None]
        for c in alive:
            c.proc.terminate()
        for c in alive:
            try:
                c.proc.wait(timeout=2.0)
            except subprocess.TimeoutExpired:
                c.proc.kill()

    def kill(self) -> None:
        """Kill what still runs, drop the temporary directory (idempotent)."""
        kill_children(self.children)
        if self._finalizer is not None:
            self._finalizer.detach()
        if self._tmp is not None:
            shutil.rmtree(self._tmp, ignore_errors=True)

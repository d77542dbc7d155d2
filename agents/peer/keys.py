"""Every Zenoh key expression of a run, in one place.

A run ``<run>`` owns the subtree ``bipform/<run>/**``:

=====================================  ==========================================  =============
key expression                         what travels                                who puts
=====================================  ==========================================  =============
``bipform/<run>/agent/<i>/eta``        ETA: eta_i(k) (i >= 1); for i = 0 the       agent i /
                                       leader state r(k) (node 0's "observer        orchestrator
                                       state")                                      (i = 0)
``bipform/<run>/agent/<i>/u``          U: u_i(k) | eta_i(k) | xhat_i(k); also       agent i
                                       READY, ERROR and STATS of agent i
``bipform/<run>/plant/<i>/meas``       MEAS: x_i(k) (law 16) or y_i(k-1) (law 50)   orchestrator
``bipform/<run>/config/agent/<i>``     queryable: JOIN query -> CONFIG reply        orchestrator
``bipform/<run>/control``              CONTROL: probe / start / stats / stop /      orchestrator
                                       abort
``bipform/<run>/alive/agent/<i>``      liveliness token of agent i                  agent i
``bipform/<run>/alive/orchestrator``   liveliness token of the orchestrator         orchestrator
``bipform/<run>/config/plants``        queryable: PLANT_JOIN -> PLANT_CONFIG        orchestrator
``bipform/<run>/fmu/<p>/call``         PLANT_INIT / _OUT / _GET / _STEP / _END:     orchestrator
                                       calls on the FMU of participant p
``bipform/<run>/fmu/<p>/reply``        PLANT_VALUES / _INFO / _ERROR: the answers   plant host
``bipform/<run>/alive/fmu/<p>``        liveliness token of the host serving p       plant host
=====================================  ==========================================  =============

Agent ids are the graph's node numbers: followers 1..N, the leader (orchestrator) 0.
Participant numbers ``<p>`` of plants served by a plant host (``bipform plant-host``, see
:mod:`bipform.orchestrator.plants.host`) are the same numbers: 0 the leader's FMU, i follower
i's FMU. Participant *names* never appear in keys (third-party follower names may hold any
character); the host learns the numbers of its participants from ``config/plants``.
A run id is 1-64 characters from ``[A-Za-z0-9_.-]``, starting with a letter or digit, so it is
a single key chunk with no wildcard or verbatim characters (``* $ # ? /``).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

__all__ = [
    "ANY_RUN",
    "EVERY_RUN",
    "PREFIX",
    "RUN_ID_PATTERN",
    "KeyTree",
    "RunKeys",
    "validate_run_id",
]

PREFIX = "bipform"
RUN_ID_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]{0,63}$")


def validate_run_id(run_id: str) -> str:
    """Return ``run_id`` if it is a safe key chunk, else raise ValueError saying why."""
    if not isinstance(run_id, str) or not RUN_ID_PATTERN.match(run_id):
        raise ValueError(
            f"run id: expected 1-64 characters from [A-Za-z0-9_.-] starting with a letter or "
            f"digit, got {run_id!r}"
        )
    return run_id


def _agent_id(i: int) -> int:
    if isinstance(i, bool) or not isinstance(i, int) or i < 0:
        raise ValueError(f"agent id: expected an integer >= 0, got {i!r}")
    return i


@dataclass(frozen=True)
class KeyTree:
    """The key expressions under ``bipform/<run_id>``, unchecked: :class:`RunKeys` for one
    run, :data:`ANY_RUN` (run chunk ``*``) for the patterns of a router's access control."""

    run_id: str

    @property
    def root(self) -> str:
        return f"{PREFIX}/{self.run_id}"

    # -- per agent -------------------------------------------------------------------------
    def eta(self, i: int) -> str:
        """Observer state of node i (i = 0: the leader state r, put by the orchestrator)."""
        return f"{self.root}/agent/{_agent_id(i)}/eta"

    def u(self, i: int) -> str:
        """Agent i's replies to the orchestrator (U, READY, ERROR, STATS)."""
        return f"{self.root}/agent/{_agent_id(i)}/u"

    def meas(self, i: int) -> str:
        """The orchestrator's measurement of follower plant i."""
        return f"{self.root}/plant/{_agent_id(i)}/meas"

    def config(self, i: int) -> str:
        """Queryable handing agent i its configuration."""
        return f"{self.root}/config/agent/{_agent_id(i)}"

    def alive_agent(self, i: int) -> str:
        return f"{self.root}/alive/agent/{_agent_id(i)}"

    # -- plant hosting (participant p: 0 = leader, i = follower i) --------------------------
    def fmu_call(self, p: int) -> str:
        """Calls of the orchestrator on participant p's FMU (served by a plant host)."""
        return f"{self.root}/fmu/{_agent_id(p)}/call"

    def fmu_reply(self, p: int) -> str:
        """The plant host's answers for participant p."""
        return f"{self.root}/fmu/{_agent_id(p)}/reply"

    def alive_fmu(self, p: int) -> str:
        """Liveliness token of the plant host serving participant p."""
        return f"{self.root}/alive/fmu/{_agent_id(p)}"

    @property
    def plant_config(self) -> str:
        """Queryable handing plant hosts the numbers and settings of their participants."""
        return f"{self.root}/config/plants"

    # -- run wide --------------------------------------------------------------------------
    @property
    def control(self) -> str:
        return f"{self.root}/control"

    @property
    def alive_orchestrator(self) -> str:
        return f"{self.root}/alive/orchestrator"

    # -- wildcards (subscriptions of the orchestrator) -------------------------------------
    @property
    def all_u(self) -> str:
        return f"{self.root}/agent/*/u"

    @property
    def all_eta(self) -> str:
        return f"{self.root}/agent/*/eta"

    @property
    def all_config(self) -> str:
        return f"{self.root}/config/agent/*"

    @property
    def all_alive_agents(self) -> str:
        return f"{self.root}/alive/agent/*"

    @property
    def all_alive_fmus(self) -> str:
        return f"{self.root}/alive/fmu/*"

    # -- parsing -----------------------------------------------------------------------------
    @property
    def all_fmu_calls(self) -> str:
        return f"{self.root}/fmu/*/call"

    @property
    def all_fmu_replies(self) -> str:
        return f"{self.root}/fmu/*/reply"

    def agent_of(self, key: str) -> int | None:
        """The agent id in ``.../agent/<i>/...``, ``.../plant/<i>/...`` or
        ``.../alive/agent/<i>``; None for any other key."""
        key = str(key)
        prefix = self.root + "/"
        if not key.startswith(prefix):
            return None
        parts = key[len(prefix) :].split("/")
        if len(parts) == 3 and parts[0] in ("agent", "plant"):
            tok = parts[1]
        elif len(parts) == 3 and parts[:2] in (["config", "agent"], ["alive", "agent"]):
            tok = parts[2]
        else:
            return None
        return int(tok) if tok.isdigit() else None

    def participant_of(self, key: str) -> int | None:
        """The participant number in ``.../fmu/<p>/...`` or ``.../alive/fmu/<p>``; None for
        any other key."""
        key = str(key)
        prefix = self.root + "/"
        if not key.startswith(prefix):
            return None
        parts = key[len(prefix) :].split("/")
        if len(parts) == 3 and parts[0] == "fmu":
            tok = parts[1]
        elif len(parts) == 3 and parts[:2] == ["alive", "fmu"]:
            tok = parts[2]
        else:
            return None
        return int(tok) if tok.isdigit() else None


@dataclass(frozen=True)
class RunKeys(KeyTree):
    """The key expressions of one run (``RunKeys("r1").eta(3)`` -> ``bipform/r1/agent/3/eta``)."""

    def __post_init__(self) -> None:
        validate_run_id(self.run_id)


#: the keys of every run (``bipform/*/...``): the patterns of a router's access control
ANY_RUN = KeyTree("*")
#: everything every run owns
EVERY_RUN = f"{PREFIX}/**"

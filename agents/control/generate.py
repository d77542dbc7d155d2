"""Generated scenarios: structurally balanced signed digraphs with cycles, mixed plants.

Used by tests and benchmarks (``bipform scenario generate``). Every generated scenario
passes its certificate: the observer weight R is raised until ``S_r - phi F H`` is Schur for
every eigenvalue phi of ``mu Lbar`` (graphs with cycles have phi off 1, specs/paper_notes.md).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from .design import SCHUR_MARGIN, Design, DesignError, design, filter_gain, spectral_radius
from .graph import analyse
from .model import (
    DesignSettings,
    Follower,
    GainSetting,
    Leader,
    Link,
    ObserverSetting,
    RunSettings,
    Scenario,
    frozen_array,
)

__all__ = ["generate_scenario", "steps_to_converge", "PLANT_KINDS", "CONVERGED_BELOW"]

#: the formation error a generated scenario's steps reach: a thousandth of ``bipform
#: verify``'s default bound (1e-6), so the run ends verified with room to spare
CONVERGED_BELOW = 1e-9

PLANT_KINDS = ("vehicle", "lagged", "feedthrough")


def _plant(kind: str, rng: np.random.Generator) -> tuple[np.ndarray, ...]:
    I2 = np.eye(2)
    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    if kind == "vehicle":  # the paper's damped double integrator, n = 4
        a = 1.0 + rng.uniform(-0.3, 0.4)
        b = 1.0 + rng.uniform(-0.3, 0.3)
        A = np.kron([[1, 1], [0, a]], I2)
        B = np.kron([[0], [b]], I2)
        C = np.kron([[1, 0]], I2)
        D = np.zeros((2, 2))
    elif kind == "lagged":  # double integrator behind a first-order actuator, n = 6
        a = 1.0 + rng.uniform(-0.2, 0.2)
        c = rng.uniform(0.3, 0.8)
        A = np.kron([[1, 1, 0], [0, a, 1 - c], [0, 0, c]], I2)
        B = np.kron([[0], [0], [1]], I2)
        C = np.kron([[1, 0, 0]], I2)
        D = np.zeros((2, 2))
    elif kind == "feedthrough":  # first-order position plant with direct feedthrough, n = 2
        a = rng.uniform(0.8, 1.1)
        b = rng.uniform(0.5, 1.5)
        A = a * I2
        B = b * I2
        C = I2.copy()
        D = rng.uniform(0.05, 0.3) * I2
    else:
        raise ValueError(f"unknown plant kind {kind!r} (known: {', '.join(PLANT_KINDS)})")
    return A, B, C, D


def steps_to_converge(
    scenario: Scenario, dsg: Design, *, below: float = CONVERGED_BELOW, limit: int = 20000
) -> tuple[int, str]:
    """Steps after which the formation error stays below ``below``, with a 20 % margin.

    The certificate's slowest mode rho bounds the decay (|e(k)| ~ rho^k, times a polynomial
    factor for repeated modes); the reference simulation (27)/(62) is run for twice the
    rho^k estimate to find the step k* after which max_i |e_i(k)| stays below ``below``.
    Returns (steps, the reason in words); steps = 1.2 k* rounded up to 50 (at least 100).
    """
    from .refsim import simulate

    rho = float(dsg.slowest_mode)
    guess = math.log(below) / math.log(rho) if 0.0 < rho < 1.0 else limit / 2
    K = int(min(limit, max(200, 2 * guess + 100)))
    me = simulate(
        dataclasses.replace(scenario, run=dataclasses.replace(scenario.run, steps=K)), dsg
    ).max_error()
    above = np.flatnonzero(~(me < below))
    if above.size and above[-1] == K - 1:
        return K, f"max_i |e_i| still >= {below:g} after {K} steps (slowest mode {rho:.4g})"
    k_star = int(above[-1]) + 1 if above.size else 0
    steps = max(100, int(math.ceil(1.2 * k_star / 50.0)) * 50)
    return steps, (
        f"slowest mode {rho:.4g}; the reference simulation's max_i |e_i| < {below:g} from step "
        f"{k_star}, plus 20 %"
    )


def _observer_passes(S: np.ndarray, H: np.ndarray, R: float, phis: np.ndarray) -> bool:
    """Whether the observer gain F of the DARE (19) with weights Q = I, R = R I makes every
    ``S_r - phi F H`` Schur over the graph's ``phis`` (the design's check (37), same numbers).

    Parameters
    ----------
    S : (h, h) leader dynamics S_r; H : (q, h) the observer's output matrix.
    R : the scalar observer weight; phis : (N,) eigenvalues of ``mu Lbar``.
    """
    try:
        F = filter_gain(S, H, np.eye(S.shape[0]), R * np.eye(H.shape[0]))
    except (np.linalg.LinAlgError, ValueError):
        return False  # the design's DesignError: try the next weight, as before
    FH = F @ H
    return max(spectral_radius(S - phi * FH) for phi in phis) < SCHUR_MARGIN


def generate_scenario(
    N: int,
    seed: int = 0,
    *,
    extra_links: float = 1.0,
    pinned_fraction: float = 0.15,
    kinds: tuple[str, ...] = ("vehicle", "lagged"),
    feedthrough: int = 0,
    leader: str = "ramp",
    law: str = "state",
    steps: int | None = None,
    Ts: float = 0.1,
) -> Scenario:
    """A random structurally balanced scenario with N followers.

    Parameters
    ----------
    N : number of followers (>= 1).
    seed : random seed (the scenario is a pure function of all arguments).
    extra_links : extra links per agent beyond the spanning tree (they close cycles).
    pinned_fraction : share of agents that hear the leader (agent 1 always does).
    kinds : plant kinds drawn from (``"vehicle"`` n=4, ``"lagged"`` n=6).
    feedthrough : how many agents get a ``"feedthrough"`` plant with D != 0 (n=2).
    leader : ``"ramp"`` (the paper's constant-velocity leader) or ``"circle"`` (rotation).
    steps : run length; None (default): chosen from the certificate by
        :func:`steps_to_converge` (the description says how).
    """
    if N < 1:
        raise ValueError(f"N: expected at least 1 agent, got {N}")
    rng = np.random.default_rng(seed)
    d = rng.choice([-1.0, 1.0], size=N + 1)
    d[0] = 1.0
    links: dict[tuple[int, int], float] = {}
    order = rng.permutation(np.arange(1, N + 1))
    pinned = {1} | {int(i) for i in range(1, N + 1) if rng.random() < pinned_fraction}
    reached = [0]
    for i in [1] + [int(j) for j in order if j != 1]:
        if i in pinned:
            src = 0
        else:
            src = int(rng.choice([r for r in reached if r != 0] or [0]))
            if src == 0:
                pinned.add(i)
        reached.append(i)
        w = rng.uniform(0.5, 1.5) if src else 1.0
        links[(src, i)] = d[src] * d[i] * w
    for i in pinned:
        links.setdefault((0, i), d[i])
    n_extra = int(round(extra_links * N)) if N > 1 else 0
    tries = 0
    while n_extra > 0 and tries < 50 * N:
        tries += 1
        i, j = (int(v) for v in rng.integers(1, N + 1, size=2))
        if i == j or (j, i) in links:
            continue
        links[(j, i)] = d[i] * d[j] * rng.uniform(0.5, 1.5)
        n_extra -= 1

    if leader == "ramp":
        S = np.kron([[1.0, 1.0], [0.0, 1.0]], np.eye(2))
        Cr = np.kron([[1.0, 0.0]], np.eye(2))
        r0 = np.array([0.0, 0.0, 0.2, 0.1])
        H = np.kron([[0.5, 0.1]], np.eye(2))
    elif leader == "circle":
        w = 2 * np.pi / 100
        S = np.array([[np.cos(w), -np.sin(w)], [np.sin(w), np.cos(w)]])
        Cr = 5.0 * np.eye(2)
        r0 = np.array([1.0, 0.0])
        H = np.eye(2)
    else:
        raise ValueError(f"leader: expected 'ramp' or 'circle', got {leader!r}")

    ft_agents = set(
        int(v) for v in rng.choice(np.arange(1, N + 1), size=min(feedthrough, N), replace=False)
    )
    followers = []
    for i in range(1, N + 1):
        kind = "feedthrough" if i in ft_agents else str(rng.choice(list(kinds)))
        A, B, C, D = _plant(kind, rng)
        n = A.shape[0]
        x0 = np.zeros(n)
        x0[:2] = rng.uniform(-4, 4, size=2)
        followers.append(
            Follower(
                name=f"agent{i}",
                A=frozen_array(A),
                B=frozen_array(B),
                C=frozen_array(C),
                D=frozen_array(D),
                x0=frozen_array(x0),
                delta=frozen_array(np.round(rng.uniform(-2, 2, size=2), 3)),
            )
        )
    link_t = tuple(
        Link(s, t, float(w))
        for (s, t), w in sorted(links.items(), key=lambda kv: (kv[0][1], kv[0][0]))
    )
    # the observer weight R only changes F and the observer check (37): the phis are the
    # graph's, so (37) is checked here for each R first and the full design (every agent's
    # gains, its cost linear in N) runs only for an R that passes it -- the same R the design
    # of every candidate would pick, at one design's cost instead of one per candidate
    graph = analyse(N, link_t)
    phis = np.linalg.eigvals(graph.mu[:, None] * graph.Lbar)
    for R in (1.0, 10.0, 100.0, 1e3, 1e4, 1e5):
        if not _observer_passes(S, H, R, phis):
            continue
        sc = Scenario(
            name=f"generated_N{N}_seed{seed}",
            description=f"generated: N={N}, seed={seed}, {len(link_t)} links, leader {leader}",
            leader=Leader(S=frozen_array(S), C=frozen_array(Cr), r0=frozen_array(r0)),
            followers=tuple(followers),
            links=link_t,
            design=DesignSettings(
                K1=GainSetting("lqr"),
                observer=ObserverSetting(
                    H=frozen_array(H), F_method="dare", Q=frozen_array(1.0), R=frozen_array(R)
                ),
                Gamma=GainSetting("dare"),
            ),
            run=RunSettings(steps=steps, Ts=Ts, law=law),  # type: ignore[arg-type]
        )
        try:
            dsg = design(sc)
        except DesignError:
            continue
        if not dsg.ok:
            continue
        if steps is not None:
            return sc
        K, why = steps_to_converge(sc, dsg)
        return dataclasses.replace(
            sc,
            description=f"{sc.description}; {K} steps: {why}",
            run=RunSettings(steps=K, Ts=Ts, law=law),  # type: ignore[arg-type]
        )
    raise DesignError(
        f"generated scenario N={N} seed={seed}: no observer weight passes the certificate"
    )

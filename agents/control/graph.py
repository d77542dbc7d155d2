"""Signed-digraph analysis: structural balance, gauge D, spanning tree, Laplacians, mu.

The leader is node 0 of the augmented signed digraph; followers are 1..N. A link
``j -> i`` of weight ``a_ij`` means agent i receives j's observer state; a pinning gain is
the link ``0 -> i`` of weight ``d_i g_i`` (Section II.A of the paper, ARCHITECTURE.md).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from ...errors import BipformError
from .model import Link

__all__ = ["GraphError", "SignedGraph", "analyse", "links_from_laplacian"]


class GraphError(BipformError, ValueError):
    """The signed digraph violates structural balance or the spanning-tree assumption."""


@dataclass(frozen=True)
class SignedGraph:
    """Result of :func:`analyse` for N followers.

    Attributes
    ----------
    N : number of followers.
    A : (N, N) signed adjacency among followers, ``A[i-1, j-1] = a_ij``.
    g : (N,) pinning gains g_i >= 0.
    d : (N,) gauge d_i in {+1, -1} (d_0 = +1 for the leader).
    Ls : (N, N) signed Laplacian (3).
    Lbar : (N, N) ``Ls + G`` as printed in the paper.
    mu : (N,) ``1 / (l_ii + g_i)`` (Theorem 1).
    in_links : per agent i (index i-1) the tuple of (j, a_ij) with j >= 1, in link order.
    groups : the two node sets (with node 0 in the first).
    """

    N: int
    A: np.ndarray
    g: np.ndarray
    d: np.ndarray
    Ls: np.ndarray
    Lbar: np.ndarray
    mu: np.ndarray
    in_links: tuple[tuple[tuple[int, float], ...], ...]
    groups: tuple[tuple[int, ...], tuple[int, ...]]

    @property
    def pinned(self) -> tuple[int, ...]:
        return tuple(int(i) + 1 for i in np.flatnonzero(self.g > 0))


def links_from_laplacian(
    Lbar: Sequence[Sequence[float]] | np.ndarray,
    pinned: Iterable[int],
    pin_signs: Sequence[float] | None = None,
) -> tuple[Link, ...]:
    """Links of the augmented graph from the paper's form (matrix ``Lbar^s`` + pinned agents).

    ``a_ij = -Lbar_ij`` off the diagonal and ``g_i = Lbar_ii - sum_j |Lbar_ij|``. The sign of
    each pinning link (d_i) is taken from ``pin_signs`` or, when absent, from the gauge of the
    follower graph anchored at the first pinned agent of each component (d = +1 there).
    """
    L = np.asarray(Lbar, dtype=float)
    N = L.shape[0]
    pinned = [int(i) for i in pinned]
    links: list[Link] = []
    for i in range(N):
        for j in range(N):
            if i != j and L[i, j] != 0.0:
                links.append(Link(j + 1, i + 1, -float(L[i, j])))
    off = np.abs(L).sum(axis=1) - np.abs(np.diag(L))
    g = np.diag(L) - off
    if pin_signs is None:
        d = _follower_gauge(N, links, pinned)
        signs = [d[i - 1] for i in pinned]
    else:
        signs = [float(np.sign(s)) for s in pin_signs]
    for i, s in zip(pinned, signs):
        links.append(Link(0, i, float(s) * float(g[i - 1])))
    return tuple(links)


def _follower_gauge(N: int, links: Sequence[Link], anchors: Sequence[int]) -> list[float]:
    adj: dict[int, list[tuple[int, float]]] = {i: [] for i in range(1, N + 1)}
    for ln in links:
        adj[ln.src].append((ln.dst, ln.weight))
        adj[ln.dst].append((ln.src, ln.weight))
    d = [0.0] * N
    for root in list(anchors) + list(range(1, N + 1)):
        if d[root - 1]:
            continue
        d[root - 1] = 1.0
        queue = deque([root])
        while queue:
            u = queue.popleft()
            for v, w in adj[u]:
                if not d[v - 1]:
                    d[v - 1] = d[u - 1] * np.sign(w)
                    queue.append(v)
    return d


def analyse(N: int, links: Sequence[Link]) -> SignedGraph:
    """Check Assumption 1 and structural balance (Definition 1); build Laplacians and mu.

    Raises
    ------
    GraphError
        naming the offending link, the negative cycle or the unreachable agents.
    """
    A = np.zeros((N, N))
    g = np.zeros(N)
    pin_sign = np.zeros(N)
    seen: set[tuple[int, int]] = set()
    in_links: list[list[tuple[int, float]]] = [[] for _ in range(N)]
    for ln in links:
        if not (0 <= ln.src <= N and 1 <= ln.dst <= N):
            raise GraphError(
                f"link {ln.src} -> {ln.dst}: nodes must be 0 (leader) .. {N}, "
                f"and the leader receives nothing"
            )
        if ln.src == ln.dst:
            raise GraphError(f"link {ln.src} -> {ln.dst}: self-loops are not allowed")
        if ln.weight == 0.0 or not np.isfinite(ln.weight):
            raise GraphError(f"link {ln.src} -> {ln.dst}: weight must be finite and non-zero")
        if (ln.src, ln.dst) in seen:
            raise GraphError(f"link {ln.src} -> {ln.dst}: given twice (Assumption 1)")
        seen.add((ln.src, ln.dst))
        if ln.src == 0:
            g[ln.dst - 1] = abs(ln.weight)
            pin_sign[ln.dst - 1] = np.sign(ln.weight)
        else:
            A[ln.dst - 1, ln.src - 1] = ln.weight
            in_links[ln.dst - 1].append((ln.src, float(ln.weight)))

    # Directed spanning tree rooted at the leader (Assumption 1).
    out: dict[int, list[int]] = {i: [] for i in range(N + 1)}
    for ln in links:
        out[ln.src].append(ln.dst)
    reach = {0}
    queue = deque([0])
    while queue:
        u = queue.popleft()
        for v in out[u]:
            if v not in reach:
                reach.add(v)
                queue.append(v)
    missing = sorted(set(range(1, N + 1)) - reach)
    if missing:
        raise GraphError(
            "no directed spanning tree rooted at the leader (Assumption 1): "
            f"agents {missing} cannot be reached from node 0"
        )

    # Structural balance: 2-colour the undirected augmented graph with sign constraints.
    adj: dict[int, list[tuple[int, float]]] = {i: [] for i in range(N + 1)}
    for ln in links:
        adj[ln.src].append((ln.dst, ln.weight))
        adj[ln.dst].append((ln.src, ln.weight))
    gauge = {0: 1.0}
    parent: dict[int, int] = {0: -1}
    queue = deque([0])
    while queue:
        u = queue.popleft()
        for v, w in adj[u]:
            want = gauge[u] * float(np.sign(w))
            if v not in gauge:
                gauge[v] = want
                parent[v] = u
                queue.append(v)
            elif gauge[v] != want:
                cycle = _cycle(parent, u, v)
                raise GraphError(
                    "signed graph is not structurally balanced (Definition 1): the cycle "
                    + " - ".join(str(c) for c in cycle)
                    + " has a negative sign product"
                )
    d = np.array([gauge[i] for i in range(1, N + 1)])
    Ls = np.diag(np.abs(A).sum(axis=1)) - A
    Lbar = Ls + np.diag(g)
    mu = 1.0 / np.diag(Lbar)
    groups = (
        tuple(i for i in range(N + 1) if gauge[i] > 0),
        tuple(i for i in range(N + 1) if gauge[i] < 0),
    )
    for arr in (A, g, d, Ls, Lbar, mu):
        arr.setflags(write=False)
    return SignedGraph(
        N=N,
        A=A,
        g=g,
        d=d,
        Ls=Ls,
        Lbar=Lbar,
        mu=mu,
        in_links=tuple(tuple(lst) for lst in in_links),
        groups=groups,
    )


def _cycle(parent: dict[int, int], u: int, v: int) -> list[int]:
    """The cycle closed by the non-tree edge u - v in the BFS tree ``parent``."""
    pu = [u]
    while parent[pu[-1]] != -1:
        pu.append(parent[pu[-1]])
    pv = [v]
    while parent[pv[-1]] != -1:
        pv.append(parent[pv[-1]])
    common = set(pu) & set(pv)
    a = []
    for x in pu:
        a.append(x)
        if x in common:
            break
    lca = a[-1]
    b = []
    for x in pv:
        if x == lca:
            break
        b.append(x)
    return a + b[::-1] + [u]

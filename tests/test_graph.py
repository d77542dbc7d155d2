"""Signed-graph analysis on hand-worked small graphs."""

from __future__ import annotations

import numpy as np
import pytest
from bipform.agents.control.graph import GraphError, analyse, links_from_laplacian
from bipform.agents.control.model import Link

PAPER_LBAR = [
    [2, 0, 0, 1, 0, 0],
    [-1, 1, 0, 0, 0, 0],
    [-1, -1, 2, 0, 0, 0],
    [0, 0, 0, 1, 0, 0],
    [0, 0, 1, -1, 3, -1],
    [0, 0, 0, -1, 0, 1],
]


def test_paper_graph_gauge_groups_mu():
    g = analyse(6, links_from_laplacian(PAPER_LBAR, [1, 4]))
    assert g.d.tolist() == [1, 1, 1, -1, -1, -1]
    assert g.g.tolist() == [1, 0, 0, 1, 0, 0]
    assert np.allclose(g.mu, [1 / 2, 1, 1 / 2, 1, 1 / 3, 1])
    assert np.array_equal(g.Lbar, np.array(PAPER_LBAR, dtype=float))
    assert g.groups == ((0, 1, 2, 3), (4, 5, 6))
    # a_ij = -Lbar_ij: a_14 = a_53 = -1, a_21 = a_31 = a_32 = a_54 = a_56 = a_64 = +1
    assert g.A[0, 3] == -1 and g.A[4, 2] == -1
    for i, j in [(2, 1), (3, 1), (3, 2), (5, 4), (5, 6), (6, 4)]:
        assert g.A[i - 1, j - 1] == 1


def test_hand_worked_chain_with_negative_link():
    # 0 -> 1 (+2), 1 -> 2 (-1), 2 -> 3 (+0.5), 3 -> 2 (+0.5): a cycle 2 <-> 3, balanced
    links = [Link(0, 1, 2.0), Link(1, 2, -1.0), Link(2, 3, 0.5), Link(3, 2, 0.5)]
    g = analyse(3, links)
    assert g.d.tolist() == [1, -1, -1]
    assert g.g.tolist() == [2, 0, 0]
    # Ls = diag(sum |a_ij|) - A
    assert np.array_equal(g.Ls, np.array([[0, 0, 0], [1, 1.5, -0.5], [0, -0.5, 0.5]]))
    assert np.allclose(g.mu, [1 / 2, 1 / 1.5, 1 / 0.5])
    assert g.in_links[1] == ((1, -1.0), (3, 0.5))


def test_negatively_pinned_agent_is_in_the_other_group():
    g = analyse(2, [Link(0, 1, -1.0), Link(1, 2, 1.0)])
    assert g.d.tolist() == [-1, -1]
    assert g.groups == ((0,), (1, 2))


def test_unbalanced_graph_names_a_negative_cycle():
    # triangle 1 -> 2 (+), 2 -> 3 (+), 3 -> 1 (-): sign product negative
    links = [Link(0, 1, 1.0), Link(1, 2, 1.0), Link(2, 3, 1.0), Link(3, 1, -1.0)]
    with pytest.raises(GraphError, match="not structurally balanced") as ei:
        analyse(3, links)
    msg = str(ei.value)
    for node in ("1", "2", "3"):
        assert node in msg.split("cycle")[1]


def test_no_spanning_tree_names_unreachable_agents():
    links = [Link(0, 1, 1.0), Link(1, 2, 1.0), Link(4, 3, 1.0), Link(3, 4, 1.0)]
    with pytest.raises(GraphError, match=r"agents \[3, 4\] cannot be reached"):
        analyse(4, links)


def test_duplicate_and_self_links_rejected():
    with pytest.raises(GraphError, match="given twice"):
        analyse(2, [Link(0, 1, 1.0), Link(1, 2, 1.0), Link(1, 2, 2.0)])
    with pytest.raises(GraphError, match="self-loop"):
        analyse(1, [Link(0, 1, 1.0), Link(1, 1, 1.0)])


def test_explicit_pin_signs_override_gauge():
    links = links_from_laplacian([[1.0]], [1], pin_signs=[-1.0])
    assert links == (Link(0, 1, -1.0),)

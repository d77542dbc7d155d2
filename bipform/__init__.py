"""bipform: distributed bipartite output formation control as a real co-simulation.

Subpackages:

- :mod:`bipform.agents` -- control mathematics (graph, design, laws, reference
  simulation) and the Zenoh controller peer runtime;
- :mod:`bipform.fmus` -- the generic LTI plant FMU sources and the builder;
- :mod:`bipform.orchestrator` -- scenario loading, lock-step master, MCAP log,
  verification and the ``bipform`` command line.
"""

__version__ = "0.1.0"
__all__ = ["__version__"]

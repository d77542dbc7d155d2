"""bipform.agents.peer."""

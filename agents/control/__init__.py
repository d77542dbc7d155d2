"""bipform.agents.control."""

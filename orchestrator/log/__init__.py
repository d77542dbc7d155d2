"""bipform.orchestrator.log."""

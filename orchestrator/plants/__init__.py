"""bipform.orchestrator.plants."""

"""bipform.orchestrator.transports."""

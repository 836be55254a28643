"""``fl.execution: flower``: the ServerApp, the ClientApp, their record, and the launch."""

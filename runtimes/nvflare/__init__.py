"""``fl.execution: nvflare``: the controller, the Client API script, and the launch."""

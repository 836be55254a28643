"""ServerApp: FedAvg over one float32 array of ``num-params`` elements, training only.

It appends its own timing to ``timing-file`` as JSON lines (``flwr run`` returns before
the run ends, and the ServerApp's logs arrive late): ``start`` on entry, ``ready`` once
the initial arrays exist, ``round`` with the round number each time a round's
aggregate is in (``evaluate_fn`` runs before round 1, as round 0, and after each
round), and ``done``.
"""

from __future__ import annotations

import json
import time

import numpy as np
from flwr.app import ArrayRecord, Context, MetricRecord
from flwr.serverapp import Grid, ServerApp
from flwr.serverapp.strategy import FedAvg

app = ServerApp()


def _stamp(path: str, event: str, **fields: int) -> None:
    with open(path, "a") as f:
        f.write(json.dumps({"event": event, "t": time.time(), **fields}) + "\n")


@app.main()
def main(grid: Grid, context: Context) -> None:
    num_params = int(context.run_config["num-params"])
    rounds = int(context.run_config["num-rounds"])
    out = str(context.run_config["timing-file"])
    _stamp(out, "start")
    # Random values: nothing on either side can shortcut a constant array.
    model = np.random.default_rng(0).standard_normal(num_params, dtype=np.float32)
    arrays = ArrayRecord([model])
    del model
    _stamp(out, "ready")

    def stamp_round(server_round: int, _arrays: ArrayRecord) -> MetricRecord | None:
        _stamp(out, "round", round=server_round)
        return None

    # Training rounds only (no federated evaluation), as dvla's bench federation runs.
    strategy = FedAvg(fraction_train=1.0, fraction_evaluate=0.0, min_available_nodes=2)
    strategy.start(grid=grid, initial_arrays=arrays, num_rounds=rounds, evaluate_fn=stamp_round)
    _stamp(out, "done")

"""ClientApp that trains instantly: it returns the arrays it received, each element moved
by a step unique to its node.

The change must touch every chunk and differ between nodes: Flower stores arrays as
content-addressed 5 MiB chunks and a node uploads only the chunks the SuperLink lacks,
so an unchanged reply (or two nodes' identical replies) would skip the upload that a
real training step pays for.
"""

from __future__ import annotations

import numpy as np
from flwr.app import ArrayRecord, Context, Message, MetricRecord, RecordDict
from flwr.clientapp import ClientApp

app = ClientApp()


@app.train()
def train(msg: Message, context: Context) -> Message:
    step = np.float32(1e-3 * (1 + int(context.node_config["partition-id"])))
    arrays = msg.content["arrays"].to_numpy_ndarrays(keep_input=False)
    for a in arrays:
        a += step
    content = RecordDict(
        {"arrays": ArrayRecord(arrays), "metrics": MetricRecord({"num-examples": 1})}
    )
    return Message(content=content, reply_to=msg)

"""A transport-only Flower app: FedAvg over float32 arrays, clients that train instantly."""

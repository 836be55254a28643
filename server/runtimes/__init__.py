"""Server halves of the runtime adapters: Flower ServerApp, NVFlare controller."""

"""Site halves of the runtime adapters: Flower ClientApp, NVFlare client script."""

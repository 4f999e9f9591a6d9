"""The algorithms: VIP, its baselines, their shared parts and the registry."""

"""Estimation and the service: the pure pipeline from device samples to poses, the physical
simulation, the asyncio daemon, the zenoh publisher, the configuration, the CLI and the evaluation."""

__version__ = "0.1.0"

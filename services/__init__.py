"""Koi's services: sim, guidance, policy, and the shared runtime they stand on.

Each service is a thin shell of Zenoh I/O around a pure core (no I/O) that the batched training
environment, replay and analysis call too.
"""

__version__ = "0.1.0"

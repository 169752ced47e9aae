"""The PX4-like MAVLink peer for tests and demos (``python -m px4_bridge.peer``).

Modules: ``vehicle.py`` (:class:`Px4Peer`: commander, parameters, setpoints, the main loop),
``control.py`` (PX4-like attitude / rate / position loops), ``link.py`` (the UDP endpoint
with faults), ``plant.py`` (the evaluation plant on a flat ground), ``telemetry.py`` (what
is streamed and how often), ``__main__.py`` (the command line).
"""
from .vehicle import EST_PERIOD, SIH_HOME, Px4Peer

__all__ = ["Px4Peer", "EST_PERIOD", "SIH_HOME"]

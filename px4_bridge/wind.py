"""The tasks' wind on PX4 SITL: a streamed wrench that the package's SIH patch applies.

PX4 v1.16's SIH has no wind. The package's SITL patch (``sitl_patches/px4-v1.16.0-sih-wind.patch``)
adds two things to SIH's multicopter:

* ``SIH_WIND_N`` / ``SIH_WIND_E`` (m/s): a steady wind; SIH's linear drag ``SIH_KDV`` then acts
  on the air-relative velocity, as in later PX4 releases. With ``SIH_KDV`` = 1 N/(m/s) a wind of
  w m/s pushes with w N.
* a streamed wrench: a ``DEBUG_FLOAT_ARRAY`` named ``MT_WIND`` (array id :data:`ARRAY_ID`) whose
  ``data[0:3]`` is a force in world NED (N), ``data[3:6]`` a torque in body FRD (N·m) and
  ``data[6]`` how long SIH may hold it (s, at most 1). SIH adds it to its forces while the last
  sample is younger than its hold, so a bridge that stops sending (done, killed, link lost)
  leaves calm air after one hold; a force is capped at twice the weight, a torque at 1 N·m.

:class:`WindStream` sends the task's own disturbance sequence ``tasks.dist`` (``d_f`` N world
NED, ``d_τ`` N·m body FRD, the same that the ``sim`` backend applies, so constant wind, gusts
and turbulence arrive as the tasks define them, torque included) once per control tick of a
task, from the OFFBOARD loop. It is an open-loop disturbance: the controller never reads it.

Whether the vehicle can apply it is asked, not assumed: :func:`vehicle_has_wind` reads
``SIH_WIND_N``; a PX4 without the patch (or real hardware) answers nothing, and the flight is
reported with ``wind_applied: false``.
"""
from __future__ import annotations

import logging
from typing import Optional

import numpy as np

from .link import LinkError, MavLink
from .params import ParamError

log = logging.getLogger(__name__)

NAME = "MT_WIND"
ARRAY_ID = 0x5744   # "WD"
ARRAY_SIZE = 58     # DEBUG_FLOAT_ARRAY.data
PROBE_PARAM = "SIH_WIND_N"


def vehicle_has_wind(params) -> bool:
    """Whether the vehicle knows ``SIH_WIND_N`` (the package's SIH wind patch is built in);
    ``params`` a :class:`~px4_bridge.params.ParamClient` (its read times out and retries)."""
    try:
        params.get(PROBE_PARAM)
        return True
    except (ParamError, LinkError):
        return False


def wind_packet(wrench, hold_s: float) -> list:
    """``DEBUG_FLOAT_ARRAY.data`` for one wrench sample ``[d_f N world NED, d_τ N·m body FRD]``."""
    w = np.asarray(wrench, dtype=np.float64).reshape(-1)
    if w.shape != (6,) or not np.isfinite(w).all():
        raise ValueError(f"wind wrench must be 6 finite numbers [N N N N·m N·m N·m], got {w}")
    if not 0.0 < hold_s <= 1.0:
        raise ValueError(f"wind hold must lie in (0, 1] s, got {hold_s}")
    data = [0.0] * ARRAY_SIZE
    data[:6] = [float(x) for x in w]
    data[6] = float(hold_s)
    return data


class WindStream:
    """Sends one wrench sample per call (the OFFBOARD loop calls it once per task tick).

    ``hold_s`` (vehicle s) is how long SIH keeps a sample: a few control periods, so one lost
    packet changes nothing and a stopped bridge stops the wind within ``hold_s``."""

    def __init__(self, link: MavLink, dt: float, hold_periods: int = 4):
        if hold_periods < 1:
            raise ValueError(f"WindStream.hold_periods must be >= 1, got {hold_periods}")
        self.link = link
        self.hold_s = min(1.0, hold_periods * float(dt))
        self.sent = 0
        self.peak_force = 0.0   # N, largest |d_f| sent

    def send(self, wrench) -> None:
        data = wind_packet(wrench, self.hold_s)
        self.link.send("debug_float_array", int(self.link.clock.now() * 1e6) & 0xFFFFFFFFFFFFFFFF,
                       NAME.encode(), ARRAY_ID, data)
        self.sent += 1
        self.peak_force = max(self.peak_force, float(np.linalg.norm(data[:3])))

    def calm(self) -> None:
        """One zero sample, so SIH's wind ends now rather than after the hold."""
        self.send(np.zeros(6))


def make_wind_stream(link: MavLink, params, dt: float, requested: bool, enabled: bool) -> Optional[WindStream]:
    """A :class:`WindStream` when the tasks have wind, the config allows it and the vehicle can
    apply it; else None (with the reason logged)."""
    if not requested:
        return None
    if not enabled:
        log.info("px4: the tasks' wind is not applied (backend.wind=false)")
        return None
    if not vehicle_has_wind(params):
        log.warning("px4: the vehicle has no %s (not the package's patched SIH): the tasks' wind cannot be "
                    "applied; flown in calm air", PROBE_PARAM)
        return None
    return WindStream(link, dt)

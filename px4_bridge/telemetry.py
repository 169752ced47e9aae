"""PX4 telemetry messages -> the package's state convention (``metatune_torch.layout``).

A :class:`StateSample` is one full rigid-body state: position and velocity in world NED
(m, m/s), attitude ``R`` body FRD -> world NED, body rate in FRD (rad/s), with the vehicle
time it was valid at and the bridge-clock time it arrived. Sources:

* ``ODOMETRY`` (331): PX4's EKF output in one message. PX4 v1.14+ sends the velocity in
  ``child_frame_id = MAV_FRAME_LOCAL_NED``; older releases sent it in ``MAV_FRAME_BODY_FRD``,
  which is rotated to the world here.
* ``LOCAL_POSITION_NED`` (32) + ``ATTITUDE_QUATERNION`` (31): the same estimate split in two
  (used when ODOMETRY is not streamed); the sample takes the newer of the two times.
* ``HIL_STATE_QUATERNION`` (115): SIH's ground truth, geodetic, projected onto the local
  NED plane of PX4's estimator origin (``GPS_GLOBAL_ORIGIN``) or aligned to the estimate.
"""
from __future__ import annotations

import collections
import math
from dataclasses import dataclass, replace
from typing import Optional

import numpy as np

from .convert import LocalProjection, quat_to_R

MAV_FRAME_LOCAL_NED, MAV_FRAME_BODY_FRD, MAV_FRAME_LOCAL_FRD, MAV_FRAME_BODY_NED = 1, 12, 20, 8


@dataclass(frozen=True)
class StateSample:
    """One state (units and frames in the module docstring)."""

    t_vehicle: float   # s, vehicle time the state refers to
    t_rx: float        # s, bridge clock at arrival
    p: np.ndarray      # (3,) m, world NED
    v: np.ndarray      # (3,) m/s, world NED
    R: np.ndarray      # (3, 3) body FRD -> world NED
    W: np.ndarray      # (3,) rad/s, body FRD
    source: str

    def x(self) -> np.ndarray:
        """The rigid-body state (18,) in ``layout.py``'s order: p, v, R row-major, W (the
        plant state's first ``X_BODY_DIM`` entries; PX4 reports no actuator state)."""
        return np.concatenate((self.p, self.v, self.R.reshape(9), self.W))

    def y(self) -> np.ndarray:
        """Measurement layout (15,): p, R row-major, W."""
        return np.concatenate((self.p, self.R.reshape(9), self.W))

    def extrapolated(self, t_now: float, max_age: float = 0.05, age: Optional[float] = None) -> "StateSample":
        """The state ``min(age, max_age)`` s later at constant v and Ω, so a sample that is
        one telemetry period old does not read as a step to the ESO; ``age`` defaults to
        ``t_now − t_rx`` (see :class:`SampleAge` for an age that also counts late delivery)."""
        age = min(max(t_now - self.t_rx if age is None else age, 0.0), max_age)
        if age == 0.0:
            return self
        return replace(self, p=self.p + self.v * age, R=self.R @ exp_so3(self.W * age),
                       t_vehicle=self.t_vehicle + age, t_rx=self.t_rx + age)


class SampleAge:
    """How old a sample really is when it is used, on the bridge clock.

    ``t_rx − t_vehicle`` is the bridge clock's offset from the vehicle's plus the sample's
    delivery delay. Its running minimum over the last ``window`` s (monotone deque) is the
    offset plus the shortest delay seen: a sample delivered later than that (a burst after a
    stall of PX4, the link or this process) is known to be old by how much later, which
    ``t_now − t_rx`` alone cannot tell. The constant part of the delay (EKF output latency)
    is not observable from timestamps and is not counted.

    The window is short because the two clocks drift: measured on a real PX4 SITL (SIH,
    speed factor 1, loaded 2-core host) the vehicle clock ran 1.9 % slow, 19 ms/s, so a 2 s
    window read every sample as up to 38 ms old and the ESO coasted on 90–95 % of the
    ticks. With ``window`` = 0.2 s a drift of that size is at most 4 ms of apparent age,
    while a stall (tens of ms, then a burst) still stands out against the samples before it."""

    def __init__(self, window: float = 0.2):
        if not window > 0:
            raise ValueError(f"SampleAge.window must be > 0 s, got {window}")
        self.window = float(window)
        self._q = collections.deque()   # (t_rx, offset), offsets increasing
        self._last = None

    def update(self, sample: "StateSample"):
        """Account for ``sample`` (once per sample; repeats are ignored)."""
        key = (sample.t_vehicle, sample.t_rx)
        if key == self._last:
            return
        self._last = key
        off = sample.t_rx - sample.t_vehicle
        q = self._q
        while q and q[-1][1] >= off:
            q.pop()
        q.append((sample.t_rx, off))
        while q[0][0] < sample.t_rx - self.window:
            q.popleft()

    @property
    def offset(self) -> float:
        """Bridge minus vehicle clock by the fastest delivery of the window, s (0 before any)."""
        return self._q[0][1] if self._q else 0.0

    def age(self, sample: "StateSample", t_now: float) -> float:
        """Seconds from the moment ``sample`` would have arrived with the shortest delay
        seen to ``t_now`` (``t_now − t_rx`` before any sample was accounted)."""
        if not self._q:
            return t_now - sample.t_rx
        return t_now - (sample.t_vehicle + self._q[0][1])


def exp_so3(phi: np.ndarray) -> np.ndarray:
    """exp(φ^) for a rotation vector φ (rad), exact (Rodrigues; second order near 0)."""
    th = float(np.linalg.norm(phi))
    K = np.array([[0.0, -phi[2], phi[1]], [phi[2], 0.0, -phi[0]], [-phi[1], phi[0], 0.0]])
    if th < 1e-8:
        return np.eye(3) + K + 0.5 * K @ K
    return np.eye(3) + math.sin(th) / th * K + (1 - math.cos(th)) / th ** 2 * K @ K


def from_odometry(m, t_rx: float) -> StateSample:
    R = quat_to_R(m.q)
    v = np.array([m.vx, m.vy, m.vz], dtype=np.float64)
    if m.child_frame_id in (MAV_FRAME_BODY_FRD, MAV_FRAME_BODY_NED):
        v = R @ v
    return StateSample(m.time_usec * 1e-6, t_rx, np.array([m.x, m.y, m.z], dtype=np.float64), v, R,
                       np.array([m.rollspeed, m.pitchspeed, m.yawspeed], dtype=np.float64), "odometry")


def from_lpn_att(lpn, att, t_rx: float) -> StateSample:
    return StateSample(max(lpn.time_boot_ms, att.time_boot_ms) * 1e-3, t_rx,
                       np.array([lpn.x, lpn.y, lpn.z], dtype=np.float64),
                       np.array([lpn.vx, lpn.vy, lpn.vz], dtype=np.float64),
                       quat_to_R([att.q1, att.q2, att.q3, att.q4]),
                       np.array([att.rollspeed, att.pitchspeed, att.yawspeed], dtype=np.float64), "lpn+att")


class TruthFrame:
    """Maps HIL_STATE_QUATERNION's geodetic position into the estimator's local NED frame.

    ``set_origin`` uses PX4's estimator origin (GPS_GLOBAL_ORIGIN, the ideal case);
    ``align`` is the fallback when no origin is reported: it takes the truth sample's own
    position as reference and shifts it onto the estimate at that instant (so the
    estimate's error at alignment time reads as zero; log that it was used).
    """

    def __init__(self):
        self.proj, self.offset, self.how = None, np.zeros(3), None

    @property
    def ready(self) -> bool:
        return self.proj is not None

    def set_origin(self, lat_deg: float, lon_deg: float, alt_m: float):
        self.proj, self.offset, self.how = LocalProjection(lat_deg, lon_deg, alt_m), np.zeros(3), "gps_global_origin"

    def align(self, hil, estimate_p: np.ndarray):
        self.proj = LocalProjection(hil.lat * 1e-7, hil.lon * 1e-7, hil.alt * 1e-3)
        self.offset, self.how = np.asarray(estimate_p, dtype=np.float64).copy(), "aligned_to_estimate"

    def sample(self, hil, t_rx: float) -> StateSample:
        p = self.proj.to_ned(hil.lat * 1e-7, hil.lon * 1e-7, hil.alt * 1e-3) + self.offset
        return StateSample(hil.time_usec * 1e-6, t_rx, p,
                           np.array([hil.vx, hil.vy, hil.vz], dtype=np.float64) * 0.01,
                           quat_to_R(hil.attitude_quaternion),
                           np.array([hil.rollspeed, hil.pitchspeed, hil.yawspeed], dtype=np.float64), "hil_state")

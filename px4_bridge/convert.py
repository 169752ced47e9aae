"""Conversions at the MAVLink boundary, in plain numpy (one vehicle, float64).

Frames follow the package (``metatune_torch.layout``): world NED, body FRD, ``R`` maps body
to world and is stored row-major. PX4 uses the same frames, so only the attitude changes
form: MAVLink quaternions are ``(w, x, y, z)`` Hamilton, body -> world (``v_w = q v_b q*``).
Geodetic positions are projected to the local NED plane like PX4's ``MapProjection``
(azimuthal equidistant about a reference point, sphere of radius 6 371 000 m).
"""
from __future__ import annotations

import math

import numpy as np

EARTH_RADIUS = 6371000.0  # m, PX4's CONSTANTS_RADIUS_OF_EARTH


def quat_to_R(q) -> np.ndarray:
    """``(w, x, y, z)`` -> ``R`` (3, 3), body -> world; the quaternion is normalised first."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / max(float(np.linalg.norm(q)), 1e-12)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def R_to_quat(R) -> np.ndarray:
    """``R`` (3, 3) or (9,) row-major -> unit ``(w, x, y, z)`` with ``w >= 0`` (Shepperd's method,
    branch on the largest diagonal term so no square root of a small number is taken)."""
    M = np.asarray(R, dtype=np.float64).reshape(3, 3)
    tr = M[0, 0] + M[1, 1] + M[2, 2]
    if tr > 0:
        s = 2.0 * math.sqrt(1.0 + tr)
        q = [0.25 * s, (M[2, 1] - M[1, 2]) / s, (M[0, 2] - M[2, 0]) / s, (M[1, 0] - M[0, 1]) / s]
    elif M[0, 0] > M[1, 1] and M[0, 0] > M[2, 2]:
        s = 2.0 * math.sqrt(1.0 + M[0, 0] - M[1, 1] - M[2, 2])
        q = [(M[2, 1] - M[1, 2]) / s, 0.25 * s, (M[0, 1] + M[1, 0]) / s, (M[0, 2] + M[2, 0]) / s]
    elif M[1, 1] > M[2, 2]:
        s = 2.0 * math.sqrt(1.0 + M[1, 1] - M[0, 0] - M[2, 2])
        q = [(M[0, 2] - M[2, 0]) / s, (M[0, 1] + M[1, 0]) / s, 0.25 * s, (M[1, 2] + M[2, 1]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + M[2, 2] - M[0, 0] - M[1, 1])
        q = [(M[1, 0] - M[0, 1]) / s, (M[0, 2] + M[2, 0]) / s, (M[1, 2] + M[2, 1]) / s, 0.25 * s]
    q = np.asarray(q)
    q /= np.linalg.norm(q)
    return -q if q[0] < 0 else q


def euler_from_R(R) -> tuple:
    """Roll, pitch, yaw (rad), Tait-Bryan ZYX as in MAVLink ATTITUDE."""
    M = np.asarray(R, dtype=np.float64).reshape(3, 3)
    pitch = math.asin(max(-1.0, min(1.0, -M[2, 0])))
    return math.atan2(M[2, 1], M[2, 2]), pitch, math.atan2(M[1, 0], M[0, 0])


def yaw_from_R(R) -> float:
    M = np.asarray(R, dtype=np.float64).reshape(3, 3)
    return math.atan2(M[1, 0], M[0, 0])


def R_from_yaw(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class LocalProjection:
    """Geodetic <-> local NED about a reference (lat0, lon0 in degrees, alt0 in m AMSL)."""

    def __init__(self, lat0_deg: float, lon0_deg: float, alt0_m: float):
        self.lat0, self.lon0 = math.radians(lat0_deg), math.radians(lon0_deg)
        self.alt0 = float(alt0_m)
        self._sin0, self._cos0 = math.sin(self.lat0), math.cos(self.lat0)

    def to_ned(self, lat_deg: float, lon_deg: float, alt_m: float) -> np.ndarray:
        lat, lon = math.radians(lat_deg), math.radians(lon_deg)
        sl, cl = math.sin(lat), math.cos(lat)
        cdl = math.cos(lon - self.lon0)
        arg = max(-1.0, min(1.0, self._sin0 * sl + self._cos0 * cl * cdl))
        c = math.acos(arg)
        k = 1.0 if abs(c) < 1e-12 else c / math.sin(c)
        n = k * (self._cos0 * sl - self._sin0 * cl * cdl) * EARTH_RADIUS
        e = k * cl * math.sin(lon - self.lon0) * EARTH_RADIUS
        return np.array([n, e, -(alt_m - self.alt0)])

    def to_geodetic(self, ned) -> tuple:
        """``(lat_deg, lon_deg, alt_m)`` of a local NED point (m)."""
        x, y = float(ned[0]) / EARTH_RADIUS, float(ned[1]) / EARTH_RADIUS
        c = math.hypot(x, y)
        if c < 1e-15:
            lat, lon = self.lat0, self.lon0
        else:
            sc, cc = math.sin(c), math.cos(c)
            lat = math.asin(cc * self._sin0 + x * sc * self._cos0 / c)
            lon = self.lon0 + math.atan2(y * sc, c * self._cos0 * cc - x * self._sin0 * sc)
        return math.degrees(lat), math.degrees(lon), self.alt0 - float(ned[2])

"""What the test peer streams: one builder per telemetry message, in PX4's units and frames.

Default rates are PX4 v1.16's on its offboard link (DESIGN.md §8), changeable with
MAV_CMD_SET_MESSAGE_INTERVAL; ODOMETRY is capped at the EKF's 125 Hz output rate. The
estimate (``peer.est``: vehicle time, p, v, R, Ω) feeds ATTITUDE, ATTITUDE_QUATERNION,
LOCAL_POSITION_NED and ODOMETRY (velocity in MAV_FRAME_LOCAL_NED, as v1.14+);
HIL_STATE_QUATERNION is the plant's true state, geodetic about the home position (SIH's
ground truth), GPS_GLOBAL_ORIGIN the estimator's origin (= home).
"""
from __future__ import annotations

import math

import numpy as np

from .. import px4
from ..convert import R_to_quat, euler_from_R
from .link import mavlink as M

DEFAULT_RATES = {"HEARTBEAT": 1.0, "ATTITUDE": 100.0, "ATTITUDE_QUATERNION": 50.0, "LOCAL_POSITION_NED": 30.0,
                 "ODOMETRY": 30.0, "EXTENDED_SYS_STATE": 5.0, "ATTITUDE_TARGET": 10.0,
                 "HIL_STATE_QUATERNION": 0.0, "GPS_GLOBAL_ORIGIN": 0.0}
MAX_RATES = {"ODOMETRY": 125.0}
MSG_NAMES = {0: "HEARTBEAT", 30: "ATTITUDE", 31: "ATTITUDE_QUATERNION", 32: "LOCAL_POSITION_NED",
             49: "GPS_GLOBAL_ORIGIN", 83: "ATTITUDE_TARGET", 115: "HIL_STATE_QUATERNION",
             245: "EXTENDED_SYS_STATE", 331: "ODOMETRY"}
NAN21 = [float("nan")] * 21


def emit(peer, name: str):
    """Send telemetry message ``name`` for ``peer`` (a ``vehicle.Px4Peer``) now."""
    t, est = peer.t, peer.est
    ms = int(t * 1e3)
    if name == "HEARTBEAT":
        base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (M.MAV_MODE_FLAG_SAFETY_ARMED if peer.armed else 0)
        peer._send("heartbeat", M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, base, px4.pack_custom_mode(*peer.mode),
                   M.MAV_STATE_ACTIVE if peer.armed else M.MAV_STATE_STANDBY)
    elif name == "EXTENDED_SYS_STATE":
        ls = M.MAV_LANDED_STATE_ON_GROUND if peer.landed else (
            M.MAV_LANDED_STATE_LANDING if peer.mode_name == "AUTO.LAND" else M.MAV_LANDED_STATE_IN_AIR)
        peer._send("extended_sys_state", 0, ls)
    elif name == "GPS_GLOBAL_ORIGIN":
        lat, lon = math.degrees(peer.home.lat0), math.degrees(peer.home.lon0)
        peer._send("gps_global_origin", int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(peer.home.alt0 * 1e3)),
                   int(t * 1e6))
    elif name == "HIL_STATE_QUATERNION":
        x = peer.plant.state
        lat, lon, alt = peer.home.to_geodetic(x[0:3])
        vel = np.clip(np.round(x[3:6] * 100), -32767, 32767).astype(int)
        peer._send("hil_state_quaternion", int(t * 1e6), list(R_to_quat(x[6:15])), *map(float, x[15:18]),
                   int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1e3)), *map(int, vel), 0, 0, 0, 0, 0)
    elif name == "ATTITUDE_TARGET":
        q, rates, thrust, tm = peer.target
        peer._send("attitude_target", ms, tm, list(map(float, q)), *map(float, rates), float(thrust))
    elif est is not None:
        tv, p, v, R, W = est
        if name == "ATTITUDE":
            peer._send("attitude", int(tv * 1e3), *euler_from_R(R), *map(float, W))
        elif name == "ATTITUDE_QUATERNION":
            peer._send("attitude_quaternion", int(tv * 1e3), *map(float, R_to_quat(R)), *map(float, W))
        elif name == "LOCAL_POSITION_NED":
            peer._send("local_position_ned", int(tv * 1e3), *map(float, p), *map(float, v))
        elif name == "ODOMETRY":
            peer._send("odometry", int(tv * 1e6), M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_LOCAL_NED, *map(float, p),
                       list(map(float, R_to_quat(R))), *map(float, v), *map(float, W), NAN21, NAN21, 0,
                       M.MAV_ESTIMATOR_TYPE_AUTOPILOT, 100)

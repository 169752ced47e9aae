"""What the test peer streams: one builder per telemetry message, in PX4's units and frames.

Default rates are PX4 v1.16's on its offboard link (DESIGN.md §8), changeable with
MAV_CMD_SET_MESSAGE_INTERVAL; ODOMETRY is capped at the EKF's 125 Hz output rate.

PX4's volume (``PX4_STREAMS``, on unless ``Px4Peer(px4_streams=False)``): SITL's offboard
link (``ROMFS/px4fmu_common/init.d-posix/px4-rc.mavlink``: ``mavlink start -u 14580 -m
onboard -o 14540``) runs ``Mavlink::configure_streams_to_default`` in MAVLINK_MODE_ONBOARD
(``src/modules/mavlink/mavlink_main.cpp``, v1.16.0 line 1481); of its ~60 streams, those for
which SIH publishes data are modelled at their default rates: TIMESYNC 10, HIGHRES_IMU 50,
ALTITUDE 10, GLOBAL_POSITION_INT 50, GPS_RAW_INT 10 (on each GPS sample), POSITION_TARGET_LOCAL_NED
10, SERVO_OUTPUT_RAW 10, VFR_HUD 10, SYS_STATUS 5, ESTIMATOR_STATUS / GPS_GLOBAL_ORIGIN /
PING / SCALED_PRESSURE / SYSTEM_TIME / LINK_NODE_STATUS 1, BATTERY_STATUS / CURRENT_MODE /
HOME_POSITION / VIBRATION 0.5, AVAILABLE_MODES 0.3 Hz. With the 9 types above (ODOMETRY at
the bridge's 100 Hz, HIL_STATE_QUATERNION at 50) that is ~520 messages/s of 28 types, plus
STATUSTEXT, COMMAND_ACK and PARAM_VALUE as they happen: what a real PX4 v1.16 SITL sent (517/s,
29 types). They carry zeros (their contents are not modelled: the bridge does not use them);
CURRENT_MODE, AVAILABLE_MODES and LINK_NODE_STATUS are not in pymavlink's common dialect, so
they go out as raw MAVLink 2 frames with their ids and payload sizes, undecodable for the
companion, as from PX4. The
estimate (``peer.est``: vehicle time, p, v, R, Ω) feeds ATTITUDE, ATTITUDE_QUATERNION,
LOCAL_POSITION_NED and ODOMETRY (velocity in MAV_FRAME_LOCAL_NED, as v1.14+);
HIL_STATE_QUATERNION is the plant's true state, geodetic about the home position (SIH's
ground truth), GPS_GLOBAL_ORIGIN the estimator's origin (= home). DEBUG_FLOAT_ARRAY is the onboard
module's newest ``mt_state`` (``onboard.py``; only with the module, as PX4 streams it only
once ``debug_array`` has a publisher), each module tick's at most once, as PX4's stream sends
each ``debug_array`` publication once.
"""
from __future__ import annotations

import math

import numpy as np

from .. import px4
from ..convert import R_to_quat, euler_from_R
from .link import mavlink as M

DEFAULT_RATES = {"HEARTBEAT": 1.0, "ATTITUDE": 100.0, "ATTITUDE_QUATERNION": 50.0, "LOCAL_POSITION_NED": 30.0,
                 "ODOMETRY": 30.0, "EXTENDED_SYS_STATE": 5.0, "ATTITUDE_TARGET": 10.0,
                 "HIL_STATE_QUATERNION": 0.0, "GPS_GLOBAL_ORIGIN": 0.0,
                 "DEBUG_FLOAT_ARRAY": 0.0}  # nothing publishes debug_array; with the onboard module 10 Hz (vehicle.py)
# the rest of PX4 v1.16's onboard-mode defaults that SITL SIH fills (module docstring), Hz
PX4_STREAMS = {"TIMESYNC": 10.0, "HIGHRES_IMU": 50.0, "ALTITUDE": 10.0, "GLOBAL_POSITION_INT": 50.0,
               "GPS_RAW_INT": 10.0, "POSITION_TARGET_LOCAL_NED": 10.0, "SERVO_OUTPUT_RAW": 10.0, "VFR_HUD": 10.0,
               "SYS_STATUS": 5.0, "ESTIMATOR_STATUS": 1.0, "GPS_GLOBAL_ORIGIN": 1.0, "PING": 1.0,
               "SCALED_PRESSURE": 1.0, "SYSTEM_TIME": 1.0, "LINK_NODE_STATUS": 1.0, "BATTERY_STATUS": 0.5,
               "CURRENT_MODE": 0.5, "HOME_POSITION": 0.5, "VIBRATION": 0.5, "AVAILABLE_MODES": 0.3}
# not in pymavlink's common dialect: (message id, payload bytes) of PX4's MAVLink 2 frames
RAW_MESSAGES = {"CURRENT_MODE": (436, 9), "AVAILABLE_MODES": (435, 46), "LINK_NODE_STATUS": (8, 36)}
MAX_RATES = {"ODOMETRY": 125.0}
MSG_NAMES = {0: "HEARTBEAT", 30: "ATTITUDE", 31: "ATTITUDE_QUATERNION", 32: "LOCAL_POSITION_NED",
             49: "GPS_GLOBAL_ORIGIN", 83: "ATTITUDE_TARGET", 115: "HIL_STATE_QUATERNION",
             148: "AUTOPILOT_VERSION", 245: "EXTENDED_SYS_STATE", 331: "ODOMETRY", 350: "DEBUG_FLOAT_ARRAY"}
# AUTOPILOT_VERSION as PX4 v1.16.0 answers MAV_CMD_REQUEST_MESSAGE(148): MAVLink 2, float params,
# param/command/mission protocols (the capability bits the bridge could ask about), version 1.16.0 release
AUTOPILOT_CAPABILITIES = (M.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                          | M.MAV_PROTOCOL_CAPABILITY_MISSION_INT | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                          | M.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
                          | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED)
FLIGHT_SW_VERSION = (1 << 24) | (16 << 16) | (0 << 8) | 255  # major.minor.patch, 255 = FIRMWARE_VERSION_TYPE_OFFICIAL
_IDS = {c.msgname: i for i, c in M.mavlink_map.items()}
MSG_NAMES.update({_IDS[n] if n in _IDS else RAW_MESSAGES[n][0]: n for n in PX4_STREAMS})
NAN21 = [float("nan")] * 21


def default_rates(px4_streams: bool = True) -> dict:
    """The peer's rates at boot: PX4's volume (``PX4_STREAMS``) or only the bridge's 9 types."""
    return {**DEFAULT_RATES, **(PX4_STREAMS if px4_streams else {})}


def _zero(ftype: str, n: int):
    if ftype == "char":
        return b""
    v = 0.0 if ftype in ("float", "double") else 0
    return [v] * n if n else v


_TEMPLATES = {}


def filler(name: str):
    """A zero-filled pymavlink message of type ``name`` (built once, re-packed on each send)."""
    msg = _TEMPLATES.get(name)
    if msg is None:
        cls = M.mavlink_map[_IDS[name]]
        # fieldtypes follow fieldnames (the constructor's order), array_lengths the wire order
        n = dict(zip(cls.ordered_fieldnames, cls.array_lengths))
        msg = _TEMPLATES[name] = cls(*[_zero(t, n[f]) for f, t in zip(cls.fieldnames, cls.fieldtypes)])
    return msg


def raw_frame(name: str, seq: int, sysid: int, compid: int) -> bytes:
    """PX4's MAVLink 2 frame of a type pymavlink does not know (zero payload, its real id and
    size; the CRC is over the frame without the unknown CRC_EXTRA)."""
    from pymavlink.generator.mavcrc import x25crc
    msgid, size = RAW_MESSAGES[name]
    hdr = bytes((0xFD, size, 0, 0, seq & 0xFF, sysid, compid, msgid & 0xFF, (msgid >> 8) & 0xFF, msgid >> 16))
    body = hdr + bytes(size)
    crc = x25crc(body[1:]).crc
    return body + bytes((crc & 0xFF, crc >> 8))


def sample_stream(seconds: float, odometry_hz: float = 100.0, truth_hz: float = 50.0, tick: float = 0.004) -> list:
    """What PX4 sends the bridge in ``seconds`` (its ~520 messages/s: ``default_rates()`` with
    ODOMETRY and HIL_STATE_QUATERNION at the bridge's rates), packed, zero-filled: a list per
    ``tick`` of the frames due then (for ``benchmarks/bridge_tick.py``)."""
    enc = M.MAVLink(None, srcSystem=px4.PX4_SYSID, srcComponent=px4.PX4_COMPID)
    rates = dict(default_rates(), ODOMETRY=odometry_hz, HIL_STATE_QUATERNION=truth_hz)
    nxt = dict.fromkeys(rates, 0.0)
    out = []
    for k in range(int(round(seconds / tick))):
        t, due = k * tick, []
        for name, hz in rates.items():
            if hz > 0 and t >= nxt[name]:
                nxt[name] += 1.0 / hz
                if name in RAW_MESSAGES:
                    due.append(raw_frame(name, enc.seq, px4.PX4_SYSID, px4.PX4_COMPID))
                else:
                    due.append(filler(name).pack(enc))
                enc.seq = (enc.seq + 1) % 256
        out.append(due)
    return out


def emit(peer, name: str):
    """Send telemetry message ``name`` for ``peer`` (a ``vehicle.Px4Peer``) now."""
    t, est = peer.t, peer.est
    ms = int(t * 1e3)
    if name in RAW_MESSAGES:
        peer.ep.send_raw(raw_frame(name, peer.ep.enc.seq, px4.PX4_SYSID, px4.PX4_COMPID), name, t)
    elif name in PX4_STREAMS and name != "GPS_GLOBAL_ORIGIN":
        peer.ep.send(filler(name), t)
    elif name == "HEARTBEAT":
        base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (M.MAV_MODE_FLAG_SAFETY_ARMED if peer.armed else 0)
        peer._send("heartbeat", M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, base, px4.pack_custom_mode(*peer.mode),
                   M.MAV_STATE_ACTIVE if peer.armed else M.MAV_STATE_STANDBY)
    elif name == "AUTOPILOT_VERSION":  # the board's unique id: uid (uint64), uid2 (18 bytes, 0 = unset)
        peer._send("autopilot_version", AUTOPILOT_CAPABILITIES, FLIGHT_SW_VERSION, 0, 0, 0, [0] * 8, [0] * 8,
                   [0] * 8, 0, 0, int(peer.uid), [0] * 18)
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
    elif name == "DEBUG_FLOAT_ARRAY":  # the onboard module's latest mt_state, if it has a new one
        msg = peer.onboard_state_message()
        if msg is not None:
            peer.ep.send(msg, t)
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

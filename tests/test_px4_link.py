"""px4_bridge.link against the PX4-like peer over real UDP on 127.0.0.1: handshake,
timeouts, heartbeats, message rates, commands, telemetry conversion (and its pure parts).

Rates are counted against the peer's own clock (``testing.peer_clock_rates``): a loaded
machine slows the in-process peer down (its vehicle time falls behind wall time), which
changes messages per wall second but not per vehicle second. Waits have generous bounds:
they end as soon as what they wait for happens."""
from __future__ import annotations

import math
import socket
import threading
import time
from types import SimpleNamespace

import numpy as np
import pytest

from px4_bridge import px4
from px4_bridge.convert import LocalProjection, R_from_yaw, R_to_quat, quat_to_R, yaw_from_R
from px4_bridge.link import M, CommandFailed, LinkTimeout, MavLink, SetpointStreamer
from px4_bridge.peer import Px4Peer
from px4_bridge.telemetry import MAV_FRAME_BODY_FRD, from_odometry
from px4_bridge.testing import free_udp_port, linked, peer_clock_rates


@pytest.fixture
def peer_and_link():
    port = free_udp_port()
    # boot_delay: the link is listening before the first HEARTBEAT goes out (else it waits 1 s for the next)
    peer = Px4Peer(port, 0, start_position=(1.0, -2.0, 0.0), start_yaw=0.7, seed=3, boot_delay=0.2,
                   params={"COM_DISARM_LAND": 0.5}).start()
    with linked(peer, port) as link:
        yield peer, link


def _bridge_threads():
    return [t for t in threading.enumerate() if t.name in ("mavlink-rx", "gcs-heartbeat", "setpoint-streamer")]


def test_constructor_does_not_touch_the_network():
    port = free_udp_port()
    link = MavLink(f"udpin:127.0.0.1:{port}")
    assert link.conn is None and not link.connected
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", port))  # still free: nothing was bound by the constructor


def test_no_peer_is_a_clean_timeout_not_a_hang():
    before = len(_bridge_threads())
    link = MavLink(f"udpin:127.0.0.1:{free_udp_port()}")
    t0 = time.monotonic()
    with pytest.raises(LinkTimeout, match="HEARTBEAT"):
        link.connect(timeout=0.4)
    assert time.monotonic() - t0 < 2.0
    assert link.conn is None and len(_bridge_threads()) == before


def test_handshake_heartbeat_and_default_rates(peer_and_link):
    peer, link = peer_and_link
    assert link.target_system == px4.PX4_SYSID and link.mode_name == "AUTO.LOITER" and not link.armed
    rates = peer_clock_rates(link, 1.0)
    for name, hz in (("ATTITUDE", 100), ("ATTITUDE_QUATERNION", 50), ("LOCAL_POSITION_NED", 30), ("ODOMETRY", 30)):
        assert rates.get(name, 0) == pytest.approx(hz, rel=0.1), (name, rates)  # ±1 message per window
    assert "HIL_STATE_QUATERNION" not in rates  # ground truth only on request
    link.wait_for(lambda: link.counts["HEARTBEAT"] >= 2, 30.0, "a second HEARTBEAT (1 Hz)")
    assert peer.gcs_heartbeats >= 1  # the link's 1 Hz GCS heartbeat reaches the vehicle


def test_message_interval_is_acked_and_applied(peer_and_link):
    peer, link = peer_and_link
    link.set_message_interval("ODOMETRY", 100.0)
    link.set_message_interval("HIL_STATE_QUATERNION", 50.0)
    link.set_message_interval("ATTITUDE", -1)  # stop it
    assert {k: peer.rates[k] for k in ("ODOMETRY", "HIL_STATE_QUATERNION", "ATTITUDE")} == \
        {"ODOMETRY": 100.0, "HIL_STATE_QUATERNION": 50.0, "ATTITUDE": 0.0}  # what the peer was told
    rates = peer_clock_rates(link, 1.0)  # and what it sends, per second of its own clock
    assert rates.get("ODOMETRY", 0) == pytest.approx(100, rel=0.05), rates
    assert rates.get("HIL_STATE_QUATERNION", 0) == pytest.approx(50, rel=0.05), rates
    assert "ATTITUDE" not in rates  # none at all: the window opens after the ack of the stop
    with pytest.raises(CommandFailed):  # an id the autopilot does not stream: FAILED, not a timeout
        link.command_long(M.MAV_CMD_SET_MESSAGE_INTERVAL, (9999, 1e4), timeout=10.0, retries=0, what="bogus interval")


def test_telemetry_in_the_package_convention(peer_and_link):
    peer, link = peer_and_link
    link.set_message_interval("HIL_STATE_QUATERNION", 50.0)
    link.request_message("GPS_GLOBAL_ORIGIN")
    est = link.wait_estimate(10.0)
    link.wait_for(lambda: link.truth, 10.0, "truth")
    truth = link.truth
    for s in (est, truth):
        assert np.allclose(s.R @ s.R.T, np.eye(3), atol=1e-5)
        assert yaw_from_R(s.R) == pytest.approx(0.7, abs=0.02)
        assert np.allclose(s.x()[0:3], s.p) and s.y().shape == (15,) and s.x().shape == (18,)
    assert np.allclose(est.p, [1.0, -2.0, 0.0], atol=0.06)
    assert np.allclose(truth.p, [1.0, -2.0, 0.0], atol=0.02)  # degE7 / mm quantisation only
    assert link.truth_frame.how == "gps_global_origin"


def test_offboard_is_refused_without_a_setpoint_stream_and_accepted_with_one(peer_and_link):
    peer, link = peer_and_link
    with pytest.raises(CommandFailed) as e:
        link.set_mode("OFFBOARD", timeout=10.0, retries=0)
    assert e.value.result == 1  # MAV_RESULT_TEMPORARILY_REJECTED, as PX4
    with SetpointStreamer(link, lambda: link.send_attitude_target(px4.TYPE_MASK_ATTITUDE, thrust=0.0), 50.0):
        link.clock.sleep(0.2)
        link.set_mode("OFFBOARD")
        link.wait_mode("OFFBOARD", 10.0)
        link.arm()
        link.wait_armed(True, 10.0)
        link.set_mode("AUTO.LAND")  # hand over before the stream stops
    link.wait_armed(False, 10.0)  # on the ground in AUTO.LAND: disarmed after COM_DISARM_LAND
    assert [h for _, h in peer.history][:4] == ["first SET_ATTITUDE_TARGET", "mode OFFBOARD", "armed", "mode AUTO.LAND"]


def test_type_mask_semantics_match_px4(peer_and_link):
    peer, link = peer_and_link
    q = R_to_quat(R_from_yaw(0.3))
    with SetpointStreamer(link, lambda: link.send_attitude_target(px4.TYPE_MASK_ATTITUDE, q=q, thrust=0.1), 50.0):
        link.clock.sleep(0.1)
        link.set_mode("OFFBOARD")
        link.wait_for(lambda: peer.sp is not None, 10.0, "setpoint in OFFBOARD")
    # one message at a time from here (each well inside COM_OF_LOSS_T of the previous)
    assert peer.sp["kind"] == "attitude" and np.allclose(peer.sp["q"], q, atol=1e-6)
    link.send_attitude_target(px4.TYPE_MASK_RATES, rates=(0.1, -0.2, 0.3), thrust=0.2)
    link.wait_for(lambda: peer.sp["kind"] == "rates" or None, 10.0, "rates setpoint")
    assert np.allclose(peer.sp["rates"], [0.1, -0.2, 0.3], atol=1e-6)
    # neither attitude nor roll/pitch rates: only the thrust of the running setpoint changes
    link.send_attitude_target(px4.TM_ATTITUDE_IGNORE | px4.TM_ROLL_RATE_IGNORE | px4.TM_PITCH_RATE_IGNORE,
                              thrust=0.3)
    link.wait_for(lambda: abs(peer.sp["thrust"] - 0.3) < 1e-6 or None, 10.0, "thrust-only update")
    assert peer.sp["kind"] == "rates"
    # position only: velocity and acceleration ignored (bits 8..256), yaw ignored (1024)
    link.send_position_target((1.0, 2.0, -3.0), type_mask=0b0101_1111_1000)
    link.wait_for(lambda: peer.sp["kind"] == "position" or None, 10.0, "position setpoint")
    assert np.allclose(peer.sp["pos"], [1.0, 2.0, -3.0])
    assert np.isnan(peer.sp["vel"]).all() and np.isnan(peer.sp["acc"]).all()
    assert np.isnan(peer.sp["yaw"])
    link.set_mode("AUTO.LOITER")


def test_quaternion_and_geodetic_conversions():
    rng = np.random.default_rng(0)
    for _ in range(50):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        R = quat_to_R(q)
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-12) and np.linalg.det(R) == pytest.approx(1.0)
        q2 = R_to_quat(R)
        assert np.allclose(q2, q if q[0] >= 0 else -q, atol=1e-9)
    # q = (cos, 0, 0, sin) of half 90° about z maps body x to world y (body -> world, NED)
    assert np.allclose(quat_to_R([math.cos(math.pi / 4), 0, 0, math.sin(math.pi / 4)]) @ [1, 0, 0], [0, 1, 0])
    proj = LocalProjection(47.397742, 8.545594, 489.4)
    for ned in ([0, 0, 0], [100.0, -50.0, -20.0], [-3.2, 7.7, 1.5]):
        assert np.allclose(proj.to_ned(*proj.to_geodetic(ned)), ned, atol=1e-6)
    assert proj.to_ned(47.397742 + 1e-5, 8.545594, 489.4)[0] == pytest.approx(1.112, abs=0.01)


def test_odometry_body_frame_velocity_is_rotated_to_ned():
    R = R_from_yaw(math.pi / 2)
    msg = SimpleNamespace(time_usec=1_000_000, x=1.0, y=2.0, z=-3.0, q=list(R_to_quat(R)), vx=1.0, vy=0.0, vz=0.0,
                          rollspeed=0.1, pitchspeed=0.2, yawspeed=0.3, child_frame_id=MAV_FRAME_BODY_FRD)
    s = from_odometry(msg, 5.0)
    assert np.allclose(s.v, [0.0, 1.0, 0.0]) and s.t_vehicle == 1.0 and s.t_rx == 5.0
    msg.child_frame_id = 1  # MAV_FRAME_LOCAL_NED (PX4 v1.14+): as is
    assert np.allclose(from_odometry(msg, 5.0).v, [1.0, 0.0, 0.0])


def test_keep_wanted_drops_unused_types_on_their_header():
    from pymavlink.dialects.v20 import common as mav
    from px4_bridge.link import WANTED, keep_wanted
    from px4_bridge.peer.telemetry import raw_frame

    enc = mav.MAVLink(None, srcSystem=1, srcComponent=1)
    hb = enc.heartbeat_encode(2, 12, 0, 0, 4).pack(enc)
    att = enc.attitude_encode(1, 0.1, 0.2, 0.3, 0, 0, 0).pack(enc)
    odo = enc.odometry_encode(1, 1, 1, 0, 0, 0, [1, 0, 0, 0], 0, 0, 0, 0, 0, 0, [0.0] * 21, [0.0] * 21, 0, 0, 0).pack(enc)
    unknown = raw_frame("CURRENT_MODE", 7, 1, 1)  # a type pymavlink does not know
    skipped = {}
    out = keep_wanted(hb + att + unknown + odo, WANTED, skipped)
    assert out == hb + odo and skipped == {30: 1, 436: 1}
    assert keep_wanted(hb + odo) is not None and keep_wanted(hb + odo) == hb + odo
    # garbage or a truncated packet: passed on from there, for pymavlink to deal with
    assert keep_wanted(att + b"\x01\x02garbage") == b"\x01\x02garbage"
    assert keep_wanted(att + hb[:7]) == hb[:7]
    dec = mav.MAVLink(None)
    assert [m.get_type() for m in dec.parse_buffer(out)] == ["HEARTBEAT", "ODOMETRY"]
    # MAVLink 1 framing too
    enc1 = mav.MAVLink(None, srcSystem=1, srcComponent=1)
    enc1.WIRE_PROTOCOL_VERSION = "1.0"
    hb1 = enc1.heartbeat_encode(2, 12, 0, 0, 4).pack(enc1, force_mavlink1=True)
    att1 = enc1.attitude_encode(1, 0.1, 0.2, 0.3, 0, 0, 0).pack(enc1, force_mavlink1=True)
    assert hb1[0] == 0xFE and keep_wanted(att1 + hb1) == hb1


def test_peer_sends_px4s_volume_and_the_link_decodes_only_what_it_uses(peer_and_link):
    """~29 types, ~520 messages/s (PX4 v1.16 SITL's offboard link with ODOMETRY at 100 Hz and
    the truth at 50 Hz); the composition is checked as ratios, which do not depend on how fast
    a loaded machine lets the peer run, over 1.5 s of the peer's own clock."""
    peer, link = peer_and_link
    link.set_message_interval("ODOMETRY", 100.0)
    link.set_message_interval("HIL_STATE_QUATERNION", 50.0)
    rates = peer_clock_rates(link, 1.5)
    assert sum(1 for v in peer.rates.values() if v > 0) == 28  # + STATUSTEXT, COMMAND_ACK, PARAM_VALUE
    assert len(rates) >= 20, sorted(rates)  # the 0.3-0.5 Hz ones may fall outside a 1.5 s window
    total = sum(rates.values())
    assert total / rates["ATTITUDE"] == pytest.approx(518 / 100, rel=0.2), rates
    assert rates["HIGHRES_IMU"] == pytest.approx(rates["ATTITUDE"] / 2, rel=0.25)
    with link._cv:
        decoded = set(link._last)
    assert {"HEARTBEAT", "ODOMETRY", "HIL_STATE_QUATERNION"} <= decoded
    assert not decoded & {"ATTITUDE", "HIGHRES_IMU", "GLOBAL_POSITION_INT", "VFR_HUD"}  # counted, not decoded

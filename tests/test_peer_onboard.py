"""The ``metatune_onboard`` module emulated in the PX4-like peer (issue 23, ``peer/onboard.py``).

Over real UDP on 127.0.0.1 with raw pymavlink (the companion's side written out here, not the
bridge's): a fixed-gains flight (READY, OFFBOARD, arming engages the module, it climbs to and
holds a point), the reference stopping (FALLBACK, AUTO.LOITER), a wrong digest (REFUSED,
OFFBOARD refused), ``mt_stop`` (IDLE), and the command line. In process, without the network:
the module's commands are the torch modules' (``OnlineController(engine="torch")``) on the same
measurement, reference and gains, and its state machine's corners (pending and streamed gains,
the land option, divergence, a full input queue).

Every wait is bounded (wall-clock bounds are failure bounds only and generous: the tests run
beside CPU-bound processes, which slow the peer's vehicle clock down); what is asserted is
counted on the vehicle clock (the module's ``mt_state`` times and the peer's own records).
"""
from __future__ import annotations

import math
import os
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

from metatune_torch import layout as L
from metatune_torch.artefact import Artefact
from metatune_torch.gains import DEFAULT_GAINS
from metatune_torch.online import OnlineController
from metatune_torch.vehicles import SIH_QUADX
from px4_bridge import leadin, px4
from px4_bridge import onboard_protocol as proto
from px4_bridge.link import M  # noqa: F401  (puts pymavlink on MAVLink 2 before mavutil is used)
from px4_bridge.onboard_build import REF_TIMEOUT_S, sources
from px4_bridge.peer import Px4Peer
from px4_bridge.peer.link import mavlink as wire
from px4_bridge.peer.onboard import ControlMode, Measured, OnboardModule, measurement
from px4_bridge.testing import free_udp_port, stop_process
from pymavlink import mavutil

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DT = 0.005
DT_US = 5000
LEAD_US = 200_000            # reference streamed this far ahead (the ring holds 320 ms)
BURST = 4                    # mt_ref sent per pump at most: metatune_in queues 16 messages per tick
WALL = 60.0                  # s: failure bound of any one wait
# ATTITUDE, ATTITUDE_QUATERNION, LOCAL_POSITION_NED, ODOMETRY, ATTITUDE_TARGET, EXTENDED_SYS_STATE
UNUSED_STREAMS = (30, 31, 32, 331, 83, 245)
ENGAGED_VCM = ControlMode(armed=True, offboard_enabled=True, rates_enabled=False)
IDLE_VCM = ControlMode(armed=False, offboard_enabled=False, rates_enabled=True)


@pytest.fixture(scope="module")
def art():
    return Artefact(mode="adj_fixed", vehicle=SIH_QUADX, dt=DT, gains=torch.tensor(DEFAULT_GAINS))


@pytest.fixture(scope="module")
def digest(art):
    return sources(art).digest  # the SITL build's (traces the step once for the whole file)


def _hold(position, yaw=0.0):
    return leadin.hover(position, yaw, DT, DT).ref[0].numpy()


# -- the companion's side, raw pymavlink ---------------------------------------------------------
class Companion:
    """Reads what the peer sends (HEARTBEAT, COMMAND_ACK, ``mt_state``) and streams ``mt_ref``
    ``LEAD_US`` ahead of the newest ``mt_state``'s PX4 time while ``plan`` is set (``plan(t_us)``:
    the reference sample (25,) for PX4 time ``t_us``), at most ``BURST`` messages at a time (the
    first fill would otherwise overflow the module's 16-deep input queue, as it would PX4's);
    fixed gains ``g`` are sent again every 25 messages, as the bridge does."""

    def __init__(self, port: int, digest: int):
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=190)
        self.mav, self.digest = self.conn.mav, digest
        self.state, self.states, self.heartbeat, self.acks = None, [], None, {}
        self.plan, self.sent_until, self._seq, self.g = None, None, 0, None

    def close(self):
        self.conn.close()

    def _on(self, m):
        mt = m.get_type()
        if mt == "DEBUG_FLOAT_ARRAY":
            st = proto.decode_state(m)
            if st is not None:
                self.state = st
                self.states.append(st)
        elif mt == "HEARTBEAT" and m.get_srcSystem() == px4.PX4_SYSID:
            self.heartbeat = m
        elif mt == "COMMAND_ACK":
            self.acks[m.command] = m.result

    def pump(self, seconds: float = 0.02):
        end = time.monotonic() + seconds
        while True:
            m = self.conn.recv_match(blocking=True, timeout=max(0.0, end - time.monotonic()))
            if m is not None:
                self._on(m)
            if m is None or time.monotonic() >= end:
                break
        self._stream()

    def _stream(self):
        if self.plan is None or self.state is None:
            return
        now = self.state.t_us
        t = (now // DT_US) * DT_US if self.sent_until is None else max(self.sent_until + DT_US, (now // DT_US) * DT_US)
        for _ in range(BURST):
            if t > now + LEAD_US:
                break
            self.send(proto.ref_message(self.mav, t, np.stack([self.plan(t), self.plan(t + DT_US)]), self.digest,
                                        self._seq))
            self._seq += 1
            self.sent_until, t = t + DT_US, t + 2 * DT_US
            if self.g is not None and self._seq % 25 == 0:
                self.gains(self.g)

    def send(self, msg):
        self.mav.send(msg)

    def until(self, pred, what: str, timeout: float = WALL):
        t_end = time.monotonic() + timeout
        while not pred():
            if time.monotonic() > t_end:
                pytest.fail(f"{what}: not within {timeout} s (last mt_state {self.state})")
            self.pump()

    def command(self, cmd: int, *params, timeout: float = WALL) -> int:
        """COMMAND_LONG to the vehicle, resent each second of wall time until acknowledged."""
        p = list(params) + [0.0] * (7 - len(params))
        self.acks.pop(cmd, None)
        t_end = time.monotonic() + timeout
        while cmd not in self.acks:
            if time.monotonic() > t_end:
                pytest.fail(f"no COMMAND_ACK for command {cmd} in {timeout} s")
            self.mav.command_long_send(px4.PX4_SYSID, px4.PX4_COMPID, cmd, 0, *p)
            t_try = time.monotonic() + 1.0
            while cmd not in self.acks and time.monotonic() < t_try:
                self.pump()
        return self.acks[cmd]

    def connect(self, state_hz: float = 50.0):
        """First HEARTBEAT, then the streams this companion does not read turned off (less to
        parse beside the in-process peer on a loaded machine: the reads must keep up, the
        reference is streamed ahead of the newest ``mt_state``'s time), and the module's state
        stream (DEBUG_FLOAT_ARRAY) asked for at ``state_hz`` (None: PX4's default, 10 Hz)."""
        self.until(lambda: self.heartbeat is not None, "the peer's HEARTBEAT")
        for msg_id in UNUSED_STREAMS:
            assert self.command(wire.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, -1) == wire.MAV_RESULT_ACCEPTED
        if state_hz is not None:
            assert self.command(wire.MAV_CMD_SET_MESSAGE_INTERVAL, proto.MSG_ID, 1e6 / state_hz) == \
                wire.MAV_RESULT_ACCEPTED
        self.until(lambda: self.state is not None, "a first mt_state")

    def gains(self, g):
        """Fixed gains ``g`` (18,), at once, with this companion's digest."""
        self.g = g
        self.send(proto.gains_message(self.mav, 0, g, self.digest, 0))

    def set_mode(self, name: str) -> int:
        main, sub = px4.MODE_BY_NAME[name]
        return self.command(wire.MAV_CMD_DO_SET_MODE, wire.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub)


def _peer(art, digest, **kw):
    port = free_udp_port()
    # 200 Hz: one peer step per module tick, so each command is held exactly its 5 ms;
    # no zero-filled PX4 streams: less to parse on a loaded machine, nothing the test reads
    peer = Px4Peer(port, 0, boot_delay=0.2, rate_hz=200.0, px4_streams=False,
                   onboard=OnboardModule(art, digest=digest, **kw)).start()
    return peer, Companion(port, digest)


@pytest.fixture
def flight(art, digest):
    peer, comp = _peer(art, digest)
    try:
        yield peer, comp
    finally:
        comp.close()
        peer.stop()


# -- over UDP --------------------------------------------------------------------------------------
CLIMB_S, HOLD_S, SETTLE_S = 2.0, 1.0, 1.5
TOP = np.array([0.0, 0.0, -1.0])
# |truth - reference| while holding, m. The loop runs on the peer's vehicle clock, so machine
# load does not enter; what does: the estimate the module flies on (the peer's EKF: 1 cm
# position noise, 8 ms latency, a new sample every other 5 ms tick), the ESO settling after
# the 2 s climb, and the default (untuned) gains. Measured 3-6 mm over the last second; 5 cm
# is ten times that, and catches a module that does not hold the point (a wrong sign, scale
# or frame is off by decimetres to metres).
HOLD_TOL = 0.05


def test_fixed_gains_flight_fallback_and_stop(flight):
    """(a) READY on gains + reference, OFFBOARD accepted, arming engages, the vehicle climbs 1 m
    and holds it; a SET_ATTITUDE_TARGET is the last offboard_control_mode for a moment: the
    module drops to IDLE and engages afresh two ticks later (READY, then PX4's control mode
    back to thrust and torque), no fall-back; (b) the reference stops: FALLBACK once the newest
    sample is REF_TIMEOUT old, AUTO.LOITER at once, one fall-back; (d) ``mt_stop``: IDLE."""
    peer, comp = flight
    comp.connect()
    assert comp.state.state == "IDLE" and comp.state.digest == peer.onboard.digest
    assert comp.set_mode("OFFBOARD") == wire.MAV_RESULT_TEMPORARILY_REJECTED  # no offboard signal yet
    ground = _hold(np.zeros(3))
    climb = leadin.segment(leadin.rest_state(np.zeros(3), 0.0), leadin.rest_state(TOP, 0.0), DT, CLIMB_S).ref.numpy()
    t_climb = [None]

    def plan(t_us):
        if t_climb[0] is None or t_us < t_climb[0]:
            return ground
        return climb[min((t_us - t_climb[0]) // DT_US, len(climb) - 1)]

    comp.gains(DEFAULT_GAINS)
    comp.plan = plan
    comp.until(lambda: comp.state.state == "READY", "READY on gains and reference")
    assert comp.set_mode("OFFBOARD") == wire.MAV_RESULT_ACCEPTED  # the module's offboard_control_mode
    assert comp.command(wire.MAV_CMD_COMPONENT_ARM_DISARM, 1) == wire.MAV_RESULT_ACCEPTED
    comp.until(lambda: comp.state.state == "ENGAGED", "ENGAGED once armed in OFFBOARD")
    t_climb[0] = comp.sent_until + DT_US  # the climb starts after what is already streamed
    t_end = t_climb[0] + round((CLIMB_S + SETTLE_S + HOLD_S) * 1e6)
    errs = []

    def held():
        if comp.state.t_us >= t_end - HOLD_S * 1e6:
            errs.append(float(np.linalg.norm(peer.plant.state[0:3] - TOP)))
        return comp.state.t_us >= t_end

    comp.until(held, "the climb and the hold")
    assert comp.state.state == "ENGAGED" and peer.mode_name == "OFFBOARD" and peer.armed
    assert len(errs) >= 10 and max(errs) < HOLD_TOL, (max(errs), np.mean(errs))
    assert comp.state.ticks > (CLIMB_S + SETTLE_S + HOLD_S) / DT  # flown by the module, tick by tick
    assert abs(comp.state.u[0] - SIH_QUADX.mass * SIH_QUADX.gravity) < 0.15 * SIH_QUADX.mass * SIH_QUADX.gravity

    # one setpoint message: PX4's own loops for a moment, then the module again, from scratch
    n_events = len(peer.onboard.events)
    comp.mav.set_attitude_target_send(0, px4.PX4_SYSID, px4.PX4_COMPID, 7, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0,
                                      0.49)
    comp.until(lambda: [w for _, w in peer.onboard.events[n_events:]][:3] == ["IDLE", "READY", "ENGAGED"],
               "the module engaged again after a SET_ATTITUDE_TARGET")
    (t_idle, _), _, (t_again, _) = peer.onboard.events[n_events:n_events + 3]
    assert t_again - t_idle == 2 * DT_US and peer.mode_name == "OFFBOARD" and peer.onboard.fallbacks == 0
    comp.until(lambda: comp.state.t_us > t_again + 300_000, "0.3 s more of the module's flight")
    assert comp.state.state == "ENGAGED" and np.linalg.norm(peer.plant.state[0:3] - TOP) < HOLD_TOL

    # (b) the reference stops
    comp.plan = None
    newest = comp.sent_until
    comp.until(lambda: comp.state.state == "FALLBACK", "FALLBACK on a stale reference")
    t_fb = next(t for t, what in peer.onboard.events if what == "FALLBACK")
    assert REF_TIMEOUT_S * 1e6 < t_fb - newest <= REF_TIMEOUT_S * 1e6 + DT_US  # the first tick past the timeout
    comp.until(lambda: comp.heartbeat.custom_mode == px4.pack_custom_mode(px4.MAIN_AUTO, px4.SUB_AUTO_LOITER),
               "AUTO.LOITER in the HEARTBEAT")
    t_loiter = next(t for t, what in peer.history if what == "mode AUTO.LOITER")
    assert abs(t_loiter - t_fb * 1e-6) <= peer.dt + 1e-6  # commanded on the fall-back's tick
    assert comp.state.fallbacks == 1 and peer.armed
    held_at = peer.plant.state[0:3].copy()
    comp.pump(0.5)
    assert np.linalg.norm(peer.plant.state[0:3] - held_at) < 0.3  # PX4's LOITER holds where it was

    # (d) mt_stop: forgets everything, back to IDLE, no fall-back counted (it was not flying)
    comp.send(proto.stop_message(comp.mav))
    comp.until(lambda: comp.state.state == "IDLE", "IDLE after mt_stop")
    assert comp.state.fallbacks == 1 and comp.state.ticks == 0


def test_wrong_digest_is_refused_until_stopped(flight):
    """(c) gains and reference of another build: REFUSED, no offboard signal, OFFBOARD refused;
    (d) ``mt_stop`` clears it (IDLE), and the right digest then makes it READY."""
    peer, comp = flight
    comp.connect()
    ground = _hold(np.zeros(3))  # (built once: plan() runs for every sample streamed)
    wrong = (comp.digest + 1) % (1 << 24)
    comp.digest = wrong
    comp.gains(DEFAULT_GAINS)
    comp.plan = lambda t_us: ground
    comp.until(lambda: comp.state.state == "REFUSED", "REFUSED on another digest")
    assert comp.state.digest == peer.onboard.digest != wrong  # the module reports its own
    comp.pump(0.2)
    assert comp.set_mode("OFFBOARD") == wire.MAV_RESULT_TEMPORARILY_REJECTED
    assert peer.mode_name == "AUTO.LOITER" and peer.sp_time == -math.inf  # it never signalled
    comp.plan = None
    comp.send(proto.stop_message(comp.mav))
    comp.until(lambda: comp.state.state == "IDLE", "IDLE after mt_stop")
    comp.digest, comp.sent_until = peer.onboard.digest, None
    comp.gains(DEFAULT_GAINS)
    comp.plan = lambda t_us: ground
    comp.until(lambda: comp.state.state == "READY", "READY with the right digest")
    assert peer.onboard.refused >= 2


def test_command_line_runs_the_module(tmp_path, art, digest):
    """``python -m px4_bridge.peer --onboard <artefact.pt>`` builds the module and streams its
    ``mt_state`` (PX4's onboard-link default: unasked); a missing artefact is a usage error."""
    path = tmp_path / "art.pt"
    art.save(str(path))
    port = free_udp_port()
    cmd = [sys.executable, "-m", "px4_bridge.peer", "--remote-port", str(port), "--local-port", str(free_udp_port()),
           "--boot-delay", "0.2", "--rate", "200"]
    bad = subprocess.run(cmd + ["--onboard", str(tmp_path / "none.pt"), "--duration", "0.1"], cwd=ROOT,
                         capture_output=True, text=True, timeout=WALL)
    assert bad.returncode == 2 and "--onboard" in bad.stderr
    proc = subprocess.Popen(cmd + ["--onboard", str(path), "--duration", "600"], cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    comp = Companion(port, 0)
    try:
        comp.connect(state_hz=None)
        assert comp.state.state == "IDLE" and comp.state.digest == digest  # the artefact's loop, saved and loaded
    finally:
        comp.close()
        stop_process(proc)


# -- in process: the maths and the state machine's corners ------------------------------------------
def _module(art, digest, **kw):
    return OnboardModule(art, digest=digest, **kw)


def _feed(mod, msg):
    """A message as the companion's wire delivers it (packed, parsed)."""
    enc = wire.MAVLink(None, srcSystem=255, srcComponent=190)
    dec = wire.MAVLink(None)
    (m,) = dec.parse_buffer(msg.pack(enc))
    mod.receive(m)


def _est(t_us, k=0, g=None):
    """A hovering estimate at PX4 time ``t_us`` with a small wobble (tick ``k``)."""
    g = g or np.random.default_rng(k)
    ang = 0.02 * g.normal(size=3)
    c, s = math.cos(ang[2]), math.sin(ang[2])
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    R = R @ np.array([[1.0, 0.0, 0.0], [0.0, math.cos(ang[0]), -math.sin(ang[0])],
                      [0.0, math.sin(ang[0]), math.cos(ang[0])]])
    return Measured(t_us, np.array([0.0, 0.0, -1.0]) + 0.01 * g.normal(size=3), R, 0.05 * g.normal(size=3))


def _ready(mod, t0, ref, mav, gains=DEFAULT_GAINS, n=20):
    """Gains at once and ``n`` reference samples from ``t0``, handled on the tick at ``t0``."""
    _feed(mod, proto.gains_message(mav, 0, gains, mod.digest, 0))
    for j in range(0, n, 2):
        _feed(mod, proto.ref_message(mav, t0 + j * DT_US, np.stack([ref, ref]), mod.digest, j))


def test_commands_are_the_torch_modules(art, digest):
    """(e) Each engaged tick's command is ``OnlineController(engine="torch")``'s on the same y, r
    and gains (the first from the initial estimate, then observer + controller with the last
    tick's psi): to 1e-9 in float64, and the ``mt_state`` that carries it to float32 rounding."""
    mod = _module(art, digest)
    mav = wire.MAVLink(None)
    ref = _hold(np.array([0.1, -0.2, -1.2]), 0.3)
    t0 = 1_000_000
    # up to 32 queued messages per tick overflow metatune_in (16): feed them in two ticks
    _feed(mod, proto.gains_message(mav, 0, DEFAULT_GAINS, digest, 0))
    for j in range(0, 20, 2):
        _feed(mod, proto.ref_message(mav, t0 + j * DT_US, np.stack([ref, ref]), digest, j))
    assert mod.tick(t0, _est(t0 - 3000), IDLE_VCM).state == "READY"
    g32 = torch.tensor(np.asarray(DEFAULT_GAINS, dtype=np.float32), dtype=torch.float64)
    online = OnlineController(Artefact(mode="adj_fixed", vehicle=SIH_QUADX, dt=DT, gains=g32), engine="torch")
    r = torch.as_tensor(ref.astype(np.float32), dtype=torch.float64)[None]
    enc, dec = wire.MAVLink(None), wire.MAVLink(None)
    for k in range(1, 9):
        t = t0 + k * DT_US
        _feed(mod, proto.ref_message(mav, t + 18 * DT_US, np.stack([ref, ref]), digest, 100 + k))
        est = _est(t - 3000, k)
        res = mod.tick(t, est, ENGAGED_VCM)
        assert res.state == "ENGAGED" and res.offboard and res.mode_command is None
        y = torch.as_tensor(mod.y)[None]
        np.testing.assert_allclose(mod.y, measurement(est), rtol=0, atol=0)
        np.testing.assert_allclose(mod.y[L.Y_R].reshape(3, 3), est.R, rtol=0, atol=1e-6)  # float32 quaternion
        u = online.step(y, r)[0].numpy()
        np.testing.assert_allclose(mod._u, u, rtol=0, atol=1e-9)
        (m,) = dec.parse_buffer(mod.state_message(enc).pack(enc))
        st = proto.decode_state(m)
        assert st.state == "ENGAGED" and st.ticks == k and st.t_us == t and st.digest == digest
        # float32 rounding is at most half an ulp (2^-24 relative); 1e-12 for the zeros
        np.testing.assert_allclose(st.u, u, rtol=2.0 ** -23, atol=1e-12)
        np.testing.assert_allclose(st.xh, online.xh[0].numpy(), rtol=2.0 ** -23, atol=1e-12)
        np.testing.assert_allclose(st.y, mod.y, rtol=2.0 ** -23, atol=1e-12)
        # the setpoint PX4 gets: its command normalised in float32 (none of it clamped here)
        assert 0 < res.setpoint.thrust < 1 and np.all(np.abs(res.setpoint.torque) < 1)
        assert res.setpoint.thrust == np.float32(mod._u[0] / mod.thrust_norm)
        np.testing.assert_array_equal(res.setpoint.torque, (mod._u[1:] / mod.torque_scale).astype(np.float32))


def test_state_machine_corners(art, digest):
    """Future-stamped gains wait for their time; a policy's gain stream goes stale (FALLBACK,
    LOITER); ``-l`` lands instead; a non-finite estimate is DIVERGED (always LAND); ``mt_stop``
    while flying falls back first; losing the control mode (a setpoint message won) is IDLE,
    not a fall-back; a 17th queued message pushes out the oldest."""
    mav = wire.MAVLink(None)
    ref = _hold(np.array([0.0, 0.0, -1.0]))
    g1 = np.asarray(DEFAULT_GAINS, dtype=np.float64)
    g2 = g1 * 1.5
    t0 = 2_000_000

    # pending gains, then a stream going stale, with -l
    mod = _module(art, digest, land_on_fallback=True)
    _ready(mod, t0, ref, mav)
    _feed(mod, proto.gains_message(mav, t0 + 3 * DT_US, g2, digest, 1, stream=True, timeout_ms=20.0))
    assert mod.tick(t0, _est(t0), IDLE_VCM).state == "READY"
    np.testing.assert_allclose(mod._gains, g1.astype(np.float32))
    for k in range(1, 4):
        mod.tick(t0 + k * DT_US, _est(t0 + k * DT_US), ENGAGED_VCM)
    np.testing.assert_allclose(mod._gains, g2.astype(np.float32))  # applied at their time, a stream
    assert mod.published.gains_age_ms == 0.0
    results = [mod.tick(t0 + k * DT_US, _est(t0 + k * DT_US), ENGAGED_VCM) for k in range(4, 10)]
    fell = [r for r in results if r.state == "FALLBACK"]
    assert fell[0].mode_command == (px4.MAIN_AUTO, px4.SUB_AUTO_LAND) and not fell[0].offboard
    assert [r.state for r in results].index("FALLBACK") == 4  # 20 ms after t0 + 15 ms: the tick at t0 + 40 ms
    assert mod.fallbacks == 1 and results[-1].mode_command is None  # latched, commanded once

    # divergence: always AUTO.LAND
    mod = _module(art, digest)
    _ready(mod, t0, ref, mav)
    mod.tick(t0, _est(t0), IDLE_VCM)
    mod.tick(t0 + DT_US, _est(t0 + DT_US), ENGAGED_VCM)
    bad = _est(t0 + 2 * DT_US)._replace(p=np.array([np.nan, 0.0, -1.0]))
    res = mod.tick(t0 + 2 * DT_US, bad, ENGAGED_VCM)
    assert res.state == "DIVERGED" and res.mode_command == (px4.MAIN_AUTO, px4.SUB_AUTO_LAND)
    assert res.setpoint is None and mod.published.ticks == 1

    # a setpoint message winning: IDLE, no fall-back; mt_stop while engaged: IDLE at once, no mode
    # command (the companion commands the mode itself), no fall-back, the estimate forgotten
    mod = _module(art, digest)
    _ready(mod, t0, ref, mav)
    mod.tick(t0, _est(t0), IDLE_VCM)
    assert mod.tick(t0 + DT_US, _est(t0 + DT_US), ENGAGED_VCM).state == "ENGAGED"
    res = mod.tick(t0 + 2 * DT_US, _est(t0 + 2 * DT_US), ENGAGED_VCM._replace(rates_enabled=True))
    assert res.state == "IDLE" and res.mode_command is None and mod.fallbacks == 0
    assert mod.tick(t0 + 3 * DT_US, _est(t0 + 3 * DT_US), ENGAGED_VCM).state == "ENGAGED"
    assert mod.published.ticks == 1  # a fresh start
    _feed(mod, proto.stop_message(mav))
    res = mod.tick(t0 + 4 * DT_US, _est(t0 + 4 * DT_US), ENGAGED_VCM)
    assert res.state == "IDLE" and res.mode_command is None and mod.fallbacks == 0 and res.setpoint is None
    assert math.isnan(mod.published.ref_ahead_ms) and math.isnan(mod.published.gains_age_ms)
    assert np.isnan(mod.published.xh).all() and np.isnan(mod.published.u).all()

    # input outside the protocol is refused, never flown: non-finite gains, a NaN sample, bad flags
    mod = _module(art, digest)
    msg = proto.gains_message(mav, 0, np.asarray(DEFAULT_GAINS), digest, 0)
    msg.data = list(msg.data)
    msg.data[proto.GAINS_G.start + 3] = float("inf")
    _feed(mod, msg)
    msg = proto.ref_message(mav, t0, np.stack([ref, ref]), digest, 0)
    msg.data = list(msg.data)
    msg.data[proto.REF_S0.start] = float("nan")
    _feed(mod, msg)
    mod.tick(t0, _est(t0), IDLE_VCM)
    assert mod.refused == 2 and mod.state == "IDLE" and not mod._have_gains

    # metatune_in is 16 deep
    mod = _module(art, digest)
    for j in range(17):
        _feed(mod, proto.ref_message(mav, t0 + 2 * j * DT_US, np.stack([ref, ref]), digest, j))
    mod.tick(t0, _est(t0), IDLE_VCM)
    assert mod.lost_in == 1 and min(t for t in mod._ring_t if t) == t0 + 2 * DT_US

"""px4_bridge.params: confirmed, retried, rate-limited PARAM_SET over real UDP with packet
loss; original values restored; and the k_R, k_Ω -> MC_* mapping checked against PX4-like loops."""
from __future__ import annotations

import math
import time

import numpy as np
import pytest

from metatune_torch.gains import DEFAULT_GAINS
from metatune_torch.vehicles import SIH_QUADX, X500
from px4_bridge import px4
from px4_bridge.convert import R_to_quat
from px4_bridge.link import MavLink
from px4_bridge.params import (GainStreamer, ParamClient, ParamError, mc_gain_bounds, mc_gains, mode_params,
                               normalised_to_thrust, thrust_to_normalised, torque_scale)
from px4_bridge.setpoints import rates_setpoint
from px4_bridge.peer import Px4Peer
from px4_bridge.peer.control import AttitudeControl, RateControl
from px4_bridge.testing import free_udp_port


def _pair(**peer_kw):
    port = free_udp_port()
    peer = Px4Peer(port, 0, boot_delay=0.2, **peer_kw).start()
    link = MavLink(f"udpin:127.0.0.1:{port}")
    try:
        link.connect(5.0)
    except BaseException:
        peer.stop()
        raise
    return peer, link


@pytest.fixture
def pair():
    peer, link = _pair()
    yield peer, link
    link.close()
    peer.stop()


def test_set_confirm_and_restore(pair):
    peer, link = pair
    with ParamClient(link) as pc:
        assert pc.set("MC_ROLL_P", 7.25) == 7.25 and peer.params["MC_ROLL_P"] == 7.25
        assert pc.set("MC_BAT_SCALE_EN", 1) == 1.0 and peer.params["MC_BAT_SCALE_EN"] == 1.0  # int32, bytewise
        assert pc.original == {"MC_ROLL_P": 6.5, "MC_BAT_SCALE_EN": 0.0}
        assert pc.get("MC_ROLL_P") == 7.25
    assert peer.params["MC_ROLL_P"] == 6.5 and peer.params["MC_BAT_SCALE_EN"] == 0.0 and not pc.original


def test_retries_through_packet_loss(pair):
    """Deterministic: exactly the chosen PARAM packets are lost (no RNG, no timing): the first
    PARAM_SET of MC_ROLL_P on its way up, and PX4's answer to the first PARAM_SET of
    MC_PITCH_P on its way down (its read's answer goes through). Both are resent and confirmed."""
    peer, link = pair
    peer.drop("in", "PARAM_SET", param_id="MC_ROLL_P")
    peer.drop("out", "PARAM_VALUE", skip=1, param_id="MC_PITCH_P")  # skip: the answer to the read
    pc = ParamClient(link, rate_hz=50.0, timeout=0.3, retries=5)
    want = {"MC_ROLL_P": 7.0, "MC_PITCH_P": 7.5, "MC_YAW_P": 3.0, "MC_ROLLRATE_P": 0.2, "MC_PITCHRATE_P": 0.21}
    assert pc.set_many(want) == pytest.approx(want, rel=1e-6)
    assert all(peer.params[k] == pytest.approx(v, rel=1e-6) for k, v in want.items())
    assert peer.ep.stats["dropped_rule"] == 2
    assert pc.resent >= 2  # one resend per lost packet (more only if the machine stalled > 0.3 s)
    assert peer.param_sets["MC_PITCH_P"] >= 2 and peer.param_sets["MC_YAW_P"] >= 1
    assert pc.restore() == [] and peer.params["MC_ROLL_P"] == 6.5


def test_random_loss_draws_per_message_type():
    """The peer's random loss draws each (direction, message type) from its own seeded RNG:
    whether the k-th PARAM_SET is lost does not depend on how much telemetry went before it."""
    from pymavlink.dialects.v20 import common as mav
    from px4_bridge.peer.link import PeerEndpoint

    def param_fate(n_telemetry):
        ep = PeerEndpoint(free_udp_port(), loss=0.3, seed=11)
        try:
            enc = mav.MAVLink(None, srcSystem=1, srcComponent=1)
            fate = []
            for k in range(40):
                for _ in range(n_telemetry):
                    ep.send(enc.attitude_encode(0, 0, 0, 0, 0, 0, 0), 0.0)
                before = ep.stats["dropped_out"]
                ep.send(enc.param_value_encode(b"MC_ROLL_P", 1.0, mav.MAV_PARAM_TYPE_REAL32, 1, 0), 0.0)
                fate.append(ep.stats["dropped_out"] > before)
            return fate
        finally:
            ep.close()

    a, b = param_fate(0), param_fate(7)
    assert a == b and 0 < sum(a) < len(a)


def test_mismatch_is_retried_and_a_stuck_value_fails(pair, monkeypatch):
    peer, link = pair
    real = peer._param_set
    calls = {"n": 0}

    def flaky(m):  # the first PARAM_SET is stored wrong, as a corrupted write would be
        calls["n"] += 1
        if calls["n"] == 1:
            peer.params[m.param_id] = m.param_value + 1.0
            return peer._param_value(m.param_id)
        real(m)
    monkeypatch.setattr(peer, "_param_set", flaky)
    pc = ParamClient(link, timeout=0.3, retries=3)
    assert pc.set("MC_YAW_P", 3.3) == pytest.approx(3.3) and pc.resent == 1

    def stuck(m):
        peer._param_value(m.param_id)  # answers, but never changes the value
    monkeypatch.setattr(peer, "_param_set", stuck)
    t0 = time.monotonic()
    with pytest.raises(ParamError, match="MC_PITCH_P"):
        pc.set("MC_PITCH_P", 9.0)
    assert time.monotonic() - t0 < 3.0 + pc.pacer.quiet_s  # 4 tries of 0.3 s, after the gap the first write left


def test_unknown_parameter_fails_within_its_timeout_and_only_owned_ones_are_set(pair):
    peer, link = pair
    pc = ParamClient(link, timeout=0.2, retries=2)
    t0 = time.monotonic()
    with pytest.raises(ParamError, match="NOT_A_PARAM"):
        pc.get("NOT_A_PARAM")  # PX4 does not answer for a name it does not have: 3 requests of 0.2 s
    assert time.monotonic() - t0 < 2.0
    for name, value, why in (("NOT_A_PARAM", 1.0, "not a parameter the bridge owns"),
                             ("COM_OF_LOSS_T", 60.0, "not a parameter the bridge owns"),
                             ("MC_ROLLRATE_P", float("nan"), "finite"), ("MC_ROLLRATE_P", 0.9, r"range \[0.01, 0.5\]"),
                             ("MC_BAT_SCALE_EN", 0.5, "integer")):
        with pytest.raises(ParamError, match=why):
            pc.set(name, value)
    assert not pc.original and peer.param_sets == {} and peer.params["COM_OF_LOSS_T"] == 1.0


def test_rate_limit(pair):
    """Every message waits 1 / rate_hz after the one before it. The bound is a lower one taken
    from before the first send to after the last, so load (which only lengthens the sleeps and
    the replies) cannot break it, whatever the round trip of each reply."""
    _, link = pair
    pc = ParamClient(link, rate_hz=20.0)
    sent, send = [], link.send
    link.send = lambda *a, **k: (sent.append(a[0]), send(*a, **k))[1]
    t0 = link.clock.now()
    pc.get("MC_ROLL_P")
    pc.set_many({"MC_ROLL_P": 6.0, "MC_PITCH_P": 6.0, "MC_YAW_P": 2.0})
    elapsed = link.clock.now() - t0
    link.send = send
    paced = [m for m in sent if m.startswith("param_")]  # every parameter message goes through the pacer
    assert sent.count("param_set") == 3 and len(paced) >= 6
    assert elapsed >= (len(paced) - 1) * 0.05 - 1e-6
    pc.restore()


def test_mapping_values_and_ranges():
    S = torque_scale(SIH_QUADX)
    assert S == pytest.approx([2 * math.sqrt(2) * 0.2 * 5.0] * 2 + [0.4])
    kR, kW = np.array([4.0, 4.0, 2.0]), np.array([0.5, 0.5, 0.35])
    att, clamped = mc_gains(kR, kW, SIH_QUADX, "attitude")
    assert att["MC_ROLL_P"] == pytest.approx(8.0) and att["MC_PITCH_P"] == pytest.approx(8.0)
    assert att["MC_YAW_P"] == 5.0 and att["MC_YAWRATE_P"] == 0.6  # 5.71 and 0.875, clamped to PX4's range
    assert sorted(c.split()[0] for c in clamped) == ["MC_YAWRATE_P", "MC_YAW_P"]
    assert att["MC_ROLLRATE_P"] == pytest.approx(0.5 / S[0]) and "MC_ROLLRATE_I" not in att
    g = np.asarray(DEFAULT_GAINS)
    rates, _ = mc_gains(g[6:9], g[9:12], SIH_QUADX, "rates")
    assert rates["MC_ROLLRATE_I"] == rates["MC_ROLLRATE_D"] == 0.0 and "MC_ROLL_P" not in rates
    assert rates["MC_ROLLRATE_P"] == pytest.approx(px4.PARAMS["MC_ROLLRATE_P"].clamp(g[9] / S[0]))
    for name, v in {**att, **rates}.items():
        spec = px4.PARAMS[name]
        assert (spec.lo is None or v >= spec.lo) and (spec.hi is None or v <= spec.hi), name
    assert thrust_to_normalised(SIH_QUADX.hover_thrust, SIH_QUADX) == pytest.approx(0.4905)
    assert normalised_to_thrust(0.5, X500) == pytest.approx(2 * 8.55)
    with pytest.raises(ValueError, match="k_Ω > 0"):
        mc_gains([1, 1, 1], [0, 1, 1], SIH_QUADX)


def test_mapped_px4_cascade_reproduces_the_geometric_torque():
    """For a small attitude error and body rate, PX4's attitude P + rate P with the mapped
    MC_* gains give (through the allocation scale S) Lee's τ = −k_R e_R − k_Ω Ω."""
    kR, kW = np.array([4.0, 3.0, 0.8]), np.array([0.5, 0.45, 0.2])  # inside every PX4 range
    values, clamped = mc_gains(kR, kW, SIH_QUADX, "attitude")
    assert not clamped
    params = {k: float(s.default) for k, s in px4.PARAMS.items()}
    params.update(values)
    params.update(dict.fromkeys(("MC_ROLLRATE_D", "MC_PITCHRATE_D", "MC_YAWRATE_D"), 0.0))
    params["MC_YAW_TQ_CUTOFF"] = 0.0  # one step: the yaw torque filter's lag is tested on its own below
    att, rate = AttitudeControl(params), RateControl(params)
    phi = np.array([0.01, -0.02, 0.015])  # R = R_d exp(phi^): e_R = phi to first order
    K = np.array([[0, -phi[2], phi[1]], [phi[2], 0, -phi[0]], [-phi[1], phi[0], 0]])
    R = np.eye(3) + K + 0.5 * K @ K
    W = np.array([0.05, -0.03, 0.02])
    tau_px4 = torque_scale(SIH_QUADX) * rate.update(W, att.update(R, R_to_quat(np.eye(3))), 0.004, landed=True)
    tau_lee = -kR * phi - kW * W
    assert tau_px4 == pytest.approx(tau_lee, rel=0.03, abs=1e-4)


def test_gain_streamer_follows_a_policy_and_skips_small_changes(pair):
    peer, link = pair
    pc = ParamClient(link, rate_hz=100.0)
    gs = GainStreamer(pc, SIH_QUADX, "attitude", deadband=0.05).start()
    want, _ = mc_gains([4.0, 4.0, 2.0], [0.5, 0.5, 0.35], SIH_QUADX, "attitude")
    try:
        gs.update([4.0, 4.0, 2.0], [0.5, 0.5, 0.35])
        # bounded, not timed: the writes go in bursts with 2.5 s gaps (param_pacing), more of them on a busy machine
        link.wait_for(lambda: gs.updates >= len(want), 30.0, "every mapped gain sent once")
        assert all(abs(peer.params[k] - v) < 1e-5 for k, v in want.items())
        n = gs.updates
        gs.update([4.04, 4.0, 2.0], [0.5, 0.5, 0.35])  # 1 %: inside the deadband, nothing is sent
        time.sleep(0.2)
        assert gs.updates == n and not gs.errors
    finally:
        gs.stop()
        pc.restore()
    assert peer.params["MC_ROLL_P"] == 6.5


def test_torque_equivalent_rates_reproduce_the_torque():
    import torch
    S = torque_scale(SIH_QUADX)
    P = np.array([0.15, 0.15, 0.2])
    u = torch.tensor([[9.0, 0.05, -0.1, 0.01]], dtype=torch.float64)
    W_hat = np.array([0.3, -0.2, 0.1])
    rates, thrust = rates_setpoint(u, W_hat, S * P, SIH_QUADX)
    assert S * P * (rates - W_hat) == pytest.approx(u[0, 1:].numpy())  # PX4's rate P at Ω = Ω̂
    assert thrust == pytest.approx(9.0 / 20.0)


def test_peer_low_passes_the_yaw_torque_like_px4():
    """PX4 v1.16 (MulticopterRateControl::Run) filters the rate controller's yaw torque with
    a first-order AlphaFilter at MC_YAW_TQ_CUTOFF (2 Hz by default); 0 switches it off. Roll
    and pitch are not filtered."""
    dt = 0.004
    params = {k: float(s.default) for k, s in px4.PARAMS.items()}
    params.update(dict.fromkeys(("MC_ROLLRATE_I", "MC_PITCHRATE_I", "MC_YAWRATE_I", "MC_ROLLRATE_D",
                                 "MC_PITCHRATE_D", "MC_YAWRATE_D"), 0.0))
    assert params["MC_YAW_TQ_CUTOFF"] == 2.0
    e = np.array([0.5, -0.5, 1.0])  # a step of rate error at rest
    P = np.array([params["MC_ROLLRATE_P"], params["MC_PITCHRATE_P"], params["MC_YAWRATE_P"]])
    rc = RateControl(params)
    tau = [rc.update(np.zeros(3), e, dt, landed=False) for _ in range(250)]  # 1 s
    T = 1.0 / (2 * math.pi * 2.0)
    alpha = dt / (T + dt)
    assert tau[0][:2] == pytest.approx(P[:2] * e[:2])             # roll, pitch: unfiltered
    assert tau[0][2] == pytest.approx(alpha * P[2] * e[2])         # yaw: one filter step
    k = int(round(T / dt))                                          # one time constant: 1 − 1/e
    assert tau[k - 1][2] == pytest.approx((1 - (1 - alpha) ** k) * P[2] * e[2])
    assert 0.6 < tau[k - 1][2] / (P[2] * e[2]) < 0.66
    assert tau[-1][2] == pytest.approx(P[2] * e[2], rel=1e-5)
    params["MC_YAW_TQ_CUTOFF"] = 0.0
    rc = RateControl(params)
    assert rc.update(np.zeros(3), e, dt, landed=False) == pytest.approx(P * e)   # off: no lag


def test_gain_bounds_keep_every_mc_value_in_px4s_range():
    S = torque_scale(SIH_QUADX)
    b = mc_gain_bounds(SIH_QUADX, "rates")
    assert b.kW_lo == pytest.approx(S * [0.01, 0.01, 0.0]) and b.kW_hi == pytest.approx(S * [0.5, 0.6, 0.6])
    assert b.kW_hi[2] == pytest.approx(0.24) and np.isinf(b.kR_hi([1, 1, 1])).all()
    ba = mc_gain_bounds(SIH_QUADX, "attitude")
    assert ba.kR_hi([0.5, 0.5, 0.2]) == pytest.approx([6.0, 6.0, 1.0])
    g = np.random.default_rng(0)
    for mode, bounds in (("rates", b), ("attitude", ba)):
        for _ in range(200):
            kR, kW = g.uniform(0.0, 15.0, 3), g.uniform(0.01, 3.0, 3)
            values, clamped = mc_gains(kR, kW, SIH_QUADX, mode)
            for name, v in values.items():
                spec = px4.PARAMS[name]
                assert (spec.lo is None or v >= spec.lo) and (spec.hi is None or v <= spec.hi), (name, v)
            inside = np.all(kW >= bounds.kW_lo) and np.all(kW <= bounds.kW_hi) and np.all(kR <= bounds.kR_hi(kW))
            assert inside == (not clamped), (kR, kW, clamped)
    # the defaults' yaw damping is beyond MC_YAWRATE_P's range: asked 1.25, PX4 gets its max 0.6
    gd = np.asarray(DEFAULT_GAINS)
    _, clamped = mc_gains(gd[6:9], gd[9:12], SIH_QUADX, "rates")
    assert clamped == ["MC_YAWRATE_P 1.25 -> 0.6"]
    kR, kW, notes = b.project(gd[6:9], gd[9:12])
    assert kW[2] == pytest.approx(0.24) and notes == ["k_Ω,z 0.5 outside [0, 0.24] -> 0.24"]
    assert mode_params("rates") == {"MC_YAW_TQ_CUTOFF": 0.0, "MC_BAT_SCALE_EN": 0.0} and mode_params("attitude") == {}

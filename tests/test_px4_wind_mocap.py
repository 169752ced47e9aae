"""The flight environment on PX4: the tasks' wind streamed to the patched SIH, and the mocap
state source fed to EKF2 (px4_bridge/wind.py, mocap.py, environment.py)."""
from __future__ import annotations

import numpy as np
import pytest
from pymavlink import mavutil

from px4_bridge import px4
from px4_bridge.clock import Clock
from px4_bridge.environment import prepare
from px4_bridge.mocap import MocapSource, ekf2_params
from px4_bridge.offboard import OffboardConfig
from px4_bridge.params import OWNED, ParamError
from px4_bridge.telemetry import StateSample, TruthFrame, exp_so3
from px4_bridge.wind import ARRAY_ID, NAME, WindStream, vehicle_has_wind, wind_packet

M = mavutil.mavlink


class FakeLink:
    """Records what the bridge sends; ``truth``/``estimate`` as a MavLink exposes them."""

    def __init__(self):
        self.sent, self.listeners, self.clock = [], [], Clock(1.0)
        self.truth = self.estimate = None
        self.truth_frame = TruthFrame()
        self.truth_frame.set_origin(47.397742, 8.545594, 489.4)   # SIH's home, m AMSL

    def send(self, name, *args):
        self.sent.append((name, args))

    def add_listener(self, fn):
        self.listeners.append(fn)

    def remove_listener(self, fn):
        self.listeners.remove(fn)


class _At:
    """A clock stopped at ``t`` s."""

    def __init__(self, t):
        self.t = t

    def now(self):
        return self.t


class FakeParams:
    def __init__(self, known):
        self.known = known

    def get(self, name):
        if name not in self.known:
            raise ParamError(f"no PARAM_VALUE for {name}")
        return self.known[name]


def test_wind_packet_is_the_wrench_and_its_hold_and_refuses_bad_input():
    data = wind_packet([1.0, -2.0, 0.5, 0.01, 0.02, -0.03], 0.02)
    assert len(data) == 58 and data[:7] == pytest.approx([1.0, -2.0, 0.5, 0.01, 0.02, -0.03, 0.02])
    assert data[7:] == [0.0] * 51
    with pytest.raises(ValueError, match="6 finite numbers"):
        wind_packet([1.0, float("nan"), 0, 0, 0, 0], 0.02)
    with pytest.raises(ValueError, match="6 finite numbers"):
        wind_packet([1.0, 2.0], 0.02)
    with pytest.raises(ValueError, match=r"hold must lie in \(0, 1\]"):
        wind_packet(np.zeros(6), 0.0)


def test_wind_stream_sends_debug_float_array_that_pymavlink_encodes_as_sih_reads_it():
    link = FakeLink()
    ws = WindStream(link, dt=0.005)
    ws.send([2.0, 0.0, 0.0, 0.0, 0.0, 0.04])
    ws.calm()
    assert ws.sent == 2 and ws.peak_force == pytest.approx(2.0) and ws.hold_s == pytest.approx(0.02)
    (name, args), (_, calm) = link.sent
    assert name == "debug_float_array"
    # the same arguments through pymavlink's encoder and decoder: what PX4's mavlink_receiver gets
    mav = M.MAVLink(None, srcSystem=255, srcComponent=190)
    msg = mav.debug_float_array_encode(*args)
    back = mav.decode(bytearray(msg.pack(mav)))
    assert back.get_type() == "DEBUG_FLOAT_ARRAY" and back.array_id == ARRAY_ID
    assert back.name.rstrip("\x00") == NAME
    assert list(back.data[:7]) == pytest.approx([2.0, 0.0, 0.0, 0.0, 0.0, 0.04, 0.02], abs=1e-7)
    assert list(calm[3][:6]) == [0.0] * 6


def test_wind_applies_only_where_the_vehicle_has_the_patch():
    cfg = OffboardConfig()
    tasks = _tasks(wind=True)
    link = FakeLink()
    assert vehicle_has_wind(FakeParams({"SIH_WIND_N": 0.0}))
    assert not vehicle_has_wind(FakeParams({}))
    env = prepare(link, FakeParams({"SIH_WIND_N": 0.0}), cfg, tasks, truth=True)
    assert env.wind is not None and env.wind_requested and env.mocap is None and env.owned == {}
    env = prepare(link, FakeParams({}), cfg, tasks, truth=True)   # an unpatched PX4: calm air, said so
    info = env.info(cfg)
    assert env.wind is None and info["wind_requested"] and not info["wind_applied"]
    env = prepare(link, FakeParams({"SIH_WIND_N": 0.0}), OffboardConfig(wind=False), tasks, truth=True)
    assert env.wind is None
    env = prepare(link, FakeParams({"SIH_WIND_N": 0.0}), cfg, _tasks(wind=False), truth=True)
    assert env.wind is None and not env.wind_requested


def test_mocap_parameters_are_owned_known_and_inside_px4_ranges():
    p = ekf2_params(6.0, 0.002, 0.0035, 0.1, 0.1)
    assert tuple(p) == px4.MOCAP_PARAMS and set(p) <= OWNED
    assert p["EKF2_TAU_POS"] == 0.1 and p["EKF2_TAU_VEL"] == 0.1
    # 0: PX4's own IMU noise stays (not written, not owned for this flight), the order kept
    assert tuple(ekf2_params(6.0, 0.002, 0.0035)) == tuple(k for k in px4.MOCAP_PARAMS
                                                          if k not in ("EKF2_TAU_POS", "EKF2_TAU_VEL"))
    with pytest.raises(ValueError, match=r"backend.ekf2_tau_pos must be 0 \(PX4's value\) or lie in \[0.1, 1\] s"):
        ekf2_params(6.0, 0.002, 0.0035, 0.05, 0.1)
    for name, v in p.items():
        spec = px4.PARAMS[name]
        assert spec.clamp(v) == pytest.approx(v), name
    assert p["EKF2_GPS_CTRL"] == 0 and p["EKF2_EV_CTRL"] == 1 | 2 | 8 and p["EKF2_HGT_REF"] == 3
    assert p["EKF2_RNG_CTRL"] == 0 and p["EKF2_BARO_CTRL"] == 0
    with pytest.raises(ValueError, match=r"backend.mocap_delay_ms must lie in \[0, 300\]"):
        ekf2_params(400.0, 0.002, 0.0035)


def test_mocap_state_source_config_is_checked():
    with pytest.raises(ValueError, match="offboard.state_source must be one of"):
        OffboardConfig(state_source="vicon")
    with pytest.raises(ValueError, match="truth_rate_hz must be >= 30"):
        OffboardConfig(state_source="mocap", truth_rate_hz=0.0)
    with pytest.raises(ValueError, match="backend.mocap_noise_pos must lie in"):
        MocapSource(FakeLink(), noise_pos=0.5)
    from metatune_torch.evaluation.backend import BackendError
    with pytest.raises(BackendError, match="sends no HIL_STATE_QUATERNION"):
        prepare(FakeLink(), FakeParams({}), OffboardConfig(state_source="mocap"), _tasks(False), truth=False)


def test_mocap_sends_each_truth_sample_once_as_vision_odometry_with_the_stated_noise():
    link = FakeLink()
    src = MocapSource(link, noise_pos=0.002, noise_att=0.0035, seed=3).start()
    assert link.listeners == [src._on_message]
    R0 = exp_so3(np.array([0.1, -0.2, 0.3]))
    n = 3000
    pos, att = [], []
    for i in range(n):
        link.truth = StateSample(10.0 + i * 0.02, 5.0 + i * 0.02, np.array([1.0, 2.0, -3.0]), np.zeros(3), R0,
                                 np.zeros(3), "hil_state")
        link.estimate = StateSample(10.0 + i * 0.02, 5.001 + i * 0.02, np.zeros(3), np.zeros(3), np.eye(3),
                                    np.zeros(3), "odometry")
        link.clock = _At(5.003 + i * 0.02)   # the truth is handled 3 ms after it arrived
        msg = type("Msg", (), {"get_type": lambda self: "HIL_STATE_QUATERNION"})()
        src._on_message(msg)
        src._on_message(msg)     # the same sample again (another listener call): not sent twice
        name, a = link.sent[-1]
        assert a[15] == (1 if i >= n // 2 else 0)    # reset_counter, bumped once by reset()
        if i == n // 2 - 1:
            src.reset()
        assert name == "odometry" and a[1] == M.MAV_FRAME_LOCAL_NED and a[16] == M.MAV_ESTIMATOR_TYPE_VISION
        assert np.isnan(a[7:13]).all()   # no velocity, no rates: position and attitude only
        pos.append(a[3:6])
        from px4_bridge.convert import quat_to_R
        dR = R0.T @ quat_to_R(a[6])
        att.append([dR[2, 1], dR[0, 2], dR[1, 0]])
    assert src.sent == n == len(link.sent)
    pos, att = np.asarray(pos), np.asarray(att)
    # x, y local NED; z as EKF2 v1.16 reads a vision height: minus the altitude (origin 489.4 m AMSL)
    assert np.allclose(pos.mean(0), [1.0, 2.0, -3.0 - 489.4], atol=3e-4)
    assert np.allclose(pos.std(0), 0.002, rtol=0.1) and np.allclose(att.std(0), 0.0035, rtol=0.1)
    # the ages it records: vehicle now (bridge clock − the estimate's delivery offset) − sample time
    st = src.age_stats()
    # (estimate delivered 1 ms after its sample: vehicle now = 5.003 + 4.999 + i 0.02; age 2 ms)
    assert st["n"] == n and st["p5"] == pytest.approx(2.0, abs=1e-6) and st["p95"] == pytest.approx(2.0, abs=1e-6)
    src.stop()
    assert link.listeners == []
    again = MocapSource(FakeLink(), seed=3)
    assert np.allclose(again.rng.normal(0, 0.002, 3), np.random.default_rng(3).normal(0, 0.002, 3))


def _tasks(wind: bool):
    from metatune_torch.evaluation.grid import cell_tasks
    return cell_tasks([(2.0, 2 if wind else 0, "circle_2d")], [0], 40, 0.005)


def test_a_sitl_for_the_mocap_source_boots_with_a_short_ekf_horizon():
    """EKF2's horizon (EKF2_DELAY_MAX) is read only at boot: the SITL the package starts for the
    mocap source gets it through PX4's PX4_PARAM_<name> start-up variables; PX4's GPS set-up keeps
    PX4's (its GPS delay must fit in the horizon)."""
    from px4_bridge.mocap import BOOT_PARAMS, boot_env
    from px4_bridge.sitl import SitlProcess
    env = boot_env("mocap")
    assert env == {"PX4_PARAM_EKF2_DELAY_MAX": "20", "PX4_PARAM_EKF2_ASP_DELAY": "0"}
    assert boot_env("gps") == {}
    # the horizon holds the mocap's own delay (EKF2_EV_DELAY)
    assert BOOT_PARAMS["EKF2_DELAY_MAX"] >= OffboardConfig().mocap_delay_ms
    sitl = SitlProcess("/nonexistent-px4", extra_env=env)
    assert {k: sitl.env()[k] for k in env} == env

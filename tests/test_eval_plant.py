"""The evaluation plant (evaluation/plant.py) and the sim backend's crash handling."""
from __future__ import annotations

import math

import pytest
import torch

from metatune_torch import layout as L
from metatune_torch.artefact import Artefact
from metatune_torch.closed_loop import CrashCriteria
from metatune_torch.disturbances import WindProfile
from metatune_torch.dynamics import QuadrotorDynamics, fill_delay_line, plant_parameters
from metatune_torch.evaluation.plant import EvalPlant, PlantParams, allocation_matrix, mix_quad_x
from metatune_torch.evaluation.sim_backend import SimBackend, tick_crash_flags
from metatune_torch.gains import DEFAULT_GAINS
from metatune_torch.measurement import NoisyMeasurement
from metatune_torch.online import OnlineController
from metatune_torch.so3 import exp_so3
from metatune_torch.tasks import SensorNoise, make_tasks
from metatune_torch.vehicles import SIH_QUADX as V

torch.set_num_threads(1)
F64 = torch.float64
K_YAW = V.max_rotor_torque / V.max_rotor_thrust
IDEAL = PlantParams(physics_dt=0.005, latency=0.0, motor_tau=0.0, drag=0.0, angular_damping=0.0, saturate=False)


def level_state(B, p=(0.0, 0.0, -2.0), v=(0.0, 0.0, 0.0)):
    x = torch.zeros(B, 18, dtype=F64)
    x[:, L.X_P] = torch.tensor(p, dtype=F64)
    x[:, L.X_V] = torch.tensor(v, dtype=F64)
    x[:, L.X_R] = torch.eye(3, dtype=F64).reshape(9)
    return x


def hover_cmd(B):
    return torch.tensor([[V.hover_thrust, 0.0, 0.0, 0.0]] * B, dtype=F64)


def default_artefact(gains=DEFAULT_GAINS):
    return Artefact(mode="test", vehicle=V, dt=0.005, gains=torch.tensor(gains, dtype=F64))


# -- mixer -----------------------------------------------------------------------------------

def test_mixer_is_the_exact_inverse_when_the_wrench_fits():
    g = torch.Generator().manual_seed(0)
    cmd = torch.cat((8 + 4 * torch.rand(64, 1, generator=g, dtype=F64),
                     0.2 * (torch.rand(64, 3, generator=g, dtype=F64) - 0.5)), -1)
    T = mix_quad_x(cmd, V.arm, K_YAW, V.max_rotor_thrust)
    assert bool(((T > 0) & (T < V.max_rotor_thrust)).all())
    torch.testing.assert_close(T @ allocation_matrix(V.arm, K_YAW).T, cmd, rtol=0, atol=1e-12)


def test_mixer_saturation_keeps_roll_pitch_then_thrust_and_clips_yaw():
    A = allocation_matrix(V.arm, K_YAW)
    cmd = torch.tensor([[19.0, 1.0, 0.5, 0.2],    # thrust + roll/pitch too much: thrust gives way
                        [2.0, 0.0, 0.0, 0.3],     # yaw beyond what 2 N of thrust allows
                        [10.0, 5.0, 0.0, 0.0]],   # roll beyond the rotor range: scaled down
                       dtype=F64)
    T = mix_quad_x(cmd, V.arm, K_YAW, V.max_rotor_thrust)
    w = T @ A.T
    assert bool(((T >= 0) & (T <= V.max_rotor_thrust)).all())
    torch.testing.assert_close(w[0, 1:3], cmd[0, 1:3])            # roll/pitch kept
    assert w[0, 0] < cmd[0, 0] and w[0, 3] < cmd[0, 3]             # thrust then yaw gave way
    torch.testing.assert_close(w[1, :3], cmd[1, :3])               # thrust kept, yaw clipped
    assert 0 < w[1, 3] < cmd[1, 3]
    assert w[2, 1] == pytest.approx(V.arm * 2 * V.max_rotor_thrust)  # the largest roll torque there is
    unlimited = mix_quad_x(cmd, V.arm, K_YAW, None)
    torch.testing.assert_close(unlimited @ A.T, cmd)


# -- physics ---------------------------------------------------------------------------------

def test_hover_is_an_equilibrium():
    p = EvalPlant(V, PlantParams(), 2)
    x0 = level_state(2)
    p.reset(x0)
    for _ in range(100):
        p.step(hover_cmd(2), torch.zeros(2, 6, dtype=F64), 0.005)
    assert p.time == pytest.approx(0.5)
    torch.testing.assert_close(p.state, x0, rtol=0, atol=1e-12)


def test_ideal_plant_is_the_training_model():
    """Without lag, drag, damping, latency and limits, and with one substep per tick, the
    scheme is the training model's exactly: frames, signs and the mixer agree."""
    g = torch.Generator().manual_seed(1)
    B = 4
    x = level_state(B)
    x[:, L.X_W] = 0.5 * torch.randn(B, 3, generator=g, dtype=F64)
    plant, dyn = EvalPlant(V, IDEAL, B), QuadrotorDynamics(V, 0.005, motor_lag=False)
    plant.reset(x)
    # the training model's state: actuated wrench, delay line and a plant without drag or damping
    par = plant_parameters(V, 0.005, B, drag=0.0, angular_damping=0.0, motor_lag=False)
    x = fill_delay_line(torch.cat((x, torch.zeros(B, 4 + L.MAX_DELAY * L.Y_DIM, dtype=F64), par), -1))
    for _ in range(100):  # commands the rotors can meet: the training model's rotor limits never bind
        u = torch.cat((9 + torch.rand(B, 1, generator=g, dtype=F64),
                       0.05 * torch.randn(B, 3, generator=g, dtype=F64)), -1)
        d = 0.3 * torch.randn(B, 6, generator=g, dtype=F64)
        x = dyn.step(x, u, d)
        plant.step(u, d, 0.005)
    torch.testing.assert_close(plant.state, x[:, :L.X_BODY_DIM], rtol=0, atol=1e-9)


def test_motor_lag_saturation_and_drag_are_the_documented_ones():
    B = 1
    p = EvalPlant(V, PlantParams(), B)
    p.reset(level_state(B, v=(4.0, 0.0, 0.0)))
    T0 = p.rotor_thrust.clone()
    cmd = torch.tensor([[14.0, 0.0, 0.0, 0.0]], dtype=F64)
    p.step(cmd, torch.zeros(B, 6, dtype=F64), V.motor_tau)          # one time constant
    torch.testing.assert_close(p.rotor_thrust, T0 + (3.5 - T0) * (1 - math.exp(-1)), rtol=0, atol=1e-12)
    T1 = p.rotor_thrust.clone()
    p.step(torch.tensor([[40.0, 0.0, 0.0, 0.0]], dtype=F64), torch.zeros(B, 6, dtype=F64), 0.1)
    # saturated command: the rotors head for max_rotor_thrust, never beyond
    tmax = V.max_rotor_thrust
    torch.testing.assert_close(p.rotor_thrust, tmax + (T1 - tmax) * math.exp(-0.1 / V.motor_tau), rtol=0, atol=1e-12)

    # linear drag: level, hover thrust, horizontal velocity decays as exp(−drag t / m)
    p.reset(level_state(B, v=(4.0, 0.0, 0.0)))
    for _ in range(100):
        p.step(hover_cmd(B), torch.zeros(B, 6, dtype=F64), 0.005)
    assert float(p.state[0, 3]) == pytest.approx(4.0 * math.exp(-0.5 * V.drag / V.mass), rel=1e-3)


def test_measurement_latency_reads_the_older_state():
    B = 1
    for latency, substeps_back in ((0.005, 5), (0.002, 2), (0.0, 0)):
        p = EvalPlant(V, PlantParams(latency=latency), B)
        fine = EvalPlant(V, PlantParams(latency=0.0), B)
        x0 = level_state(B)
        p.reset(x0), fine.reset(x0)
        cmd = torch.tensor([[12.0, 0.02, -0.01, 0.005]], dtype=F64)
        hist = [fine.state]
        for _ in range(3):
            p.step(cmd, torch.zeros(B, 6, dtype=F64), 0.005)
            for _ in range(5):
                fine.step(cmd, torch.zeros(B, 6, dtype=F64), 0.001)
                hist.append(fine.state)
        y = p.measure(torch.zeros(B, 9, dtype=F64))
        want = NoisyMeasurement().step(hist[-1 - substeps_back], torch.zeros(B, 9, dtype=F64))
        torch.testing.assert_close(y, want, rtol=0, atol=1e-12)
    noise = torch.tensor([[0.01, 0.0, 0.0, 0.0, 0.0, 0.02, 0.1, 0.0, 0.0]], dtype=F64)
    y = p.measure(noise)
    assert float(y[0, 0] - p.state[0, 0]) == pytest.approx(0.01)
    torch.testing.assert_close(L.mat(y[:, L.Y_R]), L.mat(p.state[:, L.X_R]) @ exp_so3(noise[:, 3:6]))


def test_the_training_model_flies_like_the_plant_also_in_fast_flight():
    """Same controller (default gains) on both plants for 1 s, no noise: hover identical, and
    at 0.5 and 4 m/s within millimetres: the training model now carries the plant's drag,
    rotor limits, motor lag and latency (before it did, the 4 m/s flights ended > 15 cm apart
    and the plant tracked 5× worse)."""
    N, B = 200, 3
    tasks = make_tasks(["circle_2d"] * B, [0.0, 0.5, 4.0], [WindProfile()] * B, N, noise=SensorNoise(0, 0, 0))
    art = default_artefact()
    ctrl, dyn, meas = OnlineController(art, B, N), QuadrotorDynamics(V, 0.005), NoisyMeasurement()
    xs = [tasks.x0]
    for k in range(N - 1):
        x = xs[-1]
        u = ctrl.step(meas.step(x, tasks.noise[:, k]), tasks.ref[:, k], tasks.task_features[:, k])
        xs.append(dyn.step(x, u, tasks.dist[:, k]))
    train = torch.stack(xs, 1)                      # x_0 .. x_{N-1}, as the backend logs them
    log = SimBackend().fly(art, tasks)
    assert not bool(log.crashed.any())
    gap = (log.pos[:, -1] - train[:, -1, L.X_P]).norm(dim=-1)
    assert float(gap[0]) < 1e-9
    assert float(gap[1]) < 0.002   # measured 0.16 mm
    assert float(gap[2]) < 0.02    # measured 4.3 mm
    # and the fast flight tracks as well (or as badly) on the plant as on the training model
    err = lambda pos: (pos - tasks.ref[:, :, L.R_P]).norm(dim=-1).amax(-1)  # noqa: E731
    ratio = float(err(log.pos)[2]) / float(err(train[..., L.X_P])[2])
    assert 0.9 < ratio < 1.1       # measured 0.99


# -- crashes ---------------------------------------------------------------------------------

def test_nonfinite_command_freezes_only_that_vehicle():
    p = EvalPlant(V, PlantParams(), 3)
    p.reset(level_state(3))
    cmd = hover_cmd(3)
    cmd[0, 0] += 1.0
    cmd[1, 1] = float("nan")
    p.step(cmd, torch.zeros(3, 6, dtype=F64), 0.005)
    assert p.nonfinite.tolist() == [False, True, False]
    assert bool(torch.isfinite(p.state).all()) and bool(torch.isfinite(p.measure(torch.zeros(3, 9, dtype=F64))).all())
    torch.testing.assert_close(p.state[1], level_state(1)[0])
    assert float(p.state[0, 5]) < 0  # the vehicle with extra thrust climbs (NED: v_z < 0)


def test_tick_crash_flags_match_crash_criteria():
    g = torch.Generator().manual_seed(3)
    B, N = 5, 7
    x = level_state(B)[:, None].repeat(1, N + 1, 1)
    x[..., L.X_P] += 3 * torch.randn(B, N + 1, 3, generator=g, dtype=F64)
    x[1, 4, L.X_R] = torch.tensor([1.0, 0, 0, 0, -1, 0, 0, 0, -1], dtype=F64)  # upside down
    x[2, 2, 0] = float("nan")
    ref = torch.zeros(B, N, 25, dtype=F64)
    crit = CrashCriteria(max_pos_error=5.0)
    want = crit.flags(x, ref)
    got = torch.stack([tick_crash_flags(crit, x[:, k], ref[:, min(k, N - 1)]) for k in range(N + 1)], 1)
    assert torch.equal(got, want)


def test_backend_detects_crashes_and_the_rest_of_the_batch_flies_on():
    N = 80
    winds = [WindProfile(),
             WindProfile(torque=3.0, torque_dir=(1.0, 0.0, 0.0)),       # flips it: tilt > 90°
             WindProfile(force=60.0, force_dir=(1.0, 0.0, 0.0))]         # blown away: error > 2 m
    tasks = make_tasks(["circle_2d"] * 3, [2.0] * 3, winds, N, seed=0)
    be = SimBackend(crash=CrashCriteria(max_pos_error=2.0))
    log = be.fly(default_artefact(), tasks)
    assert log.crashed.tolist() == [False, True, True]
    assert int(log.crash_step[0]) == N and 0 < int(log.crash_step[1]) < N and 0 < int(log.crash_step[2]) < N
    assert bool(torch.isfinite(log.pos).all()) and bool(torch.isfinite(log.att).all())
    k1 = int(log.crash_step[1])
    assert float(log.att[1, k1, 8]) < 0                                       # R33 < 0: beyond 90°
    assert float((log.pos[2, int(log.crash_step[2])] - log.pos_ref[2, int(log.crash_step[2])]).norm()) > 2.0
    # frozen after the crash
    torch.testing.assert_close(log.pos[1, k1 + 1:], log.pos[1, k1 + 1:k1 + 2].expand(N - k1 - 1, 3))
    alone = be.fly(default_artefact(), tasks.split([0]))
    torch.testing.assert_close(alone.pos[0], log.pos[0], rtol=0, atol=1e-12)


def test_backend_nan_gains_crash_at_once_and_stay_finite():
    tasks = make_tasks(["figure8"] * 2, [3.0] * 2, [WindProfile()] * 2, 20, seed=0)
    g = list(DEFAULT_GAINS)
    g[6] = float("nan")
    log = SimBackend().fly(default_artefact(tuple(g)), tasks)
    assert log.crashed.all() and log.crash_step.tolist() == [0, 0]
    assert bool(torch.isfinite(log.pos).all())


def test_backend_rejects_a_different_control_period():
    tasks = make_tasks(["circle_2d"], [2.0], [WindProfile()], 10, dt=0.01)
    with pytest.raises(ValueError, match="artefact.dt"):
        SimBackend().fly(default_artefact(), tasks)


def test_plant_params_name_the_bad_field():
    with pytest.raises(ValueError, match="plant.latency"):
        PlantParams(latency=-0.001)
    with pytest.raises(ValueError, match="plant.physics_dt"):
        PlantParams(physics_dt=0.0)
    with pytest.raises(ValueError, match="backend.plant_params"):
        SimBackend(plant_params={"latncy": 0.0})

"""The float64 numpy path of the flown loop (``metatune_torch.online_fast``) reproduces the
torch modules it stands in for: ``ExtendedStateObserver.step`` (motor lag, rotor
saturation), ``predicted_measurement``, ``GeometricController.step`` (limits: drag
feed-forward, thrust / tilt bounds, f >= 0, yaw clamp) to 1e-12, on random states that
drive every branch; and ``OnlineController`` gives the same commands with either engine."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from metatune_torch import layout as L
from metatune_torch.allocation import mix_quad_x
from metatune_torch.artefact import Artefact
from metatune_torch.closed_loop import ClosedLoop, loop_settings
from metatune_torch.controller import ControllerLimits, GeometricController
from metatune_torch.disturbances import WindProfile
from metatune_torch.evaluation.plant import EvalPlant, PlantParams
from metatune_torch.gains import DEFAULT_GAINS
from metatune_torch.observer import ESOShape, ExtendedStateObserver
from metatune_torch.online import OnlineController
from metatune_torch.online_fast import FastLoop, exp_so3, mix_quad_x as mix_np
from metatune_torch.policy import GainPolicy
from metatune_torch.so3 import exp_so3 as exp_t
from metatune_torch.tasks import make_tasks
from metatune_torch.vehicles import SIH_QUADX, X500

TOL = 1e-12


def _rot(g, B, scale=1.0):
    return exp_t(torch.as_tensor(g.normal(0, scale, (B, 3))))


def _xh(g, B, big=False):
    xh = torch.zeros(B, L.XH_DIM, dtype=torch.float64)
    s = 3.0 if big else 0.3
    xh[:, L.XH_P] = torch.as_tensor(g.normal(0, 2, (B, 3)))
    xh[:, L.XH_V] = torch.as_tensor(g.normal(0, s * 3, (B, 3)))
    xh[:, L.XH_DF] = torch.as_tensor(g.normal(0, s * 5, (B, 3)))
    xh[:, L.XH_R] = _rot(g, B, 0.5 if big else 0.1).reshape(B, 9)
    xh[:, L.XH_W] = torch.as_tensor(g.normal(0, s * 4, (B, 3)))
    xh[:, L.XH_DT] = torch.as_tensor(g.normal(0, s * 0.2, (B, 3)))
    xh[:, L.XH_U] = torch.as_tensor(np.c_[g.uniform(0, 20, B), g.normal(0, 0.3, (B, 3))])
    return xh


def _u(g, B, big):
    s = 3.0 if big else 0.1
    return torch.as_tensor(np.c_[g.uniform(0, 30 if big else 12, B), g.normal(0, s, (B, 2)), g.normal(0, s / 4, B)])


@pytest.mark.parametrize("vehicle", [SIH_QUADX, X500])
@pytest.mark.parametrize("saturation", [True, False])
@pytest.mark.parametrize("motor_lag", [True, False])
def test_observer_step_and_prediction(vehicle, saturation, motor_lag):
    g = np.random.default_rng(1)
    obs = ExtendedStateObserver(vehicle, 0.005, ESOShape(), motor_lag=motor_lag, saturation=saturation)
    fast = FastLoop(obs, GeometricController(vehicle))
    B = 256
    for big in (False, True):
        xh, u = _xh(g, B, big), _u(g, B, big)
        # measurements near the prediction (linear zone) and far from it (fal's tails)
        y = obs.predicted_measurement(xh).clone()
        y[:, L.Y_P] += torch.as_tensor(g.normal(0, 0.5 if big else 0.01, (B, 3)))
        y[:, L.Y_R] = (L.mat(y[:, L.Y_R]) @ _rot(g, B, 0.5 if big else 0.01)).reshape(B, 9)
        psi = torch.as_tensor(g.uniform(1, 60, (B, 6)))
        want = obs.step(xh, u, y, psi)
        got = fast.observe(xh.numpy(), u.numpy(), y.numpy(), psi.numpy())
        np.testing.assert_allclose(got, want.numpy(), rtol=0, atol=TOL)
        np.testing.assert_allclose(fast.predicted_measurement(xh.numpy()), obs.predicted_measurement(xh).numpy(),
                                   rtol=0, atol=TOL)
        for b in range(0, B, 8):  # the one-vehicle path on plain floats
            one = fast.observe1(xh[b].tolist(), u[b].tolist(), y[b].tolist(), psi[b].tolist())
            np.testing.assert_allclose(one, want[b].numpy(), rtol=0, atol=TOL)
            np.testing.assert_allclose(fast.predicted_measurement1(xh[b].tolist()),
                                       obs.predicted_measurement(xh[b:b + 1])[0].numpy(), rtol=0, atol=TOL)
    if saturation:  # the saturated branch really was taken
        sat = (mix_quad_x(u, obs.arm, obs.k_yaw, obs.t_max) @ obs._consts(u)[4].T - u).abs().max()
        assert float(sat) > 1.0


def test_mixer_and_exp_match_their_torch_definitions():
    g = np.random.default_rng(2)
    for scale in (1e-4, 0.05, 0.3, 2.0):  # both sides of the Taylor switch at θ² = 1e-2
        phi = torch.as_tensor(g.normal(0, scale, (200, 3)))
        np.testing.assert_allclose(exp_so3(phi.numpy()), exp_t(phi).numpy(), rtol=0, atol=TOL)
    cmd = _u(g, 500, True)
    cmd[:10, 1:] = 0.0  # pure collective (spread floor)
    np.testing.assert_allclose(mix_np(cmd.numpy(), 0.2, 0.02, 5.0), mix_quad_x(cmd, 0.2, 0.02, 5.0).numpy(),
                               rtol=0, atol=TOL)


@pytest.mark.parametrize("limits", [ControllerLimits(), ControllerLimits(drag_ff=False, tilt_max_deg=30.0,
                                                                         yaw_torque_max=0.02), None])
def test_controller_step_and_desired_attitude(limits):
    g = np.random.default_rng(3)
    ctl = GeometricController(SIH_QUADX, limits)
    fast = FastLoop(ExtendedStateObserver(SIH_QUADX, 0.005), ctl)
    B = 256
    for big in (False, True):
        xh = _xh(g, B, big)
        r = torch.zeros(B, L.REF_DIM, dtype=torch.float64)
        r[:, L.R_P] = torch.as_tensor(g.normal(0, 2, (B, 3)))
        r[:, L.R_V] = torch.as_tensor(g.normal(0, 3, (B, 3)))
        r[:, L.R_A] = torch.as_tensor(g.normal(0, 8 if big else 1, (B, 3)))
        r[:, L.R_YAW] = torch.as_tensor(g.uniform(-3, 3, (B, 1)))
        r[:, L.R_W.start:L.R_DW.stop] = torch.as_tensor(g.normal(0, 1, (B, 6)))
        theta = torch.as_tensor(np.asarray(DEFAULT_GAINS[:12]) * g.uniform(0.5, 2, (B, 12)))
        u, Rd = fast.control(xh.numpy(), r.numpy(), theta.numpy())
        np.testing.assert_allclose(u, ctl.step(xh, r, theta).numpy(), rtol=0, atol=TOL)
        np.testing.assert_allclose(Rd, ctl.desired(xh, r, theta).numpy(), rtol=0, atol=TOL)
        for b in range(B):  # the one-vehicle path on plain floats
            u1, Rd1 = fast.control1(xh[b].tolist(), r[b].tolist(), theta[b].tolist())
            np.testing.assert_allclose(u1, u[b], rtol=0, atol=TOL)
            np.testing.assert_allclose(np.reshape(Rd1, (3, 3)), Rd[b], rtol=0, atol=TOL)
    if limits is not None:  # the bounds were hit: yaw clamped, some f = 0
        assert np.isclose(np.abs(u[:, 3]).max(), limits.yaw_torque_max) and (u[:, 0] == 0).any()


def _artefacts():
    settings = loop_settings(ClosedLoop.default(SIH_QUADX, 0.005))
    torch.manual_seed(0)
    return [Artefact(mode="adj_fixed", vehicle=SIH_QUADX, dt=0.005, gains=torch.tensor(DEFAULT_GAINS), loop=settings),
            Artefact(mode="metatune", vehicle=SIH_QUADX, dt=0.005, policy=GainPolicy().double(),
                     loop=dict(settings, rate_limit=0.05))]


@pytest.mark.parametrize("which", [0, 1], ids=["fixed", "policy"])
def test_online_controller_engines_fly_the_same(which):
    """A 4 m/s circle on the evaluation plant, every 7th tick coasted (y=None): both engines
    give the same commands, estimates and gains along the whole flight."""
    art = _artefacts()[which]
    n = 400
    tasks = make_tasks(["circle_2d"], [4.0], [WindProfile()], n, dt=0.005)
    runs = {}
    for engine in ("torch", "numpy"):
        ctl = OnlineController(art, 1, engine=engine)
        assert ctl.engine == engine
        plant = EvalPlant(SIH_QUADX, PlantParams(physics_dt=0.005, latency=0.0), 1)
        plant.reset(tasks.x0[:, :L.X_BODY_DIM])
        zero_n, zero_d = torch.zeros(1, 9, dtype=torch.float64), torch.zeros(1, 6, dtype=torch.float64)
        us, xhs = [], []
        for k in range(n):
            y = None if (k % 7 == 6) else plant.measure(zero_n)
            u = ctl.step(y, tasks.ref[:, k], tasks.task_features[:, k])
            plant.step(u, zero_d, 0.005)
            us.append(u.clone())
            xhs.append(ctl.xh.clone())
        runs[engine] = torch.cat(us), torch.cat(xhs), ctl.gains.clone()
    (u_t, x_t, g_t), (u_n, x_n, g_n) = runs["torch"], runs["numpy"]
    assert float((u_t - u_n).abs().max()) < 1e-10 and float((x_t - x_n).abs().max()) < 1e-10
    assert float((g_t - g_n).abs().max()) < 1e-10
    assert float(u_t[:, 0].std()) > 0.1  # it flew


def test_auto_engine_falls_back_to_torch_where_numpy_does_not_apply():
    art = _artefacts()[0]
    assert OnlineController(art, 1).engine == "numpy"
    assert OnlineController(art, 1, dtype=torch.float32).engine == "torch"
    with pytest.raises(ValueError, match="engine"):
        OnlineController(art, 1, dtype=torch.float32, engine="numpy")

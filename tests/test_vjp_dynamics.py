"""Hand-written ``QuadrotorDynamics.vjp`` (float64), and what the step does with its state.

Every case is compared with autograd; finite differences (``gradcheck``, the slow part)
run on small batches whose rows are the special cases side by side. Every batch holds
per-task different physical parameters (PAR block), and the lag runs both with ``a < 1``
and with ``a = 1``.
"""
import math

import pytest
import torch
from vjp_check import check_vjp

from metatune_torch import layout as L
from metatune_torch.allocation import mix_quad_x
from metatune_torch.dynamics import QuadrotorDynamics, fill_delay_line, plant_parameters
from metatune_torch.measurement import measured_part
from metatune_torch.so3 import _SMALL, exp_so3
from metatune_torch.vehicles import SIH_QUADX, VehicleParams

B = 5
DT = torch.float64
STEP_DT = 0.02  # s
THETA_SMALL = math.sqrt(_SMALL)  # |dt Ω⁺| where exp_so3 switches branch
# distinct principal inertias so every term of Ω × JΩ is exercised
ASYM = VehicleParams(name="asym", mass=1.3, inertia=(0.021, 0.034, 0.052))
# |dt Ω⁺| targets need holding torques beyond the default rotors' yaw authority: these
# cases fly big rotors at half range, so the command is met exactly (checked below)
BIG_TMAX, BIG_ROTOR = 20.0, 10.0


def P(s):
    """The slice ``s`` of the plant state (inside PAR) as a slice of the PAR block itself."""
    return slice(s.start - L.X_PAR.start, s.stop - L.X_PAR.start)


def _dirs(gen):
    v = torch.randn(B, 3, generator=gen, dtype=DT)
    return v / v.norm(dim=-1, keepdim=True)


def _par(veh, gen, lag, t_max=None):
    """Per-task randomised parameters around ``veh``; ``lag``: a < 1 per task, or a = 1."""
    r = lambda *s: torch.rand(*s, generator=gen, dtype=DT)  # noqa: E731
    par = plant_parameters(
        veh, STEP_DT, B, mass=veh.mass * (0.8 + 0.4 * r(B)),
        inertia=torch.tensor(veh.inertia, dtype=DT) * (0.8 + 0.4 * r(B, 3)),
        drag=2.0 * r(B), angular_damping=0.05 * r(B), motor_tau=0.01 + 0.08 * r(B),
        t_max=(4.0 + 2.0 * r(B)) if t_max is None else t_max,
        delay_steps=torch.randint(0, L.MAX_DELAY + 1, (B,), generator=gen), motor_lag=lag)
    if lag:
        assert bool(((par[:, P(L.X_LAG)] > 0.1) & (par[:, P(L.X_LAG)] < 0.9)).all())
    else:
        assert bool((par[:, P(L.X_LAG)] == 1).all())
    return par


def _holding_torque(W, dtau, J, c_W):
    """Body torque (N·m) that makes Ω⁺ = Ω exactly in the model (damping included), given d_τ."""
    return torch.cross(W, J * W, dim=-1) + c_W * W - dtau


TARGET_KINDS = {"tiny_step": 1e-8, "below_threshold": THETA_SMALL * (1 - 1e-6),
                "above_threshold": THETA_SMALL * (1 + 1e-6)}


def _case(kind, veh, gen, lag=True):
    par = _par(veh, gen, lag, t_max=BIG_TMAX if kind in TARGET_KINDS else None)
    m, J, c_W, t_max = par[:, P(L.X_MASS)], par[:, P(L.X_INERTIA)], par[:, P(L.X_ANGDAMP)], par[:, P(L.X_TMAX)]
    g = veh.gravity
    p = torch.randn(B, 3, generator=gen, dtype=DT)
    v = torch.randn(B, 3, generator=gen, dtype=DT)
    R = exp_so3(1.5 * torch.randn(B, 3, generator=gen, dtype=DT))
    W = 2.0 * torch.randn(B, 3, generator=gen, dtype=DT)
    f = m * g + torch.randn(B, 1, generator=gen, dtype=DT)
    tau = 0.1 * torch.randn(B, 3, generator=gen, dtype=DT)
    d = torch.randn(B, 6, generator=gen, dtype=DT) * torch.tensor([1.0] * 3 + [0.05] * 3, dtype=DT)
    sign = torch.where(torch.rand(B, 1, generator=gen, dtype=DT) < 0.5, -1.0, 1.0)
    target = TARGET_KINDS.get(kind)  # wanted |dt Ω⁺|, reached by choosing Ω ∥ Ω⁺ and the holding torque
    if kind == "random":
        pass
    elif kind == "zero_rate":  # Ω = 0 exactly, Ω⁺ ≠ 0
        W = torch.zeros(B, 3, dtype=DT)
    elif kind == "zero_rate_and_step":  # Ω = Ω⁺ = 0 exactly: exp_so3 at phi = 0
        W = torch.zeros(B, 3, dtype=DT)
        tau = torch.zeros(B, 3, dtype=DT)
        d[:, L.D_TAU] = 0.0
    elif kind == "hover":  # R = I, v = 0, f = m g (each task's own m), no rate, torque or disturbance
        R = torch.eye(3, dtype=DT).expand(B, 3, 3).clone()
        v, W, tau, d = torch.zeros(B, 3, dtype=DT), torch.zeros(B, 3, dtype=DT), torch.zeros(B, 3, dtype=DT), torch.zeros(B, 6, dtype=DT)
        f = m * g
    elif kind in ("yaw_pi", "yaw_minus_pi"):
        s = 1.0 if kind == "yaw_pi" else -1.0
        R = exp_so3(torch.tensor([0.0, 0.0, s * math.pi], dtype=DT)).expand(B, 3, 3).clone()
    elif kind == "sat_roll":  # roll wider than the rotor range (> 2 arm t_max): scaled down
        tau[:, 0:1] = 5.0 * veh.arm * t_max * sign
    elif kind == "sat_collective":  # more than four full rotors: the collective gives way
        f = 4 * t_max + 3.0 + torch.rand(B, 1, generator=gen, dtype=DT)
    elif kind == "low_collective":  # negative thrust with roll/pitch torque: collective raised
        f = -1.0 - torch.rand(B, 1, generator=gen, dtype=DT)
        tau[:, 0:2] *= 5.0
    elif kind == "sat_yaw":  # yaw beyond the headroom: clipped
        tau[:, 2:3] = 0.5 * sign
    elif target is not None:
        W = (target / STEP_DT) * _dirs(gen)
        f = torch.full((B, 1), 4 * BIG_ROTOR, dtype=DT)
        tau = _holding_torque(W, d[:, L.D_TAU], J, c_W)
    else:
        raise ValueError(kind)
    u = torch.cat((f, tau), dim=-1)
    # the actuated wrench state: equal to the command where a case needs the command to
    # reach the body exactly (targets above); off it elsewhere, so the lag is exercised
    u_a = u.clone() if target is not None else u + 0.3 * torch.randn(B, 4, generator=gen, dtype=DT)
    buf = torch.randn(B, L.MAX_DELAY * L.Y_DIM, generator=gen, dtype=DT)
    x = torch.cat((p, v, R.reshape(B, 9), W, u_a, buf, par), dim=-1)
    return x, u, d, target


KINDS = ["random", "zero_rate", "zero_rate_and_step", "hover", "yaw_pi", "yaw_minus_pi",
         "tiny_step", "below_threshold", "above_threshold",
         "sat_roll", "sat_collective", "low_collective", "sat_yaw"]


def _delivered(dyn, x, u):
    """The allocated wrench (B,4) the rotors are asked for at the state's t_max."""
    return mix_quad_x(u, dyn.arm, dyn.k_yaw, x[:, L.X_TMAX]) @ dyn.allocation(x).T


@pytest.mark.parametrize("lag", [True, False], ids=["lag", "no_lag"])
@pytest.mark.parametrize("veh", [SIH_QUADX, ASYM], ids=lambda v: v.name)
@pytest.mark.parametrize("kind", KINDS)
def test_dynamics_vjp(kind, veh, lag):
    dyn = QuadrotorDynamics(veh, STEP_DT)
    x, u, d, target = _case(kind, veh, torch.Generator().manual_seed(0), lag)
    w = _delivered(dyn, x, u)
    if target is not None:  # the case really sits on the intended side of the series switch
        torch.testing.assert_close(w, u, rtol=0, atol=1e-12)  # unsaturated: the command is met
        t2 = ((STEP_DT * dyn.step(x, u, d)[:, L.X_W]) ** 2).sum(-1)
        # (rtol: τ is built to cancel Ω × JΩ + c_Ω Ω + d_τ, which leaves round-off)
        assert torch.allclose(t2.sqrt(), torch.full_like(t2, target), rtol=1e-6, atol=0)
        if kind == "below_threshold":
            assert (t2 < _SMALL).all()
        if kind == "above_threshold":
            assert (t2 >= _SMALL).all()
    # the saturated cases really saturate the way they are named
    if kind == "sat_roll":
        assert bool((w[:, 1].abs() < u[:, 1].abs() - 0.1).all())
    if kind == "sat_collective":
        assert bool((w[:, 0] < u[:, 0] - 1.0).all())
    if kind == "low_collective":
        assert bool((w[:, 0] > u[:, 0] + 0.5).all())
    if kind == "sat_yaw":
        assert bool((w[:, 3].abs() < u[:, 3].abs() - 0.1).all())
    check_vjp(dyn.step, dyn.vjp, [x, u, d], gradcheck=False)


def _side_by_side(kinds, veh, lag):
    cases = [_case(k, veh, torch.Generator().manual_seed(0), lag) for k in kinds]
    return [torch.cat([c[j][i % B: i % B + 1] for i, c in enumerate(cases)]) for j in range(3)]


@pytest.mark.parametrize("kinds,lag", [
    (["hover", "zero_rate_and_step", "yaw_minus_pi", "below_threshold", "above_threshold"], True),
    (["random", "sat_roll", "sat_collective", "low_collective", "sat_yaw"], False),
], ids=["special", "saturated"])
def test_dynamics_vjp_finite_differences(kinds, lag):
    dyn = QuadrotorDynamics(ASYM, STEP_DT)
    check_vjp(dyn.step, dyn.vjp, _side_by_side(kinds, ASYM, lag))


# -- what the step does with the state --------------------------------------------------------

def _level(B_, par, v=(0.0, 0.0, 0.0)):
    x = torch.zeros(B_, L.X_DIM, dtype=DT)
    x[:, L.X_R] = torch.eye(3, dtype=DT).reshape(9)
    x[:, L.X_V] = torch.tensor(v, dtype=DT)
    x[:, L.X_PAR] = par
    x[:, L.X_U] = torch.cat((par[:, P(L.X_MASS)] * SIH_QUADX.gravity,
                             torch.zeros(B_, 3, dtype=DT)), -1)
    return fill_delay_line(x)


def test_delay_line_shifts_the_measured_part_and_par_is_constant():
    g = torch.Generator().manual_seed(2)
    dyn = QuadrotorDynamics(ASYM, STEP_DT)
    x0, u, d, _ = _case("random", ASYM, g)
    x0 = fill_delay_line(x0)
    xs = [x0]
    for _ in range(3):
        xs.append(dyn.step(xs[-1], u + 0.1 * torch.randn(B, 4, generator=g, dtype=DT), d))
    for k in range(1, 4):
        x = xs[k]
        for i in range(L.MAX_DELAY):
            # slot i of x_k holds the state i+1 steps earlier, or the start where there was none
            torch.testing.assert_close(x[:, L.X_BUF_SLOT(i)], measured_part(xs[max(k - 1 - i, 0)]), rtol=0, atol=0)
        assert torch.equal(x[:, L.X_PAR], x0[:, L.X_PAR])
    assert not torch.equal(xs[3][:, L.X_BUF_SLOT(0)], xs[3][:, L.X_BUF_SLOT(1)])


def test_fill_delay_line_copies_and_fills_every_slot():
    x, _, _, _ = _case("random", SIH_QUADX, torch.Generator().manual_seed(0))
    y = fill_delay_line(x)
    assert not torch.equal(x[:, L.X_BUF], y[:, L.X_BUF])  # x itself untouched
    torch.testing.assert_close(y[:, L.X_BUF], measured_part(x).repeat(1, L.MAX_DELAY), rtol=0, atol=0)
    assert torch.equal(torch.cat((y[:, :L.X_BUF.start], y[:, L.X_PAR.start:L.X_GYRO_F.start]), -1),
                       torch.cat((x[:, :L.X_BUF.start], x[:, L.X_PAR.start:L.X_GYRO_F.start]), -1))
    # PX4's gyro filter (px4_rate_loop) at rest on the body rate, like the delay line
    for sl in (L.X_GYRO_F, L.X_GYRO_S1, L.X_GYRO_S2):
        assert torch.equal(y[:, sl], x[:, L.X_W])


def test_each_task_flies_its_own_parameters():
    """Hover is an equilibrium for each task's own mass; drag and damping act per task;
    a batch of tasks equals the tasks run one by one."""
    dyn = QuadrotorDynamics(SIH_QUADX, STEP_DT, motor_lag=False)
    mass = torch.tensor([0.7, 1.0, 1.6], dtype=DT)
    drag = torch.tensor([0.0, 1.0, 3.0], dtype=DT)
    par = plant_parameters(SIH_QUADX, STEP_DT, 3, mass=mass, drag=drag, angular_damping=torch.tensor([0.0, 0.05, 0.2]),
                           motor_lag=False)
    x = _level(3, par)
    u = x[:, L.X_U].clone()
    x1 = dyn.step(x, u, torch.zeros(3, 6, dtype=DT))
    torch.testing.assert_close(x1[:, :L.X_BODY_DIM], x[:, :L.X_BODY_DIM], rtol=0, atol=1e-12)
    # level at hover thrust with horizontal speed: v⁺ = v / (1 + dt c_v / m), per task
    xv = _level(3, par, v=(4.0, 0.0, 0.0))
    xv[:, L.X_W] = torch.tensor([0.5, -0.3, 0.2], dtype=DT)
    xv1 = dyn.step(xv, u, torch.zeros(3, 6, dtype=DT))
    torch.testing.assert_close(xv1[:, 3], 4.0 / (1 + STEP_DT * drag / mass), rtol=1e-12, atol=0)
    # one by one
    for i in range(3):
        xi = dyn.step(xv[i:i + 1], u[i:i + 1], torch.zeros(1, 6, dtype=DT))
        torch.testing.assert_close(xi, xv1[i:i + 1], rtol=0, atol=1e-15)


def test_plant_parameters_defaults_lag_and_delay():
    dt = 0.005
    par = plant_parameters(SIH_QUADX, dt, 2, delay_steps=torch.tensor([0, L.MAX_DELAY]))
    assert par.shape == (2, L.X_PAR_DIM)
    col = lambda s: par[:, P(s)]  # noqa: E731
    torch.testing.assert_close(col(L.X_MASS), torch.full((2, 1), SIH_QUADX.mass, dtype=DT))
    torch.testing.assert_close(col(L.X_INERTIA), torch.tensor([SIH_QUADX.inertia] * 2, dtype=DT))
    torch.testing.assert_close(col(L.X_DRAG), torch.full((2, 1), SIH_QUADX.drag, dtype=DT))
    torch.testing.assert_close(col(L.X_ANGDAMP), torch.full((2, 1), SIH_QUADX.angular_damping, dtype=DT))
    torch.testing.assert_close(col(L.X_LAG), torch.full((2, 1), 1 - math.exp(-dt / SIH_QUADX.motor_tau), dtype=DT))
    torch.testing.assert_close(col(L.X_TMAX), torch.full((2, 1), SIH_QUADX.max_rotor_thrust, dtype=DT))
    assert col(L.X_DELAY_W).tolist() == [[1.0, 0, 0, 0, 0], [0, 0, 0, 0, 1.0]]
    # no lag: motor_lag False, or a zero time constant (per task)
    assert (plant_parameters(SIH_QUADX, dt, 2, motor_lag=False)[:, P(L.X_LAG)] == 1).all()
    a = plant_parameters(SIH_QUADX, dt, 2, motor_tau=torch.tensor([0.0, 0.02]))[:, P(L.X_LAG)].flatten()
    assert a[0] == 1 and a[1] == pytest.approx(1 - math.exp(-dt / 0.02))
    # the dynamics' defaults are the vehicle's
    dyn = QuadrotorDynamics(SIH_QUADX, dt)
    assert torch.equal(dyn.default_parameters(2), plant_parameters(SIH_QUADX, dt, 2))
    assert torch.equal(dyn.default_parameters(1, delay_steps=2)[0, P(L.X_DELAY_W)],
                       torch.tensor([0, 0, 1.0, 0, 0], dtype=DT))
    assert (QuadrotorDynamics(SIH_QUADX, dt, motor_lag=False).default_parameters(1)[:, P(L.X_LAG)] == 1).all()


@pytest.mark.parametrize("kw,field", [
    (dict(mass=0.0), "mass"), (dict(mass=torch.tensor([1.0, -1.0])), "mass"),
    (dict(inertia=(0.02, 0.0, 0.03)), "inertia"), (dict(inertia=torch.ones(3, 2)), "inertia"),
    (dict(drag=-0.1), "drag"), (dict(angular_damping=float("nan")), "angular_damping"),
    (dict(motor_tau=-0.01), "motor_tau"), (dict(t_max=0.0), "t_max"),
    (dict(delay_steps=L.MAX_DELAY + 1), "delay_steps"), (dict(delay_steps=-1), "delay_steps"),
    (dict(delay_steps=torch.tensor([0, 9])), "delay_steps"), (dict(delay_steps=1.5), "delay_steps"),
    (dict(delay_steps=torch.tensor([0.0, 1.0])), "delay_steps"),
])
def test_plant_parameters_name_the_bad_field(kw, field):
    with pytest.raises(ValueError, match=field):
        plant_parameters(SIH_QUADX, 0.005, 2, **kw)
    if field == "delay_steps":
        with pytest.raises(ValueError, match=rf"\[0, {L.MAX_DELAY}\]"):
            plant_parameters(SIH_QUADX, 0.005, 2, **kw)


def test_step_rejects_a_state_of_the_old_layout():
    dyn = QuadrotorDynamics(SIH_QUADX, STEP_DT)
    with pytest.raises(ValueError, match=str(L.X_DIM)):
        dyn.step(torch.zeros(2, 22, dtype=DT), torch.zeros(2, 4, dtype=DT), torch.zeros(2, 6, dtype=DT))

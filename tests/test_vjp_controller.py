"""Hand-written VJP of the geometric controller against autograd and finite differences,
without limits (the original cases) and with ``ControllerLimits`` in each branch of the
piecewise-smooth map."""
from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from vjp_check import check_vjp

from metatune_torch import layout as L
from metatune_torch.controller import ControllerLimits, GeometricController
from metatune_torch.gains import DEFAULT_GAINS
from metatune_torch.so3 import attitude_error, exp_so3
from metatune_torch.vehicles import VehicleParams

B = 5
DT = torch.float64
LIMITS = ControllerLimits()


def _rot(phi):
    return exp_so3(phi).reshape(-1, 9)


def _yaw_rot(yaw):
    """Rotation about world z (down) by ``yaw`` rad, ``(B,) -> (B,9)``."""
    z = torch.zeros_like(yaw)
    return _rot(torch.stack((z, z, yaw), dim=-1))


def _random(gen, vehicle, n=B):
    """Generic point: random estimate, reference and positive gains, all float64."""
    rn = lambda *s: torch.randn(*s, generator=gen, dtype=DT)  # noqa: E731
    xh = torch.cat((rn(n, 3), rn(n, 3), 0.5 * rn(n, 3), _rot(0.8 * rn(n, 3)), rn(n, 3),
                    0.05 * rn(n, 3), rn(n, 4)), dim=-1)
    yaw = (2 * torch.rand(n, 1, generator=gen, dtype=DT) - 1) * math.pi
    r = torch.cat((rn(n, 3), rn(n, 3), 2 * rn(n, 3), yaw, rn(n, 3), 3 * rn(n, 3),
                   _rot(rn(n, 3))), dim=-1)
    theta = 0.2 + 5 * torch.rand(n, 12, generator=gen, dtype=DT)
    return xh, r, theta


def _hover(xh, r, gen):
    # estimate exactly on the reference at rest, a_d = 0 and no disturbance: F = m g e3,
    # R_d = Rz(ψ) = R̂, so e_p = e_v = e_R = e_Ω = 0; two rows at ψ = 0 make R_d = I exactly
    yaw = r[:, L.R_YAW].clone()
    yaw[:2] = 0.0
    r[:, L.R_YAW] = yaw
    xh[:, L.XH_P] = r[:, L.R_P]
    xh[:, L.XH_V] = 0.0
    r[:, L.R_V] = 0.0
    r[:, L.R_A] = 0.0
    xh[:, L.XH_DF] = 0.0
    xh[:, L.XH_DT] = 0.0
    xh[:, L.XH_W] = 0.0
    r[:, L.R_W] = 0.0
    r[:, L.R_DW] = 0.0
    xh[:, L.XH_R] = _yaw_rot(yaw[:, 0])


def _zero_rate(xh, r, gen):
    # Ω̂ = 0 exactly while the feed-forward rate is not: gyroscopic terms vanish
    xh[:, L.XH_W] = 0.0


def _yaw_pi(xh, r, gen):
    r[:, L.R_YAW] = torch.tensor([math.pi, -math.pi] * (B // 2) + [math.pi] * (B % 2), dtype=DT)[:, None]


def _large_tilt(xh, r, gen):
    # desired thrust tilted 60°..150° from down (rows past 90° ask for inverted flight),
    # along a random horizontal direction kept away from b1c; estimate rotated by ~2.5-3 rad
    tilt = torch.linspace(math.radians(60), math.radians(150), B, dtype=DT)
    az = r[:, 9] + math.pi / 2 + 0.3 * torch.randn(B, generator=gen, dtype=DT)
    n = torch.stack((tilt.sin() * az.cos(), tilt.sin() * az.sin(), tilt.cos()), dim=-1)
    # m = 1: F ≈ m (g e3 − a_d) = 12 n with small k_p, k_v terms from the errors below
    xh[:, L.XH_P] = r[:, L.R_P] + 0.05 * torch.randn(B, 3, generator=gen, dtype=DT)
    xh[:, L.XH_V] = r[:, L.R_V] + 0.05 * torch.randn(B, 3, generator=gen, dtype=DT)
    xh[:, L.XH_DF] = 0.0
    r[:, L.R_A] = torch.tensor((0.0, 0.0, 9.81), dtype=DT) - 12.0 * n
    axis = torch.nn.functional.normalize(torch.randn(B, 3, generator=gen, dtype=DT), dim=-1)
    xh[:, L.XH_R] = _rot(axis * torch.linspace(2.5, 3.1, B, dtype=DT)[:, None])


def _fast_feedforward(xh, r, gen):
    # large Ω_d and Ω̇_d so the R̂ᵀR_d feed-forward terms dominate the torque
    r[:, L.R_W] = 5 * torch.randn(B, 3, generator=gen, dtype=DT)
    r[:, L.R_DW] = 40 * torch.randn(B, 3, generator=gen, dtype=DT)


CASES = {"generic": None, "hover": _hover, "zero_rate": _zero_rate, "yaw_pi": _yaw_pi,
         "large_tilt": _large_tilt, "fast_feedforward": _fast_feedforward}


@pytest.fixture(scope="module")
def ctrl():
    return GeometricController(VehicleParams(), limits=None)


def _case_inputs(case):
    gen = torch.Generator().manual_seed(sorted(CASES).index(case) + 1)
    xh, r, theta = _random(gen, VehicleParams())
    if CASES[case] is not None:
        CASES[case](xh, r, gen)
    return xh, r, theta


@pytest.mark.parametrize("case", list(CASES))
def test_controller_vjp(ctrl, case):
    check_vjp(ctrl.step, ctrl.vjp, list(_case_inputs(case)))


def test_hover_is_at_rest(ctrl):
    """Sanity of the forward map at hover: f = m g, τ = 0, and R_ref, û get no gradient."""
    gen = torch.Generator().manual_seed(0)
    xh, r, theta = _random(gen, ctrl.vehicle)
    _hover(xh, r, gen)
    for c in (ctrl, GeometricController(ctrl.vehicle)):
        u = c.step(xh, r, theta)
        assert torch.allclose(u[:, 0], torch.full((B,), c.m * c.g, dtype=DT), atol=1e-12)
        assert u[:, 1:].abs().max() < 1e-12
        g_xh, g_r, _ = c.vjp(xh, r, theta, torch.randn(B, 4, generator=gen, dtype=DT))
        assert (g_r[:, L.R_RREF] == 0).all() and (g_xh[:, L.XH_U] == 0).all()


def test_vjp_float32_finite(ctrl):
    gen = torch.Generator().manual_seed(7)
    xh, r, theta = (t.float() for t in _random(gen, ctrl.vehicle))
    for c in (ctrl, GeometricController(ctrl.vehicle)):
        grads = c.vjp(xh, r, theta, torch.randn(B, 4, generator=gen))
        assert all(g.dtype == torch.float32 and torch.isfinite(g).all() for g in grads)


# ---------------------------------------------------------------- the unlimited formula

def _old_step(vehicle, xh, r, theta):
    """The controller before limits, written out (regression reference for limits=None)."""
    m, g, J = vehicle.mass, vehicle.gravity, xh.new_tensor(vehicle.inertia)
    kp, kv, kR, kW = theta[:, 0:3], theta[:, 3:6], theta[:, 6:9], theta[:, 9:12]
    R, W, dtau = L.mat(xh[:, 9:18]), xh[:, 18:21], xh[:, 21:24]
    F = (kp * (xh[:, 0:3] - r[:, 0:3]) + kv * (xh[:, 3:6] - r[:, 3:6])
         + m * (xh.new_tensor((0, 0, g)) - r[:, 6:9]) + xh[:, 6:9])
    b3 = F / F.norm(dim=-1, keepdim=True)
    b1c = torch.cat((r[:, 9:10].cos(), r[:, 9:10].sin(), torch.zeros_like(r[:, 9:10])), -1)
    b2 = torch.nn.functional.normalize(torch.cross(b3, b1c, dim=-1), dim=-1)
    Rd = torch.stack((torch.cross(b2, b3, dim=-1), b2, b3), dim=-1)
    A = R.transpose(-1, -2) @ Rd
    Wc, dWc = (A @ r[:, 10:13, None])[..., 0], (A @ r[:, 13:16, None])[..., 0]
    tau = (-kR * attitude_error(R, Rd) - kW * (W - Wc) + torch.cross(W, J * W, dim=-1)
           - J * (torch.cross(W, Wc, dim=-1) - dWc) - dtau)
    return torch.cat(((F * R[:, :, 2]).sum(-1, keepdim=True), tau), -1)


WIDE = ControllerLimits(drag_ff=False, tilt_max_deg=89.9, thrust_min_frac=1e-9, thrust_max_frac=1.0,
                        yaw_torque_max=1e9)


def test_unlimited_equals_old_formula(ctrl):
    gen = torch.Generator().manual_seed(11)
    xh, r, theta = _random(gen, ctrl.vehicle, n=64)
    torch.testing.assert_close(ctrl.step(xh, r, theta), _old_step(ctrl.vehicle, xh, r, theta),
                               rtol=1e-13, atol=1e-13)
    # bounds so wide that they never bind, drag feed-forward off: the same map
    xh, r, theta = _calm(torch.Generator().manual_seed(12), n=64)
    wide = GeometricController(ctrl.vehicle, WIDE)
    assert _regime(wide, xh, r, theta)["pattern"] == {(False, False, False, False, False)}
    torch.testing.assert_close(wide.step(xh, r, theta), _old_step(ctrl.vehicle, xh, r, theta),
                               rtol=1e-13, atol=1e-13)


# ---------------------------------------------------------------- limits, regime by regime

def _calm(gen, n=B, vehicle=VehicleParams(), limits=LIMITS):
    """Near-hover tracking: small errors, moderate a_d and v_d (so the drag term is ~1 N),
    default gains ±50 %, R̂ within 0.01 rad of the R_d the limited controller builds."""
    rn = lambda *s: torch.randn(*s, generator=gen, dtype=DT)  # noqa: E731
    yaw = (2 * torch.rand(n, 1, generator=gen, dtype=DT) - 1) * math.pi
    p_d, v_d = rn(n, 3), 0.5 * rn(n, 3)
    r = torch.cat((p_d, v_d, 0.3 * rn(n, 3), yaw, 0.02 * rn(n, 3), 0.1 * rn(n, 3), _rot(rn(n, 3))), -1)
    xh = torch.cat((p_d + 0.03 * rn(n, 3), v_d + 0.03 * rn(n, 3), 0.2 * rn(n, 3), _rot(torch.zeros(n, 3, dtype=DT)),
                    0.02 * rn(n, 3), 0.005 * rn(n, 3), rn(n, 4)), -1)
    theta = torch.tensor(DEFAULT_GAINS[:12], dtype=DT) * (0.5 + torch.rand(n, 12, generator=gen, dtype=DT))
    return xh, r, theta


def _align(ctrl, xh, r, theta, gen, extra=None, noise=0.01):
    """Put R̂ at the limited controller's R_d (R_d does not depend on R̂), times a small
    rotation and an optional body-frame rotation ``extra`` (B,3)."""
    Rd = ctrl.desired(xh, r, theta)
    rot = noise * torch.randn(xh.shape[0], 3, generator=gen, dtype=DT)
    if extra is not None:
        rot = rot + extra
    xh[:, L.XH_R] = (Rd @ exp_so3(rot)).reshape(-1, 9)


def _regime(ctrl, xh, r, theta):
    """Which bound binds per row, from the documented formulas (independent of the code),
    and the smallest distance to a kink (N, or N·m for the yaw clamp)."""
    lim, v = ctrl.limits, ctrl.vehicle
    t4 = 4 * v.max_rotor_thrust
    f_min, f_max = lim.thrust_min_frac * t4, lim.thrust_max_frac * t4
    tan_t = math.tan(math.radians(lim.tilt_max_deg))
    F0 = (theta[:, 0:3] * (xh[:, 0:3] - r[:, 0:3]) + theta[:, 3:6] * (xh[:, 3:6] - r[:, 3:6])
          + v.mass * (xh.new_tensor((0, 0, v.gravity)) - r[:, 6:9]) + xh[:, 6:9])
    if lim.drag_ff:
        F0 = F0 - v.drag * r[:, 3:6]
    Fz = F0[:, 2].clamp(min=f_min)
    nxy = F0[:, :2].norm(dim=-1)
    Fh = F0[:, :2] * torch.clamp(Fz * tan_t / nxy, max=1.0)[:, None]
    F1 = torch.cat((Fh, Fz[:, None]), -1)
    F = F1 * torch.clamp(f_max / F1.norm(dim=-1), max=1.0)[:, None]
    torch.testing.assert_close(ctrl.thrust_vector(xh, r, theta), F, rtol=1e-13, atol=1e-13)
    f_raw = (F * L.mat(xh[:, L.XH_R])[:, :, 2]).sum(-1)
    tau_z = GeometricController(v, dataclasses.replace(lim, yaw_torque_max=1e9)).step(xh, r, theta)[:, 3]
    d = torch.stack((F0[:, 2] - f_min, nxy - Fz * tan_t, F1.norm(dim=-1) - f_max, -f_raw,
                     tau_z.abs() - lim.yaw_torque_max), -1)
    active = torch.cat((d[:, :1] < 0, d[:, 1:] > 0), -1)   # F_z is limited where F0_z < f_min
    return {"pattern": {tuple(bool(x) for x in row) for row in active}, "margin": d.abs().min().item()}


def _a_d(xh, r, a):
    r[:, L.R_A] = r[:, L.R_A] + xh.new_tensor(a)


def _unlimited(ctrl, xh, r, theta, gen):
    _align(ctrl, xh, r, theta, gen)


def _tilt(ctrl, xh, r, theta, gen):
    az = 2 * math.pi * torch.rand(xh.shape[0], 1, generator=gen, dtype=DT)
    r[:, L.R_A] = r[:, L.R_A] + torch.cat((-16 * az.cos(), -16 * az.sin(), torch.full_like(az, 2.0)), -1)
    _align(ctrl, xh, r, theta, gen)


def _thrust_max(ctrl, xh, r, theta, gen):
    _a_d(xh, r, (0.0, 0.0, -15.0))
    _align(ctrl, xh, r, theta, gen)


def _tilt_and_max(ctrl, xh, r, theta, gen):
    _a_d(xh, r, (-40.0, 10.0, -10.0))
    _align(ctrl, xh, r, theta, gen)


def _thrust_min(ctrl, xh, r, theta, gen):
    _a_d(xh, r, (0.0, 0.0, 12.0))
    _align(ctrl, xh, r, theta, gen)


def _min_and_tilt(ctrl, xh, r, theta, gen):
    _a_d(xh, r, (-8.0, 3.0, 12.0))
    _align(ctrl, xh, r, theta, gen)


def _yaw_clamped(ctrl, xh, r, theta, gen):
    # R̂ = R_d Rz(±0.8): e_R = (0, 0, ±sin 0.8), so |τ_z| ≈ k_R,z · 0.72 ≫ 0.1 N·m
    n = xh.shape[0]
    sgn = torch.tensor([1.0, -1.0] * n, dtype=DT)[:n, None]
    _align(ctrl, xh, r, theta, gen, extra=torch.cat((torch.zeros(n, 2, dtype=DT), 0.8 * sgn), -1))


def _f_zero(ctrl, xh, r, theta, gen):
    # R̂ = R_d Rx(2.5): the body thrust axis points more than 90° away from F, so f = 0
    n = xh.shape[0]
    _align(ctrl, xh, r, theta, gen, extra=torch.tensor([2.5, 0.0, 0.0], dtype=DT).expand(n, 3))


#                 regime builder   (F0_z < f_min, tilt limited, |F1| > f_max, f clamped, τ_z clamped)
REGIMES = {"unlimited": (_unlimited, (False, False, False, False, False)),
           "tilt": (_tilt, (False, True, False, False, False)),
           "thrust_max": (_thrust_max, (False, False, True, False, False)),
           "tilt_and_max": (_tilt_and_max, (False, True, True, False, False)),
           "thrust_min": (_thrust_min, (True, False, False, False, False)),
           "min_and_tilt": (_min_and_tilt, (True, True, False, False, False)),
           "yaw_clamped": (_yaw_clamped, (False, False, False, False, True)),
           "f_zero": (_f_zero, (False, False, False, True, None))}


def _regime_inputs(name, limits, seed):
    ctrl = GeometricController(VehicleParams(), limits)
    gen = torch.Generator().manual_seed(seed)
    xh, r, theta = _calm(gen, limits=limits)
    REGIMES[name][0](ctrl, xh, r, theta, gen)
    return ctrl, xh, r, theta


@pytest.mark.parametrize("drag_ff", (True, False), ids=("dragff", "nodragff"))
@pytest.mark.parametrize("name", list(REGIMES))
def test_limited_vjp_by_regime(name, drag_ff):
    limits = dataclasses.replace(LIMITS, drag_ff=drag_ff)
    ctrl, xh, r, theta = _regime_inputs(name, limits, seed=100 + list(REGIMES).index(name))
    reg = _regime(ctrl, xh, r, theta)
    want = REGIMES[name][1]
    assert len(reg["pattern"]) == 1, reg
    got = next(iter(reg["pattern"]))
    assert all(w is None or g == w for g, w in zip(got, want)), (got, want)
    assert reg["margin"] > 0.02, reg          # well away from every kink (gradcheck eps 1e-6)
    check_vjp(ctrl.step, ctrl.vjp, [xh, r, theta], gradcheck=False)
    check_vjp(ctrl.step, ctrl.vjp, [t[:2] for t in (xh, r, theta)])
    if got[3]:
        assert (ctrl.step(xh, r, theta)[:, 0] == 0).all()
    if got[4]:
        assert torch.equal(ctrl.step(xh, r, theta)[:, 3].abs(), torch.full((B,), LIMITS.yaw_torque_max, dtype=DT))


@pytest.mark.parametrize("case", list(CASES))
def test_limited_vjp_on_original_cases(case):
    """The unlimited cases through the default limits (whatever branch each row is in;
    rows within 1e-4 of a kink would make finite differences straddle it)."""
    c = GeometricController(VehicleParams())
    xh, r, theta = _case_inputs(case)
    assert _regime(c, xh, r, theta)["margin"] > 1e-4
    check_vjp(c.step, c.vjp, [xh, r, theta])


def test_drag_feedforward_shifts_F_by_drag():
    """In the unlimited branch, drag_ff adds exactly −c_v v_d to F (and only there)."""
    on, off = (GeometricController(VehicleParams(), dataclasses.replace(LIMITS, drag_ff=b)) for b in (True, False))
    gen = torch.Generator().manual_seed(5)
    xh, r, theta = _calm(gen)
    _align(on, xh, r, theta, gen)
    assert _regime(on, xh, r, theta)["pattern"] == _regime(off, xh, r, theta)["pattern"] == {(False,) * 5}
    torch.testing.assert_close(on.thrust_vector(xh, r, theta) - off.thrust_vector(xh, r, theta),
                               -VehicleParams().drag * r[:, L.R_V], rtol=1e-12, atol=1e-12)
    assert on.vehicle.drag == 1.0


def test_limits_hold_on_wild_inputs():
    v = VehicleParams()
    c = GeometricController(v)
    gen = torch.Generator().manual_seed(3)
    n = 400
    xh, r, theta = _random(gen, v, n=n)
    xh[:, :9] *= 20
    xh[:, L.XH_W] *= 10
    xh[:, L.XH_DT] *= 50
    r[:, :9] *= 20
    theta *= 10
    xh[:4, L.XH_P], xh[:4, L.XH_V], xh[:4, L.XH_DF] = r[:4, L.R_P], r[:4, L.R_V], 0.0   # F0_xy = 0 rows
    r[:4, L.R_V], r[:4, L.R_A] = 0.0, 0.0
    xh[4:8, L.XH_DF] = torch.tensor((0.0, 0.0, -200.0), dtype=DT)   # F0 pointing up: thrust-min rows
    u = c.step(xh, r, theta)
    F = c.thrust_vector(xh, r, theta)
    b3 = c.desired(xh, r, theta)[:, :, 2]
    f_max, f_min = 0.9 * 4 * v.max_rotor_thrust, 0.1 * 4 * v.max_rotor_thrust
    theta_max = math.radians(55.0)
    assert torch.isfinite(u).all() and torch.isfinite(F).all()
    assert (F.norm(dim=-1) <= f_max * (1 + 1e-12)).all()
    assert (u[:, 0] >= 0).all() and (u[:, 0] <= f_max * (1 + 1e-12)).all()
    assert (F[:, 2] >= min(f_min, f_max * math.cos(theta_max)) * (1 - 1e-12)).all()
    tilt = torch.atan2(F[:, :2].norm(dim=-1), F[:, 2])
    assert (tilt <= theta_max + 1e-12).all()
    torch.testing.assert_close(b3, F / F.norm(dim=-1, keepdim=True), rtol=1e-12, atol=1e-12)
    assert (u[:, 3].abs() <= 0.1).all()
    # the bounds were really hit on this batch
    assert (u[:, 3].abs() == 0.1).any() and (F.norm(dim=-1) > f_max * (1 - 1e-12)).any()
    assert (tilt > theta_max - 1e-9).any() and (F[:8, 2] == f_min).any() and (u[:, 0] == 0).any()
    # neither autograd nor the vjp produce NaN/inf anywhere, hover rows (F0_xy = 0) included
    leaves = [t.clone().requires_grad_(True) for t in (xh, r, theta)]
    grads = torch.autograd.grad(c.step(*leaves).sum(), leaves)
    assert all(torch.isfinite(g).all() for g in grads)
    mine = c.vjp(xh, r, theta, torch.ones(n, 4, dtype=DT))
    assert all(torch.isfinite(g).all() for g in mine)


def test_hover_vjp_with_limits():
    """Exactly F0_xy = 0 (hover): the tilt branch's |F0_xy| is not differentiable there,
    but it is not selected, and both gradients are the unlimited ones."""
    c = GeometricController(VehicleParams())
    gen = torch.Generator().manual_seed(0)
    xh, r, theta = _random(gen, c.vehicle)
    _hover(xh, r, gen)
    assert (c.thrust_vector(xh, r, theta)[:, :2] == 0).all()
    check_vjp(c.step, c.vjp, [xh, r, theta])
    u = GeometricController(c.vehicle, None).step(xh, r, theta)
    torch.testing.assert_close(c.step(xh, r, theta), u, rtol=0, atol=1e-12)


@pytest.mark.parametrize("field, bad", [("tilt_max_deg", 0.0), ("tilt_max_deg", 90.0), ("tilt_max_deg", float("nan")),
                                        ("thrust_min_frac", 0.0), ("thrust_min_frac", 1.0),
                                        ("thrust_max_frac", 0.05), ("thrust_max_frac", 1.5),
                                        ("yaw_torque_max", 0.0), ("yaw_torque_max", float("inf")),
                                        ("drag_ff", 1)])
def test_limits_validation(field, bad):
    with pytest.raises(ValueError, match=f"controller.{field}"):
        ControllerLimits(**{field: bad})


def test_limits_are_plain_frozen_data():
    lim = ControllerLimits()
    assert dataclasses.asdict(lim) == dict(drag_ff=True, tilt_max_deg=55.0, thrust_min_frac=0.1,
                                           thrust_max_frac=0.9, yaw_torque_max=0.1)
    with pytest.raises(dataclasses.FrozenInstanceError):
        lim.tilt_max_deg = 30.0
    assert GeometricController(VehicleParams()).limits == lim
    with pytest.raises(ValueError, match="ControllerLimits or None"):
        GeometricController(VehicleParams(), limits={"tilt_max_deg": 30})

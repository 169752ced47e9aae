"""Reference trajectories: analytic derivatives, min-snap constraints/optimality, speeds, validation."""
from __future__ import annotations

import math

import pytest
import torch

from metatune_torch.trajectories import (TRAJECTORY_KINDS, circle_2d, circle_3d, double_eight, figure8,
                                         min_snap_coeffs, sample_min_snap, sample_trajectory)

F64 = torch.float64


def _fd_check(s, dt, rtol=2e-5):
    """Central differences of each sampled quantity match the next analytic derivative."""
    chain = [s.pos, s.vel, s.acc, s.jerk, s.snap]
    for lo, hi in zip(chain[:-1], chain[1:]):
        fd = (lo[:, 2:] - lo[:, :-2]) / (2 * dt)
        scale = hi.abs().max().clamp_min(1e-9)
        assert (fd - hi[:, 1:-1]).abs().max() <= rtol * scale
    fd_yaw = (s.yaw[:, 2:] - s.yaw[:, :-2]) / (2 * dt)
    assert (fd_yaw - s.yaw_rate[:, 1:-1]).abs().max() <= rtol * s.yaw_rate.abs().max().clamp_min(1e-9)


def _waypoints(B=3, M=5, seed=0):
    g = torch.Generator().manual_seed(seed)
    w = 2 * torch.randn(B, M, 3, generator=g, dtype=F64)
    T = 0.5 + 1.5 * torch.rand(B, M - 1, generator=g, dtype=F64)
    return w, T


def _deriv_at(c, T, n, tau):
    """n-th physical derivative of Σ c_k τ^k at tau ∈ {0, 1}; c (B, S, D, 8), T (B, S)."""
    k = range(8)
    w = [math.perm(kk, n) * (tau ** (kk - n)) if kk >= n else 0.0 for kk in k]
    return (c * torch.tensor(w, dtype=F64)).sum(-1) / T[..., None] ** n


# ---- periodic curves -------------------------------------------------------------------

@pytest.mark.parametrize("kind", sorted(TRAJECTORY_KINDS))
def test_periodic_derivatives_match_finite_differences(kind):
    dt = 1e-3
    s = sample_trajectory(kind, torch.tensor([1.0, 3.0]), dt, 3000, phase=torch.tensor([0.0, 1.0]))
    s.validate()
    _fd_check(s, dt)
    assert torch.equal(s.yaw, torch.zeros_like(s.yaw)) and torch.equal(s.yaw_acc, torch.zeros_like(s.yaw))


@pytest.mark.parametrize("fn", [circle_2d, circle_3d])
def test_circle_speed_is_exactly_v(fn):
    v = torch.tensor([0.5, 2.0, 4.0], dtype=F64)
    s = fn(v, 0.01, 500, size=torch.tensor([1.0, 2.0, 3.0]), altitude=1.5)
    assert torch.allclose(s.vel.norm(dim=-1), v[:, None].expand(3, 500), rtol=0, atol=1e-12)
    if fn is circle_2d:
        assert torch.equal(s.pos[..., 2], torch.full_like(s.pos[..., 2], -1.5))
    else:
        assert float(s.pos[..., 2].max() - s.pos[..., 2].min()) > 1.0  # tilted: z varies


def test_trajectory_starts_on_its_curve_at_the_phase():
    s = circle_2d(1.0, 0.01, 3, size=2.0, altitude=3.0, phase=math.pi / 2)
    assert torch.allclose(s.pos[0, 0], torch.tensor([0.0, 2.0, -3.0], dtype=F64), atol=1e-12)
    s = figure8(1.0, 0.01, 3, altitude=1.0)
    assert torch.allclose(s.pos[0, 0], torch.tensor([0.0, 0.0, -1.0], dtype=F64), atol=1e-12)


@pytest.mark.parametrize("fn", [figure8, double_eight])
def test_eight_mean_speed_is_v(fn):
    v = torch.tensor([0.7, 2.0, 5.0], dtype=F64)
    a = torch.tensor([1.0, 2.0, 3.0], dtype=F64)
    omega = fn(v, 0.01, 1, size=a, width=1.5 * a).vel[:, 0, 0] / a  # x = a sin(ωt) at phase 0
    K = 4000
    # one sample period per task is not possible in a batch, so check each task on its own grid
    for b in range(3):
        period = 2 * math.pi / float(omega[b])
        s = fn(v[b], period / K, K + 1, size=a[b], width=1.5 * a[b])
        assert torch.allclose(s.pos[0, -1], s.pos[0, 0], atol=1e-9)  # closed after one period
        mean_speed = s.vel[0, :-1].norm(dim=-1).mean()
        polygon = (s.pos[0, 1:] - s.pos[0, :-1]).norm(dim=-1).sum() / period
        assert abs(float(mean_speed) / float(v[b]) - 1) < 1e-3
        assert abs(float(polygon) / float(v[b]) - 1) < 1e-2


@pytest.mark.parametrize("fn", [figure8, double_eight])
def test_eight_tasks_on_one_curve_are_each_task_alone(fn):
    # tasks that share one curve share its arc length (reach.curve_reach samples a period this
    # way); each must be exactly what it is on its own, and a batch of different curves too
    theta = torch.linspace(0.0, 6.0, 7, dtype=F64)
    many = fn(3.0, 0.01, 20, size=2.5, phase=theta)
    for b in range(7):
        one = fn(3.0, 0.01, 20, size=2.5, phase=float(theta[b]))
        for name in ("pos", "vel", "acc", "jerk", "snap"):
            assert torch.equal(getattr(many, name)[b], getattr(one, name)[0]), (b, name)
    mixed = fn(torch.tensor([3.0, 3.0], dtype=F64), 0.01, 20, size=torch.tensor([2.5, 1.0], dtype=F64))
    for b, a in enumerate((2.5, 1.0)):
        torch.testing.assert_close(mixed.acc[b], fn(3.0, 0.01, 20, size=a).acc[0], rtol=1e-15, atol=0)
    speeds = fn(torch.tensor([1.0, 4.0], dtype=F64), 0.01, 20, size=2.5)    # one curve, two speeds
    for b, v in enumerate((1.0, 4.0)):
        assert torch.equal(speeds.acc[b], fn(v, 0.01, 20, size=2.5).acc[0])


def test_double_eight_is_not_planar():
    s = double_eight(1.0, 0.01, 2000, height=0.5)
    p = s.pos[0] - s.pos[0].mean(0)
    assert float(torch.linalg.svdvals(p)[-1]) > 1e-2 * float(torch.linalg.svdvals(p)[0])


def test_periodic_coeffs_are_taylor_coefficients():
    dt = 1e-2
    s = figure8(2.0, dt, 200)
    assert s.coeffs.shape == (1, 200, 15)
    assert torch.equal(s.coeffs[..., :3], s.pos) and torch.equal(s.coeffs[..., 3:6], s.vel)
    q = s.coeffs.reshape(1, 200, 5, 3)
    h = 5 * dt
    pred = sum(q[:, :-5, n] * h ** n for n in range(5))
    assert (pred - s.pos[:, 5:]).abs().max() < 1e-5  # O(h^5) remainder


def test_periodic_dtype_and_batch_broadcast():
    s = sample_trajectory("circle_3d", torch.tensor([1.0, 2.0]), 0.01, 10, size=1.0, dtype=torch.float32)
    assert s.pos.dtype == torch.float32 and s.yaw.dtype == torch.float32 and s.pos.shape == (2, 10, 3)


@pytest.mark.parametrize("kw, field", [
    (dict(speed=-1.0), "speed"), (dict(speed=float("nan")), "speed"), (dict(size=0.0), "size"),
    (dict(dt=0.0), "dt"), (dict(n_steps=0), "n_steps"), (dict(altitude=float("inf")), "altitude"),
])
def test_periodic_bad_inputs_name_the_field(kw, field):
    args = dict(speed=1.0, dt=0.01, n_steps=10)
    args.update(kw)
    extra = {k: args.pop(k) for k in ("size", "altitude") if k in args}
    with pytest.raises(ValueError, match=field):
        figure8(args["speed"], args["dt"], args["n_steps"], **extra)


def test_dispatcher_lists_kinds_and_batch_mismatch_named():
    with pytest.raises(ValueError, match="circle_2d.*circle_3d.*double_eight.*figure8"):
        sample_trajectory("lissajous", 1.0, 0.01, 10)
    with pytest.raises(ValueError, match="speed=2.*size=3"):
        circle_2d(torch.ones(2), 0.01, 10, size=torch.ones(3))


# ---- minimum snap ----------------------------------------------------------------------

def test_min_snap_derivatives_match_finite_differences():
    w, T = _waypoints()
    dt = 1e-3
    n = int(float(T.sum(1).min()) / dt) - 1  # stay inside the trajectory (the hold has a snap jump)
    s = sample_min_snap(w, T, dt, n, yaw=torch.randn(3, 5, generator=torch.Generator().manual_seed(1), dtype=F64))
    s.validate()
    _fd_check(s, dt, rtol=5e-5)


def test_min_snap_passes_waypoints_continuous_and_rests():
    w, T = _waypoints()
    c = min_snap_coeffs(w, T)
    assert c.shape == (3, 4, 3, 8) and c.dtype == F64
    assert torch.allclose(_deriv_at(c, T, 0, 0.0), w[:, :-1], atol=1e-10)
    assert torch.allclose(_deriv_at(c, T, 0, 1.0), w[:, 1:], atol=1e-10)
    for n in range(1, 7):
        end, start = _deriv_at(c, T, n, 1.0)[:, :-1], _deriv_at(c, T, n, 0.0)[:, 1:]
        assert (end - start).abs().max() <= 1e-9 * (1 + end.abs().max()), n
    for n in range(1, 4):
        assert _deriv_at(c, T, n, 0.0)[:, 0].abs().max() < 1e-10
        assert _deriv_at(c, T, n, 1.0)[:, -1].abs().max() < 1e-10


def test_min_snap_is_the_qp_optimum():
    # Imposing only C³ leaves the optimiser free; its optimum must coincide with the C⁶ solve.
    w, T = _waypoints(seed=3)
    c6, c3 = min_snap_coeffs(w, T, continuity=6), min_snap_coeffs(w, T, continuity=3)
    assert (c6 - c3).abs().max() <= 1e-9 * c6.abs().max()


def test_min_snap_sampling_hits_waypoints_and_holds():
    w, T = _waypoints(B=2, M=4)
    T = torch.tensor([[1.0, 1.5, 0.5], [0.5, 0.5, 2.0]], dtype=F64)
    dt = 0.01
    s = sample_min_snap(w.float(), T, dt, 400)  # float32 in -> float32 out
    assert s.pos.dtype == torch.float32 and s.coeffs.shape == (2, 400, 24)
    for b in range(2):
        knots = torch.cat([torch.zeros(1, dtype=F64), T[b].cumsum(0)])
        idx = torch.round(knots / dt).long()
        assert torch.allclose(s.pos[b, idx].double(), w[b].float().double(), atol=1e-5)
    assert torch.equal(s.vel[:, 0], torch.zeros(2, 3)) and s.acc[:, 0].abs().max() < 1e-6
    assert torch.equal(s.pos[:, -1], w[:, -1].float()) and torch.equal(s.snap[:, -1], torch.zeros(2, 3))
    assert torch.allclose(s.coeffs[:, 0, ::8], s.pos[:, 0])  # τ = 0: p = c_0 per axis
    assert torch.equal(s.yaw, torch.zeros(2, 400))
    s = sample_min_snap(w, T, dt, 5, yaw=torch.tensor([0.3, -1.0], dtype=F64))
    assert torch.equal(s.yaw[:, 0], torch.tensor([0.3, -1.0], dtype=F64)) and torch.equal(s.yaw_rate, torch.zeros(2, 5, dtype=F64))


@pytest.mark.parametrize("make, field", [
    (lambda w, T: (w[..., :2], T), "waypoints"),
    (lambda w, T: (w[:, :1], T[:, :0]), "waypoints"),
    (lambda w, T: (w, T[:, :-1]), "durations"),
    (lambda w, T: (w.index_put((torch.tensor([0]),), torch.tensor(float("nan"), dtype=F64)), T), "waypoints"),
    (lambda w, T: (w, -T), "durations"),
    (lambda w, T: (w, T * 0), "durations"),
    (lambda w, T: (w, T.index_put((torch.tensor([1]),), torch.tensor(float("inf"), dtype=F64))), "durations"),
])
def test_min_snap_bad_inputs_name_the_field(make, field):
    w, T = _waypoints()
    w, T = make(w, T)
    with pytest.raises(ValueError, match=field):
        sample_min_snap(w, T, 0.01, 10)


def test_min_snap_bad_scalars_name_the_field():
    w, T = _waypoints()
    with pytest.raises(ValueError, match="dt"):
        sample_min_snap(w, T, -0.01, 10)
    with pytest.raises(ValueError, match="n_steps"):
        sample_min_snap(w, T, 0.01, 2.5)
    with pytest.raises(ValueError, match="yaw"):
        sample_min_snap(w, T, 0.01, 10, yaw=torch.zeros(3, 4))
    with pytest.raises(ValueError, match="continuity"):
        min_snap_coeffs(w, T, continuity=2)

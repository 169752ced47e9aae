"""Minimum-snap piecewise polynomials through waypoints (Mellinger & Kumar 2011; Richter et al. 2016).

Segment ``i`` (``i = 0..S-1``, ``S = M-1``) spans ``t ∈ [t_i, t_i + T_i]`` and is, per axis, a
degree-7 polynomial in local normalised time ``τ = (t - t_i) / T_i ∈ [0, 1]``::

    p_i(τ) = Σ_{k=0..7} c_{i,k} τ^k          (c in the waypoints' unit, m for positions)
    dⁿp/dtⁿ = T_i^{-n} dⁿp_i/dτⁿ

Constraints (equalities ``A c = b``): the first segment starts and the last one ends at the
end waypoints with zero velocity, acceleration and jerk; at every interior waypoint both
adjacent segments pass through it and derivatives ``1..continuity`` match.
Cost: ``Σ_i ∫ ‖d⁴p/dt⁴‖² dt = Σ_i T_i^{-7} c_iᵀ Q₀ c_i``. The KKT system
``[[2Q, Aᵀ], [A, 0]] [c; λ] = [0; b]`` is solved batched in float64.

With the default ``continuity=6`` there are exactly as many constraints as coefficients
(8 + 8(S-1) = 8S), so ``A`` alone fixes the polynomial. That is not a shortcut but the
optimum: the min-snap QP with only positions fixed at interior waypoints has natural
(Euler–Lagrange) conditions that make snap, crackle and pop continuous there too, so any
``continuity`` in 3..6 yields the same spline up to round-off (tests check 3 against 6).
"""
from __future__ import annotations

import math

import torch

from ._checks import check_dt, check_finite, check_n_steps
from .base import TrajectorySamples

N_COEFFS = 8  # degree 7


def _falling(k: int, n: int) -> float:
    """k (k-1) ... (k-n+1): the n-th derivative of τ^k at τ = 1 (0 if n > k)."""
    return float(math.perm(k, n)) if k >= n else 0.0


def _snap_gram() -> torch.Tensor:
    """Q₀[j, k] = ∫₀¹ (d⁴τʲ/dτ⁴)(d⁴τᵏ/dτ⁴) dτ, scaled to max 1 (the scale does not move the minimiser)."""
    Q = torch.zeros(N_COEFFS, N_COEFFS, dtype=torch.float64)
    for j in range(4, N_COEFFS):
        for k in range(4, N_COEFFS):
            Q[j, k] = _falling(j, 4) * _falling(k, 4) / (j + k - 7)
    return Q / Q.max()


def _check_waypoints_durations(waypoints, durations, want_dim=None):
    if not isinstance(waypoints, torch.Tensor) or waypoints.dim() != 3 or waypoints.shape[1] < 2 \
            or (want_dim is not None and waypoints.shape[2] != want_dim):
        d = "D" if want_dim is None else str(want_dim)
        got = tuple(waypoints.shape) if isinstance(waypoints, torch.Tensor) else type(waypoints).__name__
        raise ValueError(f"waypoints must be a tensor of shape (B, M, {d}) with M >= 2, got {got}")
    B, M = waypoints.shape[:2]
    if not isinstance(durations, torch.Tensor) or tuple(durations.shape) != (B, M - 1):
        got = tuple(durations.shape) if isinstance(durations, torch.Tensor) else type(durations).__name__
        raise ValueError(f"durations must be a tensor of shape (B, M-1) = ({B}, {M - 1}) s, got {got}")
    check_finite("waypoints", waypoints)
    check_finite("durations", durations)
    if bool((durations <= 0).any()):
        raise ValueError(f"durations must be > 0 s, got min {float(durations.min())}")


def min_snap_coeffs(waypoints: torch.Tensor, durations: torch.Tensor, continuity: int = 6) -> torch.Tensor:
    """Solve the minimum-snap QP; returns coefficients ``(B, S, D, 8)`` in float64.

    waypoints  : (B, M, D) points to pass through at the segment boundaries (m for positions;
                 any D >= 1, e.g. D = 4 to spline yaw alongside x, y, z)
    durations  : (B, M-1) segment durations T_i, s, > 0
    continuity : highest derivative matched at interior waypoints (3..6; 6 gives the optimum
                 as a square system, lower values leave the QP to find it)

    ``coeffs[b, i, d, k]`` multiplies ``τ^k`` on segment ``i`` of axis ``d`` (local normalised
    time). Float64 regardless of the input dtype, since evaluating degree-7 polynomials with
    float32 coefficients visibly loses accuracy in the higher derivatives.
    """
    _check_waypoints_durations(waypoints, durations)
    if isinstance(continuity, bool) or not isinstance(continuity, int) or not 3 <= continuity <= 6:
        raise ValueError(f"continuity must be an int in 3..6, got {continuity!r}")
    w = waypoints.to(torch.float64)
    T = durations.to(torch.float64)
    B, M, D = w.shape
    S = M - 1
    dev = w.device
    n_var = N_COEFFS * S
    n_con = 8 + (S - 1) * (2 + continuity)

    # Rows are divided by n! and interior derivative rows use the shorter neighbour's duration
    # as time unit, so entries stay O(1..35) and the KKT matrix is well conditioned even for
    # very unequal durations.
    at1 = [torch.tensor([_falling(k, n) / math.factorial(n) for k in range(N_COEFFS)],
                        dtype=torch.float64, device=dev) for n in range(7)]
    at0 = [torch.eye(N_COEFFS, dtype=torch.float64, device=dev)[n] for n in range(7)]
    A = torch.zeros(B, n_con, n_var, dtype=torch.float64, device=dev)
    b = torch.zeros(B, n_con, D, dtype=torch.float64, device=dev)

    def seg(i):
        return slice(N_COEFFS * i, N_COEFFS * (i + 1))

    r = 0
    for n in range(4):  # rest at both ends: position, then zero vel/acc/jerk
        A[:, r, seg(0)] = at0[n]
        A[:, r + 1, seg(S - 1)] = at1[n]
        if n == 0:
            b[:, r], b[:, r + 1] = w[:, 0], w[:, -1]
        r += 2
    for j in range(1, S):
        A[:, r, seg(j - 1)] = at1[0]
        A[:, r + 1, seg(j)] = at0[0]
        b[:, r], b[:, r + 1] = w[:, j], w[:, j]
        r += 2
        t_ref = torch.minimum(T[:, j - 1], T[:, j])
        for n in range(1, continuity + 1):
            A[:, r, seg(j - 1)] = (t_ref / T[:, j - 1]).pow(n)[:, None] * at1[n]
            A[:, r, seg(j)] = -(t_ref / T[:, j]).pow(n)[:, None] * at0[n]
            r += 1
    assert r == n_con

    # Per-segment weight T_i^-7, normalised by the shortest segment (cost scale is irrelevant).
    weight = (T.min(dim=1, keepdim=True).values / T).pow(7)  # (B, S)
    Q = torch.block_diag(*[_snap_gram().to(dev)] * S).expand(B, n_var, n_var) \
        * weight.repeat_interleave(N_COEFFS, dim=1)[:, :, None]
    kkt = torch.cat([torch.cat([2 * Q, A.transpose(1, 2)], dim=2),
                     torch.cat([A, A.new_zeros(B, n_con, n_con)], dim=2)], dim=1)
    rhs = torch.cat([b.new_zeros(B, n_var, D), b], dim=1)
    sol = torch.linalg.solve(kkt, rhs)[:, :n_var]  # (B, 8S, D)
    return sol.reshape(B, S, N_COEFFS, D).permute(0, 1, 3, 2).contiguous()


def _poly_derivs(c: torch.Tensor, tau: torch.Tensor, T: torch.Tensor, orders: int):
    """Physical-time derivatives 0..orders-1 of ``Σ c_k τ^k``; c (..., D, 8), tau and T (...)."""
    k = torch.arange(N_COEFFS, dtype=torch.float64, device=c.device)
    out = []
    for n in range(orders):
        fall = torch.tensor([_falling(kk, n) for kk in range(N_COEFFS)], dtype=torch.float64, device=c.device)
        powers = tau[..., None].pow((k - n).clamp(min=0)) * fall  # (..., 8)
        out.append((c * powers[..., None, :]).sum(-1) / T[..., None].pow(n))
    return out


def sample_min_snap(waypoints: torch.Tensor, durations: torch.Tensor, dt: float, n_steps: int,
                    yaw=None, *, continuity: int = 6, dtype=None, device=None) -> TrajectorySamples:
    """Sample the minimum-snap trajectory through ``waypoints`` at ``t_k = k dt``, ``k = 0..n_steps-1``.

    waypoints : (B, M, 3) world NED, m (z down: altitude h is z = -h)
    durations : (B, M-1) segment durations, s, > 0
    dt        : sample period, s;  n_steps: number of samples N
    yaw       : None (yaw = 0), a number or (B,) tensor (constant yaw, rad), or (B, M) yaw
                waypoints in rad splined with the same min-snap scheme (no angle wrapping:
                give them unwrapped)
    dtype, device : of the returned tensors (default: those of ``waypoints``)

    After the last waypoint (``t >= Σ T_i``) the trajectory holds it: zero derivatives.
    ``coeffs`` (B, N, 24): the active segment's coefficients ``[c_x0..c_x7, c_y0..c_y7,
    c_z0..c_z7]`` (m) in local normalised time τ; while holding, the constant polynomial
    ``[w_last, 0, ..., 0]`` per axis.
    """
    _check_waypoints_durations(waypoints, durations, want_dim=3)
    dt = check_dt("dt", dt)
    n_steps = check_n_steps("n_steps", n_steps)
    dtype = waypoints.dtype if dtype is None else dtype
    device = waypoints.device if device is None else device
    B, M, _ = waypoints.shape
    S = M - 1
    dev = waypoints.device

    yaw_mode, pts = "zero", waypoints
    if yaw is not None:
        y = torch.as_tensor(yaw, dtype=torch.float64, device=dev)
        check_finite("yaw", y)
        if y.dim() == 2:
            if tuple(y.shape) != (B, M):
                raise ValueError(f"yaw waypoints must have shape (B, M) = ({B}, {M}) rad, got {tuple(y.shape)}")
            yaw_mode = "spline"
            pts = torch.cat([waypoints.to(torch.float64), y[:, :, None]], dim=2)
        elif y.dim() == 0 or tuple(y.shape) == (B,):
            yaw_mode, yaw_const = "const", y.expand(B)
        else:
            raise ValueError(f"yaw must be a number, a (B,) or a (B, M) tensor (rad), got shape {tuple(y.shape)}")

    c_all = min_snap_coeffs(pts, durations, continuity)  # (B, S, D, 8)
    T = durations.to(torch.float64)
    t_end = torch.cumsum(T, dim=1)
    t = torch.arange(n_steps, dtype=torch.float64, device=dev) * dt
    idx = torch.searchsorted(t_end, t.expand(B, n_steps).contiguous(), right=True)
    holding = idx >= S  # (B, N)
    idx = idx.clamp(max=S - 1)
    Ti = torch.gather(T, 1, idx)
    tau = ((t - (torch.gather(t_end, 1, idx) - Ti)) / Ti).clamp(0.0, 1.0)
    c = c_all[torch.arange(B, device=dev)[:, None], idx]  # (B, N, D, 8)

    derivs = _poly_derivs(c, tau, Ti, 5)
    last = pts.to(torch.float64)[:, -1][:, None, :].expand(B, n_steps, -1)
    hold = holding[..., None]
    derivs = [torch.where(hold, last, derivs[0])] + [torch.where(hold, torch.zeros_like(d), d) for d in derivs[1:]]
    const_poly = torch.zeros_like(c)
    const_poly[..., 0] = last
    c = torch.where(hold[..., None], const_poly, c)

    if yaw_mode == "spline":
        yaw_out, yaw_rate, yaw_acc = derivs[0][..., 3], derivs[1][..., 3], derivs[2][..., 3]
    else:
        yaw_out = yaw_const[:, None].expand(B, n_steps) if yaw_mode == "const" \
            else t.new_zeros(B, n_steps)
        yaw_rate = yaw_acc = t.new_zeros(B, n_steps)
    cast = dict(dtype=dtype, device=device)
    pos, vel, acc, jerk, snap = (d[..., :3].to(**cast) for d in derivs)
    return TrajectorySamples(
        pos=pos, vel=vel, acc=acc, jerk=jerk, snap=snap,
        yaw=yaw_out.to(**cast).contiguous(), yaw_rate=yaw_rate.to(**cast).contiguous(),
        yaw_acc=yaw_acc.to(**cast).contiguous(),
        coeffs=c[:, :, :3].reshape(B, n_steps, 3 * N_COEFFS).to(**cast))

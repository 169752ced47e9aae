"""Quad-X rotor allocation with saturation, shared by the training model and the evaluation plant.

One copy of the rule: ``dynamics.QuadrotorDynamics`` (the differentiable training plant)
and ``evaluation.plant.EvalPlant`` both call :func:`mix_quad_x`, so the wrench the model
flies with under saturation is the one the evaluation plant's rotors are asked for.

Rotors (PX4 quad-X order and geometry, body FRD; ``a = arm`` is the moment arm about both
the roll and the pitch axis, like SIH_L_ROLL / SIH_L_PITCH)::

    rotor 0 front-right (+a, +a) CCW    rotor 1 rear-left  (−a, −a) CCW
    rotor 2 front-left  (+a, −a) CW     rotor 3 rear-right (−a, +a) CW
    f   = T0 + T1 + T2 + T3
    τx  = a (−T0 + T1 + T2 − T3),   τy = a (T0 − T1 + T2 − T3),   τz = k (T0 + T1 − T2 − T3)

with ``k = max_rotor_torque / max_rotor_thrust`` (m; rotor drag torque ∝ thrust), i.e.
``[f, τ] = A @ T`` with ``A = allocation_matrix(arm, k)``.

Mixer with saturation (:func:`mix_quad_x`): the commanded wrench is inverted exactly when
it fits. Otherwise priority is (1) roll/pitch torque, (2) collective thrust, (3) yaw torque,
as PX4's multicopter mixer does: a roll/pitch demand wider than the rotor range is scaled
down (direction kept); the collective thrust is then moved by the least amount that keeps
every rotor in range; finally the yaw torque is clipped to the headroom left.

The rule is piecewise linear in the command and in ``t_max``; :func:`mix_quad_x_vjp` is its
exact transposed Jacobian on the active pieces, taken stage by stage in reverse. At exact
ties of a max/min/clamp it follows autograd's convention (``amax``/``amin``: the gradient
is shared equally by the tied entries; ``maximum``/``minimum``: halved between the two
arguments; ``clamp``: the input keeps it), so it agrees with autograd everywhere.
"""
from __future__ import annotations

from typing import Union

import torch

# rows: roll, pitch, yaw sign of each rotor's contribution (PX4 quad-X, see module docstring)
_SX = (-1.0, 1.0, 1.0, -1.0)
_SY = (1.0, -1.0, 1.0, -1.0)
_SZ = (1.0, 1.0, -1.0, -1.0)
_SPREAD_FLOOR = 1e-12  # N: keeps t_max / spread finite for a pure-collective command

TMax = Union[None, float, torch.Tensor]


def allocation_matrix(arm: float, k_yaw: float, dtype=torch.float64, device=None) -> torch.Tensor:
    """``A`` (4,4) with ``[f, τx, τy, τz] = A @ [T0..T3]`` (N, N·m; body FRD)."""
    return torch.tensor((((1.0,) * 4), tuple(arm * s for s in _SX), tuple(arm * s for s in _SY),
                         tuple(k_yaw * s for s in _SZ)), dtype=dtype, device=device)


def _clamp_range(x: torch.Tensor, t_max) -> torch.Tensor:
    # `clamp(0, t_max)` for a number or a per-task (B,1) tensor (torch.clamp takes two
    # numbers or two tensors, not one of each); same values, same autograd convention
    if isinstance(t_max, torch.Tensor):
        return x.clamp(torch.zeros_like(t_max), t_max)
    return x.clamp(0.0, t_max)


def mix_quad_x(cmd: torch.Tensor, arm: float, k_yaw: float, t_max: TMax) -> torch.Tensor:
    """Rotor thrust commands (B,4) N for the wrench ``cmd`` (B,4) = [f N, τ N·m body FRD].

    ``t_max`` None: no limits (exact inverse). Otherwise (a number, or a (B,1) tensor of
    per-task limits, N) each rotor ends in ``[0, t_max]`` with priority roll/pitch > thrust
    > yaw (module docstring). Non-finite commands give non-finite rotor commands (the caller
    decides what a NaN command means).
    """
    sx, sy, sz = (cmd.new_tensor(s) for s in (_SX, _SY, _SZ))
    f, tx, ty, tz = cmd.unbind(-1)
    rp = (tx / (4 * arm))[:, None] * sx + (ty / (4 * arm))[:, None] * sy   # per-rotor roll/pitch share
    coll = (f / 4)[:, None]
    yaw = (tz / (4 * k_yaw))[:, None]
    if t_max is None:
        return coll + rp + yaw * sz
    # (1) roll/pitch alone must fit in [0, t_max]: scale its spread down, keep its direction
    spread = rp.amax(-1, keepdim=True) - rp.amin(-1, keepdim=True)
    # (reciprocal times t_max: what `number / tensor` computes, so a per-task tensor t_max
    # gives bit for bit the values of the same number)
    rp = rp * torch.clamp(spread.clamp_min(_SPREAD_FLOOR).reciprocal() * t_max, max=1.0)
    # (2) move the collective by the least amount that keeps every rotor in range
    lo, hi = -rp.amin(-1, keepdim=True), t_max - rp.amax(-1, keepdim=True)
    coll = torch.minimum(torch.maximum(coll, lo), hi)
    base = coll + rp
    # (3) yaw gets the headroom left: base_i + s_i y in [0, t_max] for every rotor
    y_hi = torch.where(sz > 0, t_max - base, base).amin(-1, keepdim=True)
    y_lo = -torch.where(sz > 0, base, t_max - base).amin(-1, keepdim=True)
    yaw = torch.minimum(torch.maximum(yaw, y_lo), y_hi)
    # round-off only: every term above already lies in range
    return _clamp_range(base + yaw * sz, t_max)


# -- reverse pass ---------------------------------------------------------------------------

def _ext_bwd(x: torch.Tensor, ext: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
    """Cotangent of ``x`` (B,n) from ``ext = x.amax/amin(-1, keepdim=True)`` and ``g`` (B,1):
    the entries that attain the extreme share ``g`` equally (autograd's rule)."""
    hit = (x == ext).to(x.dtype)
    return (g / hit.sum(-1, keepdim=True)) * hit


def _max_bwd(a: torch.Tensor, b: torch.Tensor, g: torch.Tensor):
    """Cotangents of ``(a, b)`` from ``torch.maximum(a, b)`` (ties: half each)."""
    ga = torch.where(a > b, g, torch.where(a == b, 0.5 * g, torch.zeros_like(g)))
    return ga, g - ga


def _min_bwd(a: torch.Tensor, b: torch.Tensor, g: torch.Tensor):
    """Cotangents of ``(a, b)`` from ``torch.minimum(a, b)`` (ties: half each)."""
    # a is the minimum where b > a: the mask of maximum(b, a) for its first argument
    ga, gb = _max_bwd(b, a, g)
    return ga, gb


def mix_quad_x_vjp(cmd: torch.Tensor, arm: float, k_yaw: float, t_max: TMax, g_T: torch.Tensor):
    """Transposed Jacobian of :func:`mix_quad_x`: ``(g_cmd (B,4), g_tmax)`` given ``g_T = dL/dT`` (B,4).

    ``g_cmd`` is in the layout of ``cmd`` ([f, τ], L per N and per N·m); ``g_tmax`` is (B,1)
    (L per N) when ``t_max`` is a tensor and None otherwise (a number is not differentiated).
    Hand-derived: the forward stages are recomputed and run backwards with the active
    branch of every max/min/clamp selected by masks, as autograd would.
    """
    sx, sy, sz = (cmd.new_tensor(s) for s in (_SX, _SY, _SZ))
    f, tx, ty, tz = cmd.unbind(-1)
    rp0 = (tx / (4 * arm))[:, None] * sx + (ty / (4 * arm))[:, None] * sy
    coll0 = (f / 4)[:, None]
    yaw0 = (tz / (4 * k_yaw))[:, None]

    def to_cmd(g_rp0, g_coll0, g_yaw0):
        # rp0 = tx/(4a) sx + ty/(4a) sy, coll0 = f/4, yaw0 = tz/(4k): transposes of the shares
        return torch.cat((g_coll0 / 4, (g_rp0 * sx).sum(-1, keepdim=True) / (4 * arm),
                          (g_rp0 * sy).sum(-1, keepdim=True) / (4 * arm), g_yaw0 / (4 * k_yaw)), dim=-1)

    if t_max is None:  # T = coll0 + rp0 + yaw0 sz
        return to_cmd(g_T, g_T.sum(-1, keepdim=True), (g_T * sz).sum(-1, keepdim=True)), None

    # forward, stage by stage (same operations as mix_quad_x, so the same branches)
    rmax, rmin = rp0.amax(-1, keepdim=True), rp0.amin(-1, keepdim=True)
    spread = rmax - rmin
    den = spread.clamp_min(_SPREAD_FLOOR)
    ratio = den.reciprocal() * t_max
    s = torch.clamp(ratio, max=1.0)
    rp = rp0 * s
    rp_min, rp_max = rp.amin(-1, keepdim=True), rp.amax(-1, keepdim=True)
    lo, hi = -rp_min, t_max - rp_max
    c1 = torch.maximum(coll0, lo)
    coll = torch.minimum(c1, hi)
    base = coll + rp
    up = sz > 0
    hi_cand = torch.where(up, t_max - base, base)
    lo_cand = torch.where(up, base, t_max - base)
    y_hi = hi_cand.amin(-1, keepdim=True)
    y_lo = -lo_cand.amin(-1, keepdim=True)
    y1 = torch.maximum(yaw0, y_lo)
    out = base + torch.minimum(y1, y_hi) * sz

    zero = torch.zeros_like(g_T)
    # T = clamp(out, 0, t_max): the input keeps the cotangent inside (ties included); past
    # the upper bound (round-off) it goes to t_max, below 0 it is lost
    inside = (out >= 0) & (out <= t_max)
    g_out = torch.where(inside, g_T, zero)
    g_tm = torch.where(out > t_max, g_T, zero).sum(-1, keepdim=True)
    # out = base + yaw sz
    g_base = g_out.clone()
    g_yaw = (g_out * sz).sum(-1, keepdim=True)
    # yaw = min(max(yaw0, y_lo), y_hi)
    g_y1, g_yhi = _min_bwd(y1, y_hi, g_yaw)
    g_yaw0, g_ylo = _max_bwd(yaw0, y_lo, g_y1)
    # y_hi = amin(where(up, t_max − base, base)),  y_lo = −amin(where(up, base, t_max − base))
    g_hc = _ext_bwd(hi_cand, y_hi, g_yhi)
    g_lc = _ext_bwd(lo_cand, -y_lo, -g_ylo)
    g_base = g_base + torch.where(up, -g_hc, g_hc) + torch.where(up, g_lc, -g_lc)
    g_tm = g_tm + torch.where(up, g_hc, g_lc).sum(-1, keepdim=True)
    # base = coll + rp
    g_coll = g_base.sum(-1, keepdim=True)
    g_rp = g_base
    # coll = min(max(coll0, lo), hi)
    g_c1, g_hi = _min_bwd(c1, hi, g_coll)
    g_coll0, g_lo = _max_bwd(coll0, lo, g_c1)
    # lo = −amin(rp),  hi = t_max − amax(rp)
    g_rp = g_rp - _ext_bwd(rp, rp_min, g_lo) - _ext_bwd(rp, rp_max, g_hi)
    g_tm = g_tm + g_hi
    # rp = rp0 s,  s = clamp(ratio, max=1),  ratio = t_max / den,  den = clamp_min(spread)
    g_rp0 = g_rp * s
    g_s = (g_rp * rp0).sum(-1, keepdim=True)
    g_ratio = torch.where(ratio <= 1.0, g_s, torch.zeros_like(g_s))
    g_tm = g_tm + g_ratio / den
    g_den = -g_ratio * ratio / den
    g_spread = torch.where(spread >= _SPREAD_FLOOR, g_den, torch.zeros_like(g_den))
    # spread = amax(rp0) − amin(rp0)
    g_rp0 = g_rp0 + _ext_bwd(rp0, rmax, g_spread) - _ext_bwd(rp0, rmin, g_spread)
    g_cmd = to_cmd(g_rp0, g_coll0, g_yaw0)
    return g_cmd, (g_tm if isinstance(t_max, torch.Tensor) else None)

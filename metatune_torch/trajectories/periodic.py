"""Closed reference curves at a requested speed, with analytic derivatives up to snap.

Every curve is a sum of harmonics ``A sin(k θ + o)`` per axis plus a constant, with phase
``θ(t) = ω t + phase`` linear in time, so ``dⁿ/dtⁿ A sin(kθ + o) = A (kω)ⁿ sin(kθ + o + nπ/2)``
is exact (no finite differences). World frame NED: the curves are centred on the origin
horizontally at ``z = -altitude`` (altitude in m, positive up). Sample ``k`` is at
``t_k = k dt`` and sample 0 lies on the curve at ``θ = phase`` with the curve's own velocity
(not from rest): initialise the vehicle on the reference. Yaw is held at 0 (constant
heading north), ``yaw_rate = yaw_acc = 0``.

Per-task parameters (``speed``, ``size``, ``altitude``, ``phase``, ...) are numbers or (B,)
tensors; B is their common batch size. ``speed`` is the mean speed, m/s, >= 0.

``coeffs`` (B, N, 15) is the policy feature: the local degree-4 Taylor expansion of the
position about ``t_k`` in physical time ``s = t - t_k`` (s), ``p(t_k + s) ≈ Σ_n q_n sⁿ`` with
``[q_0, q_1, q_2, q_3, q_4] = [p, v, a/2, j/6, s/24]`` (each 3 components, world NED).
"""
from __future__ import annotations

import math

import torch

from ._checks import broadcast_tasks, check_dt, check_n_steps, per_task
from .base import TrajectorySamples

# Trapezoid nodes for the arc length over one period; the integrand is smooth and periodic
# (the speed never vanishes on these curves), so the error decays geometrically and 2048
# nodes are at round-off for any aspect ratio used here.
ARC_NODES = 2048

_HALF_PI = 0.5 * math.pi


def _eval_harmonics(terms, theta, omega, n_orders=5):
    """terms[axis] = [(A (B,), k, o), ...]; theta (B, N), omega (B,) -> [dⁿp/dtⁿ (B, N, 3)]."""
    out = []
    for n in range(n_orders):
        axes = []
        for axis_terms in terms:
            val = torch.zeros_like(theta)
            for A, k, o in axis_terms:
                val = val + (A * (k * omega) ** n)[:, None] * torch.sin(k * theta + o + n * _HALF_PI)
            axes.append(val)
        out.append(torch.stack(axes, dim=-1))
    return out


def _arc_length(terms, B, device):
    """Length of one period (θ ∈ [0, 2π)), m, per task, by the periodic trapezoid rule."""
    theta = torch.arange(ARC_NODES, dtype=torch.float64, device=device) * (2 * math.pi / ARC_NODES)
    dp = _eval_harmonics(terms, theta.expand(B, ARC_NODES), torch.ones(B, dtype=torch.float64, device=device), 2)[1]
    return dp.norm(dim=-1).mean(dim=1) * (2 * math.pi)


def _samples(terms, offset, omega, phase, dt, n_steps, dtype, device):
    B = omega.shape[0]
    t = torch.arange(n_steps, dtype=torch.float64, device=omega.device) * dt
    theta = omega[:, None] * t + phase[:, None]
    pos, vel, acc, jerk, snap = _eval_harmonics(terms, theta, omega)
    pos = pos + offset[:, None, :]
    coeffs = torch.cat([pos, vel, acc / 2, jerk / 6, snap / 24], dim=-1)
    cast = dict(dtype=dtype, device=omega.device if device is None else device)
    zeros = torch.zeros(B, n_steps, **cast)
    return TrajectorySamples(pos=pos.to(**cast), vel=vel.to(**cast), acc=acc.to(**cast),
                             jerk=jerk.to(**cast), snap=snap.to(**cast), yaw=zeros,
                             yaw_rate=zeros.clone(), yaw_acc=zeros.clone(), coeffs=coeffs.to(**cast))


def _params(kind, dt, n_steps, device, **named):
    """Validate per-task parameters; named[name] = (value, min_value, strict, unit)."""
    check_dt(f"{kind}.dt", dt)
    check_n_steps(f"{kind}.n_steps", n_steps)
    speed = named["speed"][0]
    if device is not None:
        dev = torch.device(device)
    else:  # follow the caller's tensors rather than any global default
        dev = speed.device if isinstance(speed, torch.Tensor) else torch.device("cpu")
    fields = {name: per_task(f"{kind}.{name}", v, dev, min_value=lo, strict=strict, unit=unit)
              for name, (v, lo, strict, unit) in named.items()}
    return broadcast_tasks(fields)


def _level(altitude):
    z = -altitude  # NED z points down
    return torch.stack([torch.zeros_like(z), torch.zeros_like(z), z], dim=-1)


def circle_2d(speed, dt: float, n_steps: int, *, size=2.0, altitude=2.0, phase=0.0,
              dtype=torch.float64, device=None) -> TrajectorySamples:
    """Horizontal circle of radius ``size`` (m) at constant speed ``speed`` (m/s).

    ``p = (r cos θ, r sin θ, -altitude)``, ``ω = v / r``: counter-clockwise seen from above
    in NED (north, then east). ``phase`` (rad) is θ at t = 0.
    """
    _, p = _params("circle_2d", dt, n_steps, device, speed=(speed, 0.0, False, "m/s"),
                   size=(size, 0.0, True, "m"), altitude=(altitude, None, False, "m"),
                   phase=(phase, None, False, "rad"))
    r = p["size"]
    terms = [[(r, 1, _HALF_PI)], [(r, 1, 0.0)], []]
    return _samples(terms, _level(p["altitude"]), p["speed"] / r, p["phase"], dt, n_steps, dtype, device)


def circle_3d(speed, dt: float, n_steps: int, *, size=2.0, altitude=2.0, tilt=math.pi / 6, phase=0.0,
              dtype=torch.float64, device=None) -> TrajectorySamples:
    """Circle of radius ``size`` (m) in a plane tilted by ``tilt`` (rad) about the north axis.

    ``p = (r cos θ, r sin θ cos(tilt), -altitude - r sin θ sin(tilt))``: positive tilt lifts
    the east half of the circle. A rotation keeps the speed exactly ``speed`` (``ω = v / r``).
    """
    _, p = _params("circle_3d", dt, n_steps, device, speed=(speed, 0.0, False, "m/s"),
                   size=(size, 0.0, True, "m"), altitude=(altitude, None, False, "m"),
                   tilt=(tilt, None, False, "rad"), phase=(phase, None, False, "rad"))
    r, tilt = p["size"], p["tilt"]
    terms = [[(r, 1, _HALF_PI)], [(r * torch.cos(tilt), 1, 0.0)], [(-r * torch.sin(tilt), 1, 0.0)]]
    return _samples(terms, _level(p["altitude"]), p["speed"] / r, p["phase"], dt, n_steps, dtype, device)


def _eight_terms(a, b, c):
    # x = a sin θ, y = (b/2) sin 2θ, and for the double eight z-offset -c cos 2θ (see double_eight)
    terms = [[(a, 1, 0.0)], [(b / 2, 2, 0.0)], []]
    if c is not None:
        terms[2].append((-c, 2, _HALF_PI))
    return terms


def _mean_speed_omega(terms, speed, B, device):
    # mean speed over a period = L ω / (2π), L the period's arc length; tasks that all follow
    # one curve (e.g. one curve at many phases, ``reach.curve_reach``) share one arc length
    amps = torch.stack([A for axis_terms in terms for A, _, _ in axis_terms], dim=-1)
    if B > 1 and bool((amps == amps[:1]).all()):
        terms, B = [[(A[:1], k, o) for A, k, o in axis_terms] for axis_terms in terms], 1
    return 2 * math.pi * speed / _arc_length(terms, B, device)


def figure8(speed, dt: float, n_steps: int, *, size=2.0, width=None, altitude=2.0, phase=0.0,
            dtype=torch.float64, device=None) -> TrajectorySamples:
    """Horizontal lemniscate of Gerono ``x = a sin θ``, ``y = (b/2) sin 2θ``, ``z = -altitude``.

    ``a = size`` (m, half the north extent), ``b = width`` (m, the east extent; default
    ``size``). The speed varies along the curve; ``ω`` is set so that the MEAN speed over
    one period is ``speed``: ``ω = 2π v / L`` with ``L`` the period's arc length computed once
    per task by the periodic trapezoid rule on ``ARC_NODES`` points. θ = phase = 0 is the
    crossing at the centre, heading north-east.
    """
    width = size if width is None else width
    B, p = _params("figure8", dt, n_steps, device, speed=(speed, 0.0, False, "m/s"),
                   size=(size, 0.0, True, "m"), width=(width, 0.0, True, "m"),
                   altitude=(altitude, None, False, "m"), phase=(phase, None, False, "rad"))
    terms = _eight_terms(p["size"], p["width"], None)
    omega = _mean_speed_omega(terms, p["speed"], B, p["speed"].device)
    return _samples(terms, _level(p["altitude"]), omega, p["phase"], dt, n_steps, dtype, device)


def double_eight(speed, dt: float, n_steps: int, *, size=2.0, width=None, altitude=2.0, height=0.5,
                 phase=0.0, dtype=torch.float64, device=None) -> TrajectorySamples:
    """3D figure-eight: the Gerono lemniscate of ``figure8`` whose altitude oscillates twice per lap.

    ``x = a sin θ``, ``y = (b/2) sin 2θ``, altitude ``= altitude + c cos 2θ`` i.e.
    ``z = -altitude - c cos 2θ`` (NED), ``c = height`` (m, >= 0): highest at the centre
    crossing, lowest at the far ends of the lobes. ``cos`` rather than ``sin 2θ`` because
    ``sin 2θ`` is proportional to ``y`` and would only tilt the planar eight; this curve is not
    planar (a saddle). Mean speed over a period = ``speed``, as for ``figure8``.
    """
    width = size if width is None else width
    B, p = _params("double_eight", dt, n_steps, device, speed=(speed, 0.0, False, "m/s"),
                   size=(size, 0.0, True, "m"), width=(width, 0.0, True, "m"),
                   altitude=(altitude, None, False, "m"), height=(height, 0.0, False, "m"),
                   phase=(phase, None, False, "rad"))
    terms = _eight_terms(p["size"], p["width"], p["height"])
    omega = _mean_speed_omega(terms, p["speed"], B, p["speed"].device)
    return _samples(terms, _level(p["altitude"]), omega, p["phase"], dt, n_steps, dtype, device)


TRAJECTORY_KINDS = {"circle_2d": circle_2d, "circle_3d": circle_3d, "figure8": figure8,
                    "double_eight": double_eight}


def sample_trajectory(kind: str, speed, dt: float, n_steps: int, **kw) -> TrajectorySamples:
    """Dispatch to one of ``TRAJECTORY_KINDS`` by name; ``kw`` goes to that function."""
    fn = TRAJECTORY_KINDS.get(kind)
    if fn is None:
        raise ValueError(f"kind must be one of {sorted(TRAJECTORY_KINDS)}, got {kind!r}")
    return fn(speed, dt, n_steps, **kw)

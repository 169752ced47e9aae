"""The MetaTune policy: task features -> 18 bounded gains, evaluated at 20 Hz in the loop.

``GainPolicy`` is an MLP with one hidden layer of 128 ReLU units; its 18 outputs pass a
sigmoid and are mapped into ``[lo, hi]`` of the gain bounds, so every gain it can emit
is inside the safety box. The output layer starts with small weights and a bias that
makes the initial policy emit ``init_gains`` (the defaults) for any input, so training
starts from the tuned-by-hand controller rather than from the middle of the box.

``metatune_features`` builds the policy input from the live loop (all detached), with
fixed scales (``FeatureScales``) so that inputs are O(1):

* measurement: position error ``p_m − p_d`` / pos, attitude ``R_m`` (9, unitless), body
  rate ``Ω_m`` / rate;
* desired state: ``v_d`` / vel, ``a_d`` / acc, ``(sin ψ_d, cos ψ_d)``, ``Ω_d`` / rate;
* ESO state: ``p̂ − p_d`` / pos, ``v̂ − v_d`` / vel, ``d̂_f`` / force, ``R̂`` (9), ``Ω̂`` / rate,
  ``d̂_τ`` / torque;
* active segment polynomial (task features ``[p, v, a/2, j/6, s/24]``) without its
  constant term (absolute position says nothing about the task), each order scaled by
  ``vel, acc, jerk, snap``.

Nothing grows with flight time or depends on the horizon: no clock, no absolute position,
yaw through its sine and cosine. A policy trained on short flights therefore sees the
same kind of input at second 9 of a 10 s flight as at second 1 (tested), and two flights
in the same state get the same gains whenever they happen.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from . import layout as L
from .gains import DEFAULT_GAINS, GainBounds


@dataclass(frozen=True)
class FeatureScales:
    """Divisors that make each feature O(1) (SI units)."""

    pos: float = 1.0        # m
    vel: float = 5.0        # m/s
    acc: float = 10.0       # m/s²
    jerk: float = 20.0      # m/s³
    snap: float = 50.0      # m/s⁴
    rate: float = 10.0      # rad/s
    force: float = 10.0     # N
    torque: float = 0.1     # N·m


N_FEATURES = 15 + 11 + 24 + 12


def metatune_features(t: float, y, xh, r, task_k, scales: FeatureScales = FeatureScales()) -> torch.Tensor:
    """Policy input (B, 62) from the live loop; see the module docstring. ``t`` (s) is part
    of the feature interface (user features may read it) and deliberately unused here."""
    s = scales
    pd, vd = r[:, L.R_P], r[:, L.R_V]
    yaw = r[:, L.R_YAW]
    parts = [
        (y[:, L.Y_P] - pd) / s.pos, y[:, L.Y_R], y[:, L.Y_W] / s.rate,
        vd / s.vel, r[:, L.R_A] / s.acc, torch.sin(yaw), torch.cos(yaw), r[:, L.R_W] / s.rate,
        (xh[:, L.XH_P] - pd) / s.pos, (xh[:, L.XH_V] - vd) / s.vel, xh[:, L.XH_DF] / s.force, xh[:, L.XH_R],
        xh[:, L.XH_W] / s.rate, xh[:, L.XH_DT] / s.torque,
    ]
    if task_k is None:
        parts.append(y.new_zeros(y.shape[0], 12))
    else:
        q = task_k[:, 3:15]
        parts += [q[:, 0:3] / s.vel, q[:, 3:6] / s.acc, q[:, 6:9] / s.jerk, q[:, 9:12] / s.snap]
    return torch.cat(parts, dim=-1)


class GainPolicy(nn.Module):
    """MLP ``features (B, F) -> gains (B, 18)`` inside ``bounds``."""

    def __init__(self, in_features: int = N_FEATURES, bounds: GainBounds = None, hidden: int = 128,
                 init_gains=DEFAULT_GAINS, init_scale: float = 0.01):
        super().__init__()
        bounds = GainBounds.default() if bounds is None else bounds
        self.bounds = bounds
        self.net = nn.Sequential(nn.Linear(in_features, hidden), nn.ReLU(), nn.Linear(hidden, len(bounds.lo)))
        lo = torch.tensor(bounds.lo, dtype=torch.float64)
        hi = torch.tensor(bounds.hi, dtype=torch.float64)
        self.register_buffer("lo", lo.float())
        self.register_buffer("span", (hi - lo).float())
        g0 = torch.tensor(init_gains, dtype=torch.float64)
        frac = ((g0 - lo) / (hi - lo))
        if bool(((frac <= 0) | (frac >= 1)).any()):
            raise ValueError("policy.init_gains must lie strictly inside the gain bounds")
        with torch.no_grad():
            self.net[2].weight.mul_(init_scale)
            self.net[2].bias.copy_(torch.logit(frac).float())

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        z = self.net(features)
        return self.lo.to(z.dtype) + self.span.to(z.dtype) * torch.sigmoid(z)

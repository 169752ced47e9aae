"""What a training mode optimises, and how it turns into a gain source for the rollout.

Every mode keeps its gains inside the configured bounds the same way the policy does:
``Θ = lo + (hi − lo) σ(z)`` with unconstrained parameters ``z``, started at the default
gains (``z₀ = logit((Θ₀ − lo)/(hi − lo))``).

* ``FixedGains``     (adj_fixed, dt_base, dt_fixed): one gain vector (18,) for all tasks and times;
* ``GainSchedule``   (adj_adaptive, dt_adaptive_*): a schedule (J, 18) shared by all tasks,
  one gain vector per policy period (zero-order hold);
* ``PolicyTunable``  (metatune): the MLP policy on live features.
"""
from __future__ import annotations

import torch
from torch import nn

from ..gain_sources import PolicyGains, rate_limit_steps
from ..gains import DEFAULT_GAINS, GainBounds
from ..policy import FeatureScales, GainPolicy, metatune_features


def _logit_of(gains, bounds: GainBounds):
    lo, hi = torch.tensor(bounds.lo, dtype=torch.float64), torch.tensor(bounds.hi, dtype=torch.float64)
    frac = (torch.as_tensor(gains, dtype=torch.float64) - lo) / (hi - lo)
    if bool(((frac <= 0) | (frac >= 1)).any()):
        raise ValueError("init_gains must lie strictly inside the gain bounds")
    return torch.logit(frac)


class BoundedGains(nn.Module):
    """``z`` of shape ``(J, 18)`` -> gains ``lo + span·σ(z)``; J = 1 for fixed gains."""

    def __init__(self, n_intervals: int, bounds: GainBounds, init_gains=DEFAULT_GAINS, period_steps: int = 10):
        super().__init__()
        self.bounds, self.period_steps = bounds, int(period_steps)
        self.z = nn.Parameter(_logit_of(init_gains, bounds).expand(n_intervals, -1).clone().float())
        self.register_buffer("lo", torch.tensor(bounds.lo))
        self.register_buffer("span", torch.tensor(bounds.hi) - torch.tensor(bounds.lo))

    def gains(self) -> torch.Tensor:
        return self.lo.to(self.z.dtype) + self.span.to(self.z.dtype) * torch.sigmoid(self.z)

    def source(self, batch: int, n_steps: int):
        """Gain schedule ``(B, J, 18)`` for the rollout (same schedule for every task). A
        schedule (J > 1) has one interval per ``period_steps``, so ``N = J · period_steps``."""
        g = self.gains()
        J = g.shape[0]
        if J > 1 and n_steps != J * self.period_steps:
            raise ValueError(f"a gain schedule of {J} intervals × {self.period_steps} steps needs N = "
                             f"{J * self.period_steps} steps, got N = {n_steps}")
        return g[None].expand(batch, -1, -1)


class PolicyTunable(nn.Module):
    """The MetaTune policy and how it is called inside the loop. ``rate_limit``: the largest
    change of a gain per policy update, as a fraction of its bound span (0 = no limit)."""

    def __init__(self, bounds: GainBounds, hidden: int = 128, period_steps: int = 10, init_scale: float = 0.01,
                 init_gains=DEFAULT_GAINS, scales: FeatureScales = FeatureScales(), rate_limit: float = 0.05):
        super().__init__()
        if not (isinstance(hidden, int) and hidden >= 1):
            raise ValueError(f"policy.hidden must be an integer >= 1, got {hidden!r}")
        if not (isinstance(rate_limit, (int, float)) and 0 <= rate_limit <= 1):
            raise ValueError(f"policy.rate_limit must lie in [0, 1] (fraction of a gain's span per update), "
                             f"got {rate_limit!r}")
        self.policy = GainPolicy(bounds=bounds, hidden=hidden, init_gains=init_gains, init_scale=init_scale)
        self.period_steps, self.scales, self.rate_limit = int(period_steps), scales, float(rate_limit)

    def features(self, t, y, xh, r, task_k):
        return metatune_features(t, y, xh, r, task_k, self.scales)

    def source(self, batch: int, n_steps: int):
        return PolicyGains(self.policy, self.features, self.period_steps,
                           max_step=rate_limit_steps(self.policy.span, self.rate_limit))

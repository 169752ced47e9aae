"""The 18 tunable gains Θ = [θ (controller, 12), ψ (observer, 6)], defaults and bounds.

θ: axis-wise ``k_p`` (N/m), ``k_v`` (N/(m/s)), ``k_R`` (N·m/rad), ``k_Ω`` (N·m/(rad/s)),
each (x, y, z) in the world frame for k_p, k_v and the body frame for k_R, k_Ω.
ψ: ESO gains; translational ``β1`` (1/s), ``β2`` (1/s²), ``β3`` (1/s³) and rotational
``β4`` (1/s), ``β5`` (1/s²), ``β6`` (1/s³). With the unit-slope fal of ``observer.py`` the
observer is, for small errors, linear with characteristic polynomial
``s³ + β1 s² + β2 s + β3`` per axis; ``β = (3ω, 3ω², ω³)`` places all poles at ``−ω``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch

GAIN_NAMES = (
    "kp_x", "kp_y", "kp_z", "kv_x", "kv_y", "kv_z",
    "kR_x", "kR_y", "kR_z", "kW_x", "kW_y", "kW_z",
    "eso_b1", "eso_b2", "eso_b3", "eso_b4", "eso_b5", "eso_b6",
)


def eso_bandwidth_gains(omega: float) -> tuple:
    """(β1, β2, β3) placing the three ESO poles of one channel at ``−omega`` rad/s."""
    return (3 * omega, 3 * omega ** 2, omega ** 3)


# Sensible defaults for the SIH quad-X (1 kg, J = diag(0.025, 0.025, 0.03)): position loop
# ~2.5 rad/s, attitude loop ~13 rad/s, both ESO channels at 10 rad/s. The rotational ESO
# and rate damping are chosen for the real vehicle's 50 ms motor lag, which the training
# model does not have: at 25 rad/s with k_Ω = 0.5 the ESO reads the lagging torque as a
# disturbance and the loop oscillates on the evaluation plant and on PX4 SIH.
DEFAULT_GAINS = (
    (6.0, 6.0, 8.0) + (4.0, 4.0, 5.0)
    + (4.0, 4.0, 2.0) + (0.8, 0.8, 0.5)
    + eso_bandwidth_gains(10.0) + eso_bandwidth_gains(10.0)
)

DEFAULT_BOUNDS = (
    ((1.0, 30.0),) * 3 + ((0.5, 15.0),) * 3
    + ((0.3, 15.0),) * 3 + ((0.05, 2.0),) * 3
    + ((3.0, 150.0), (3.0, 7500.0), (1.0, 1.25e5))
    + ((5.0, 300.0), (10.0, 3.0e4), (10.0, 1.0e6))
)


@dataclass(frozen=True)
class GainBounds:
    """Per-gain interval ``[lo, hi]`` (units as in the module docstring), 18 entries each."""

    lo: tuple
    hi: tuple

    def __post_init__(self):
        lo, hi = tuple(float(v) for v in self.lo), tuple(float(v) for v in self.hi)
        object.__setattr__(self, "lo", lo)
        object.__setattr__(self, "hi", hi)
        for name, seq in (("lo", lo), ("hi", hi)):
            if len(seq) != len(GAIN_NAMES):
                raise ValueError(f"gain_bounds.{name} must have {len(GAIN_NAMES)} entries, got {len(seq)}")
        for i, (a, b) in enumerate(zip(lo, hi)):
            if not (math.isfinite(a) and math.isfinite(b)):
                raise ValueError(f"gain_bounds[{GAIN_NAMES[i]}] must be finite, got [{a}, {b}]")
            if a >= b:
                raise ValueError(f"gain_bounds[{GAIN_NAMES[i]}]: lo must be < hi, got lo={a} >= hi={b}")
            if a < 0:
                raise ValueError(f"gain_bounds[{GAIN_NAMES[i]}]: gains are >= 0, got lo={a}")

    @classmethod
    def default(cls) -> "GainBounds":
        return cls(lo=tuple(b[0] for b in DEFAULT_BOUNDS), hi=tuple(b[1] for b in DEFAULT_BOUNDS))

    def tensors(self, like: torch.Tensor):
        return like.new_tensor(self.lo), like.new_tensor(self.hi)

    def check(self, gains: torch.Tensor, field: str = "gains"):
        """Raise if any entry of ``gains`` (…, 18) lies outside the bounds."""
        lo, hi = self.tensors(gains)
        bad = (gains < lo) | (gains > hi)
        if bool(bad.any()):
            i = int(bad.reshape(-1, len(GAIN_NAMES)).any(0).nonzero()[0])
            raise ValueError(f"{field}[{GAIN_NAMES[i]}] must lie in [{self.lo[i]}, {self.hi[i]}], "
                             f"got values in [{float(gains[..., i].min())}, {float(gains[..., i].max())}]")


def default_gains(batch: int = 1, intervals: int = 1, dtype=torch.float64, device=None) -> torch.Tensor:
    """Default gain schedule of shape ``(batch, intervals, 18)``."""
    g = torch.tensor(DEFAULT_GAINS, dtype=dtype, device=device)
    return g.expand(batch, intervals, len(GAIN_NAMES)).clone()

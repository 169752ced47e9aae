"""What a reference asks of the rotors, and the smallest closed curve a vehicle can fly.

By differential flatness a reference with acceleration ``a`` and velocity ``v`` (world NED,
SI) asks for the thrust vector ``F = m (g e3 − a) − c_v v`` (N; ``reference.flatness_force``,
``c_v`` the vehicle's known linear drag, N/(m/s)): a collective thrust ``|F|`` (N) and a
tilt, the angle between ``F`` and ``e3`` (deg; the rotors push along ``−R e3``). A reference
is *flyable* on a vehicle when, at every instant, ::

    |F| <= thrust_fraction · 4 T_max     and     tilt <= tilt_max_deg

with ``T_max = vehicle.max_rotor_thrust`` (N per rotor). The defaults (:class:`ReachLimits`)
keep 10 % of the rotors' thrust for feedback and torque and stay at the controller's tilt
limit (``controller.ControllerLimits.tilt_max_deg``, 55°, PX4-like): a reference beyond them
cannot be tracked by any gains, and a grid cell beyond them measures saturation, not the
controller.

A reference flown in wind must leave room for the wind as well: ``wind_force`` ``D`` (N) is a
horizontal force of any azimuth that the rotors must be able to cancel on top of the
reference's demand. The worst azimuth is along ``F``'s horizontal part ``F_h``, so per sample
the demand becomes (exactly, over the disc of such forces) ::

    sqrt((|F_h| + D)² + F_z²)     and     atan2(|F_h| + D, F_z)

The evaluation grid sizes its curves with the largest horizontal force its wind levels can
bring, a level's constant force plus its strongest gust (``evaluation.grid.GRID_REACH``);
the vertical part of a gust and the turbulence are left to the thrust margin.

The closed curves of ``periodic.py`` keep their shape and mean speed ``v`` when their size
``s`` (m) grows: along the curve parameter θ the velocity is ``v V(θ)`` and the acceleration
``(v²/s) W(θ)``, so a larger curve asks for less (the drag part ``c_v v`` does not shrink: a
speed whose drag alone is beyond the limits is flyable at no size). :func:`flyable_size`
returns the smallest size >= the nominal one whose reference is flyable, by bisection
(deterministic, to ``SIZE_RTOL`` relative, always on the flyable side). That it is the
*smallest* needs the demand to fall with the size: each sample's thrust vector is
``F∞(θ) + G(θ)/s`` (``F∞ = m g e3 − c_v v V``, ``G = −m v² W``), so the peak of ``|F|`` over θ
is convex in 1/s, and where ``|F∞|`` peaks (peak speed; the steepest climb of the 3D circle)
``G ⊥ F∞``, so no size asks less than the infinite one: the peak thrust never grows with the
size for the 2D and 3D circles and the figure-8, nor (the same on F's horizontal part, with
``F_z = m g``) the peak tilt of the horizontal curves. Elsewhere (the 3D circle's tilt; the
double eight, whose height does not scale) it is checked, not assumed
(tests/test_flyable_references.py); the size returned is flyable in any case.

Peaks over a closed curve (:func:`curve_reach`) are taken over ``n_samples`` points uniform
in θ over one period, refined by a parabola through the largest sample and its neighbours
(below 1e-7 relative at the default 1024 samples, against 32768); :func:`peak_reach` takes
the plain maximum over a sampled reference (what the controller is asked at its ticks).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional, Tuple

import torch

from ..reference import flatness_force
from ..vehicles import SIH_QUADX, VehicleParams
from .periodic import TRAJECTORY_KINDS, sample_trajectory

# Relative width of the bisection's final bracket (the returned size is at most this much above
# the smallest flyable one) and the largest growth tried (beyond it: "flyable at no size").
SIZE_RTOL = 1e-6
MAX_GROWTH = 1e4
N_SAMPLES = 1024


@dataclass(frozen=True)
class ReachLimits:
    """What a reference may ask of the vehicle.

    thrust_fraction     of the rotors' total ``4 T_max``, in (0, 1]
    tilt_max_deg        deg, in (0, 90): between the thrust vector and the vertical
    wind_force          N, >= 0 and finite: a horizontal force of any azimuth left in reserve
                        on top of the reference's demand (module docstring); 0: calm air
    """

    thrust_fraction: float = 0.9
    tilt_max_deg: float = 55.0
    wind_force: float = 0.0

    def __post_init__(self):
        f, t, d = self.thrust_fraction, self.tilt_max_deg, self.wind_force
        if isinstance(f, bool) or not isinstance(f, (int, float)) or not (0 < f <= 1):
            raise ValueError(f"reach.thrust_fraction must be a number in (0, 1] (of 4 T_max), got {f!r}")
        if isinstance(t, bool) or not isinstance(t, (int, float)) or not (0 < t < 90):
            raise ValueError(f"reach.tilt_max_deg must be a number in (0, 90) deg, got {t!r}")
        if isinstance(d, bool) or not isinstance(d, (int, float)) or not (0 <= d < math.inf):
            raise ValueError(f"reach.wind_force must be a finite number >= 0 N, got {d!r}")

    def thrust_limit(self, vehicle: VehicleParams) -> float:
        """``thrust_fraction · 4 T_max``, N."""
        return self.thrust_fraction * vehicle.max_total_thrust

    def within(self, thrust, tilt_deg, vehicle: VehicleParams):
        """Whether a demand (N, deg; numbers or tensors) is inside the limits."""
        return (thrust <= self.thrust_limit(vehicle)) & (tilt_deg <= self.tilt_max_deg)


def thrust_tilt(acc: torch.Tensor, vel: torch.Tensor, vehicle: VehicleParams,
                wind_force: float = 0.0) -> Tuple[torch.Tensor, torch.Tensor]:
    """Per sample ``(collective thrust N, tilt deg)`` (shape ``acc.shape[:-1]``) that the world-NED
    acceleration ``acc`` (..., 3, m/s²) at velocity ``vel`` (..., 3, m/s) asks of ``vehicle``,
    with its mass, gravity and linear drag; with ``wind_force`` ``D`` (N) the worst case over a
    horizontal force of that size in any azimuth (module docstring)."""
    F = flatness_force(acc, vehicle.mass, vehicle.gravity, vel, vehicle.drag)
    horizontal = F[..., :2].norm(dim=-1) + wind_force
    thrust = torch.hypot(horizontal, F[..., 2])
    tilt = torch.rad2deg(torch.atan2(horizontal, F[..., 2]))
    return thrust, tilt


def peak_reach(acc: torch.Tensor, vel: torch.Tensor, vehicle: VehicleParams = SIH_QUADX,
               wind_force: float = 0.0):
    """``(peak thrust (B,) N, peak tilt (B,) deg)`` over the N samples of (B, N, 3) world-NED
    accelerations and velocities, e.g. a task batch's ``ref[..., layout.R_A]`` / ``R_V``, with
    ``wind_force`` N in reserve (see :func:`thrust_tilt`)."""
    thrust, tilt = thrust_tilt(acc.double(), vel.double(), vehicle, wind_force)
    return thrust.amax(-1), tilt.amax(-1)


def _periodic_peak(y: torch.Tensor) -> torch.Tensor:
    """Max over the last axis of samples uniform over one period, refined by the parabola
    through the largest sample and its two (cyclic) neighbours."""
    i = y.argmax(-1, keepdim=True)
    n = y.shape[-1]
    y0 = y.gather(-1, i)
    ym, yp = y.gather(-1, (i - 1) % n), y.gather(-1, (i + 1) % n)
    curv = ym - 2 * y0 + yp                          # <= 0 at a sampled maximum
    lift = torch.where(curv < 0, (yp - ym) ** 2 / (-8 * curv).clamp_min(1e-300), torch.zeros_like(y0))
    return (y0 + lift)[..., 0]


def _check_kind(kind):
    if kind not in TRAJECTORY_KINDS:
        raise ValueError(f"reach.kind must be one of {sorted(TRAJECTORY_KINDS)} (closed curves), got {kind!r}")


def _per_task(name, value, unit, strict):
    try:
        t = torch.as_tensor(value, dtype=torch.float64).reshape(-1)
    except (TypeError, ValueError, RuntimeError):
        t = torch.empty(0)
    bad = ~torch.isfinite(t) | ((t <= 0) if strict else (t < 0))
    if t.numel() == 0 or bool(bad.any()):
        got = t.tolist() if t.numel() > 1 else (t.item() if t.numel() else value)
        raise ValueError(f"reach.{name} must be finite and {'>' if strict else '>='} 0 {unit}, got {got!r}")
    return t


def curve_reach(kind: str, speed, size, vehicle: VehicleParams = SIH_QUADX, n_samples: int = N_SAMPLES,
                wind_force: float = 0.0, **curve) -> Tuple[torch.Tensor, torch.Tensor]:
    """``(peak thrust (B,) N, peak tilt (B,) deg)`` over one period of the closed curve ``kind``
    at mean speed ``speed`` (m/s) and size ``size`` (m) (numbers or (B,) tensors), with
    ``wind_force`` N in reserve (see :func:`thrust_tilt`); ``curve``: the curve's other
    parameters (e.g. ``width``, ``tilt``, ``height``, see ``periodic.py``)."""
    _check_kind(kind)
    if isinstance(n_samples, bool) or not isinstance(n_samples, int) or n_samples < 8:
        raise ValueError(f"reach.n_samples must be an int >= 8, got {n_samples!r}")
    speed = _per_task("speed", speed, "m/s", strict=False)
    size = _per_task("size", size, "m", strict=True)
    B = max(speed.numel(), size.numel())
    if speed.numel() not in (1, B) or size.numel() not in (1, B):
        raise ValueError(f"reach: speed ({speed.numel()}) and size ({size.numel()}) must have one entry per task")
    speed, size = speed.expand(B), size.expand(B)
    # per curve, one task per θ: sample 0 of a periodic curve lies at θ = phase, so n phases
    # uniform over 2π are one period uniform in θ (tasks of one curve share its arc length)
    theta = torch.arange(n_samples, dtype=torch.float64) * (2 * math.pi / n_samples)
    acc, vel = [], []
    for v, a in zip(speed.tolist(), size.tolist()):
        s = sample_trajectory(kind, v, 1.0, 1, size=a, phase=theta, **curve)
        acc.append(s.acc[:, 0])
        vel.append(s.vel[:, 0])
    thrust, tilt = thrust_tilt(torch.stack(acc), torch.stack(vel), vehicle, wind_force)
    return _periodic_peak(thrust), _periodic_peak(tilt)


def flyable_sizes(kind: str, speeds, vehicle: VehicleParams = SIH_QUADX, size=2.0,
                  limits: Optional[ReachLimits] = None, n_samples: int = N_SAMPLES, **curve) -> torch.Tensor:
    """Per task (B,) the smallest size (m) >= ``size`` at which the closed curve ``kind`` at mean
    speed ``speeds[i]`` (m/s) asks at most ``limits`` of ``vehicle`` (module docstring): ``size``
    itself where it is flyable already, else a bisection to ``SIZE_RTOL`` (on the flyable side).
    A speed that no size makes flyable is a ``ValueError`` naming it."""
    limits = ReachLimits() if limits is None else limits
    if not isinstance(limits, ReachLimits):
        raise ValueError(f"reach.limits must be a ReachLimits, got {type(limits).__name__}")
    _check_kind(kind)
    speeds = _per_task("speed", speeds, "m/s", strict=False)
    nominal = _per_task("size", size, "m", strict=True)
    if nominal.numel() not in (1, speeds.numel()):
        raise ValueError(f"reach: speed ({speeds.numel()}) and size ({nominal.numel()}) must have one entry per task")
    D = limits.wind_force
    pairs = torch.stack((speeds, nominal.expand(speeds.numel())), -1)
    pairs, inverse = torch.unique(pairs, dim=0, return_inverse=True)   # the grid repeats each cell per seed
    v, lo = pairs[:, 0], pairs[:, 1]

    def ok(v, s):
        return limits.within(*curve_reach(kind, v, s, vehicle, n_samples, D, **curve), vehicle)

    out = lo.clone()
    need = (~ok(v, lo)).nonzero()[:, 0]
    if need.numel():
        v, lo = v[need], lo[need]
        far = lo * MAX_GROWTH
        f_far, t_far = curve_reach(kind, v, far, vehicle, n_samples, D, **curve)
        never = ~limits.within(f_far, t_far, vehicle)
        if bool(never.any()):
            j = int(never.nonzero()[0])
            raise ValueError(
                f"reach.speed {float(v[j]):g} m/s: a {kind} asks {float(f_far[j]):.1f} N and {float(t_far[j]):.1f} deg "
                f"of vehicle {vehicle.name} even at {MAX_GROWTH:g} x its size (weight and drag of "
                f"{vehicle.drag:g} N/(m/s) alone{f', {D:g} N of horizontal wind in reserve' if D else ''}), "
                f"beyond {limits.thrust_limit(vehicle):.1f} N "
                f"({limits.thrust_fraction:g} of 4 x {vehicle.max_rotor_thrust:g} N) or {limits.tilt_max_deg:g} deg")
        # double from the nominal size to the first flyable one (at most log2(MAX_GROWTH) steps),
        # then bisect between it and the last size that was not
        below, hi = lo.clone(), lo.clone()
        beyond = torch.ones_like(lo, dtype=torch.bool)
        while bool(beyond.any()):
            below = torch.where(beyond, hi, below)
            hi = torch.where(beyond, torch.minimum(2 * hi, far), hi)
            beyond = beyond & ~ok(v, hi)
        while bool((hi - below > SIZE_RTOL * hi).any()):
            mid = 0.5 * (below + hi)
            good = ok(v, mid)
            hi, below = torch.where(good, mid, hi), torch.where(good, below, mid)
        out[need] = hi
    return out[inverse]


def flyable_size(kind: str, speed: float, vehicle: VehicleParams = SIH_QUADX, size: float = 2.0,
                 thrust_fraction: float = 0.9, tilt_max_deg: float = 55.0, **curve) -> float:
    """The smallest size (m) >= ``size`` at which ``kind`` at mean speed ``speed`` (m/s) asks at
    most ``thrust_fraction · 4 T_max`` (N) and ``tilt_max_deg`` (deg) of ``vehicle``
    (:func:`flyable_sizes` for one task)."""
    if isinstance(speed, torch.Tensor) and speed.numel() != 1:
        raise ValueError(f"reach.speed must be one number here (flyable_sizes takes many), got {speed.numel()}")
    return float(flyable_sizes(kind, speed, vehicle, size, ReachLimits(thrust_fraction, tilt_max_deg), **curve)[0])

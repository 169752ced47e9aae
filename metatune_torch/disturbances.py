"""Wind / disturbance profiles sampled at the control times ``t_k = k dt``, ``k = 0..N-1``.

Output ``d`` (B, N, 6), the layout of ``layout.D_F`` / ``layout.D_TAU``:
``d[..., 0:3]`` force ``d_f`` in the world frame NED, N; ``d[..., 3:6]`` torque ``d_τ`` in
the body frame FRD, N·m. The torque is prescribed in body axes directly (the attitude is not
known when the profile is drawn), so a "constant" torque stays constant in the body frame.

Each channel (force, torque) is the sum of

* a constant: ``magnitude · dir / ‖dir‖`` (``dir`` None: a random direction per task,
  horizontal for the force, uniform on the sphere for the torque);
* ``gust_count`` "1−cos" gusts ``peak · ½ (1 − cos(2π (t − t₀)/D))`` for ``t₀ ≤ t ≤ t₀ + D``
  (zero elsewhere; smooth onset, maximum ``peak`` at mid-gust): duration ``D`` uniform in
  ``gust_duration``, start ``t₀`` uniform in ``[0, max(T − D, 0)]`` (``T = (N−1) dt``, so gusts
  fit in the horizon when they can), intensity ``u`` uniform in [½, 1]. A gust event acts on
  both channels with the same timing and intensity (``u·gust_force`` N, ``u·gust_torque`` N·m)
  but independent random directions;
* low-pass filtered noise: a stationary first-order Gauss–Markov process per axis with
  standard deviation ``noise_force`` / ``noise_torque`` and time constant ``noise_tau``,
  discretised exactly (``x_{k+1} = a x_k + √(1−a²) σ ξ_k``, ``a = exp(−dt/τ)``).

Randomness comes only from the ``torch.Generator`` passed in; draws are made in float64 on
the generator's device and then moved, so a seed gives the same profile for any ``device``
and ``dtype``. A profile without gusts, noise or random directions needs no generator and is
exactly constant in time.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional, Sequence, Union

import torch


@dataclass(frozen=True)
class WindProfile:
    """Parameters of one task's disturbance (SI units; force world NED, torque body FRD).

    force         N      constant force magnitude
    force_dir     -      (3,) world NED direction of the constant force, or None = random horizontal
    gust_force    N      peak force of the strongest possible gust (each gust: u·gust_force, u ∈ [½, 1])
    gust_count    -      number of 1−cos gust events over the horizon
    gust_duration s      (min, max) of the uniformly drawn gust duration
    gust_vertical -      in [0, 1]: scale of the vertical component of random force gust
                         directions before normalising (0: horizontal gusts, 1: uniform on the sphere)
    noise_force   N      std per axis of the low-pass force noise
    noise_tau     s      time constant of the low-pass noise (force and torque)
    torque        N·m    constant torque magnitude
    torque_dir    -      (3,) body FRD direction of the constant torque, or None = random
    gust_torque   N·m    peak torque of the strongest possible gust
    noise_torque  N·m    std per axis of the low-pass torque noise
    """

    force: float = 0.0
    force_dir: Optional[tuple] = None
    gust_force: float = 0.0
    gust_count: int = 0
    gust_duration: tuple = (0.5, 2.0)
    gust_vertical: float = 0.3
    noise_force: float = 0.0
    noise_tau: float = 0.5
    torque: float = 0.0
    torque_dir: Optional[tuple] = None
    gust_torque: float = 0.0
    noise_torque: float = 0.0

    def __post_init__(self):
        for name, unit in (("force", "N"), ("gust_force", "N"), ("noise_force", "N"),
                           ("torque", "N·m"), ("gust_torque", "N·m"), ("noise_torque", "N·m")):
            _number(f"WindProfile.{name}", getattr(self, name), unit, lo=0.0)
        _number("WindProfile.noise_tau", self.noise_tau, "s", lo=0.0, strict=True)
        _number("WindProfile.gust_vertical", self.gust_vertical, "", lo=0.0)
        if self.gust_vertical > 1:
            raise ValueError(f"WindProfile.gust_vertical must be in [0, 1], got {self.gust_vertical!r}")
        c = self.gust_count
        if isinstance(c, bool) or not isinstance(c, int) or c < 0:
            raise ValueError(f"WindProfile.gust_count must be an int >= 0, got {c!r}")
        dur = tuple(self.gust_duration) if isinstance(self.gust_duration, (tuple, list)) else None
        if dur is None or len(dur) != 2:
            raise ValueError(f"WindProfile.gust_duration must be (min, max) in s, got {self.gust_duration!r}")
        _number("WindProfile.gust_duration[0]", dur[0], "s", lo=0.0, strict=True)
        _number("WindProfile.gust_duration[1]", dur[1], "s", lo=0.0, strict=True)
        if dur[0] > dur[1]:
            raise ValueError(f"WindProfile.gust_duration must have min <= max, got {dur}")
        object.__setattr__(self, "gust_duration", (float(dur[0]), float(dur[1])))
        for name in ("force_dir", "torque_dir"):
            d = getattr(self, name)
            if d is None:
                continue
            d = tuple(d) if isinstance(d, (tuple, list)) else None
            if d is None or len(d) != 3 or not all(
                    isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in d):
                raise ValueError(f"WindProfile.{name} must be None or 3 finite numbers, got {getattr(self, name)!r}")
            if math.hypot(*d) == 0:
                raise ValueError(f"WindProfile.{name} must be a non-zero vector, got {d}")
            object.__setattr__(self, name, tuple(float(x) for x in d))

    @property
    def is_random(self) -> bool:
        """Whether sampling this profile draws random numbers (and so needs a generator)."""
        gusts = self.gust_count > 0 and (self.gust_force > 0 or self.gust_torque > 0)
        return (gusts or self.noise_force > 0 or self.noise_torque > 0
                or (self.force > 0 and self.force_dir is None) or (self.torque > 0 and self.torque_dir is None))


def _number(field, v, unit, lo, strict=False):
    ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and (v > lo if strict else v >= lo)
    if not ok:
        raise ValueError(f"{field} must be a finite number {'>' if strict else '>='} {lo:g} {unit}".rstrip()
                         + f", got {v!r}")


def _unit(v: torch.Tensor) -> torch.Tensor:
    return v / v.norm(dim=-1, keepdim=True).clamp_min(1e-12)


def _gust_shape(t, t0, dur):
    """½(1 − cos(2π(t − t₀)/D)) on [t₀, t₀ + D], else 0; t (N,), t0/dur (B,) -> (B, N)."""
    s = (t[None, :] - t0[:, None]) / dur[:, None]
    inside = (s >= 0) & (s <= 1)
    return torch.where(inside, 0.5 * (1 - torch.cos(2 * math.pi * s)), torch.zeros_like(s))


def sample_disturbance(profile: Union[WindProfile, Sequence[WindProfile]], n_steps: int, dt: float,
                       generator: Optional[torch.Generator] = None, dtype=torch.float64, device=None,
                       *, batch: Optional[int] = None) -> torch.Tensor:
    """Sample disturbances ``(B, N, 6) = [d_f world NED (N), d_τ body FRD (N·m)]`` at ``t_k = k dt``.

    profile : one ``WindProfile`` for all ``batch`` tasks (default batch 1), or a sequence of
              B profiles, one per task (``batch``, if given, must equal its length)
    generator : required when any profile is random (``WindProfile.is_random``)
    """
    if isinstance(profile, WindProfile):
        B = 1 if batch is None else batch
        if isinstance(B, bool) or not isinstance(B, int) or B < 1:
            raise ValueError(f"batch must be an int >= 1, got {batch!r}")
        profiles = [profile] * B
    else:
        profiles = list(profile) if isinstance(profile, (list, tuple)) else None
        if not profiles or not all(isinstance(p, WindProfile) for p in profiles):
            raise ValueError("profile must be a WindProfile or a non-empty sequence of WindProfile")
        B = len(profiles)
        if batch is not None and batch != B:
            raise ValueError(f"batch ({batch}) must equal the number of profiles ({B})")
    if isinstance(n_steps, bool) or not isinstance(n_steps, int) or n_steps < 1:
        raise ValueError(f"n_steps must be an int >= 1, got {n_steps!r}")
    _number("dt", dt, "s", lo=0.0, strict=True)
    if generator is None and any(p.is_random for p in profiles):
        raise ValueError("generator must be a torch.Generator: the profile has gusts, noise or random directions")

    gdev = generator.device if generator is not None else torch.device("cpu")
    f64 = dict(dtype=torch.float64, device=gdev)

    def col(name):
        return torch.tensor([float(getattr(p, name)) for p in profiles], **f64)

    def rand(*shape):
        return torch.rand(*shape, generator=generator, **f64)

    def randn(*shape):
        return torch.randn(*shape, generator=generator, **f64)

    N = n_steps
    t = torch.arange(N, **f64) * dt
    d = torch.zeros(B, N, 6, **f64)

    # Constant parts. Random directions are drawn only when some task needs them, always for
    # all B tasks so that the draw sequence does not depend on which tasks do.
    for sl, mag_name, dir_name, horizontal in ((slice(0, 3), "force", "force_dir", True),
                                               (slice(3, 6), "torque", "torque_dir", False)):
        mag = col(mag_name)
        if bool((mag == 0).all()):
            continue
        dirs = torch.zeros(B, 3, **f64)
        if any(getattr(p, dir_name) is None and getattr(p, mag_name) > 0 for p in profiles):
            if horizontal:
                az = 2 * math.pi * rand(B)
                dirs = torch.stack([torch.cos(az), torch.sin(az), torch.zeros_like(az)], dim=-1)
            else:
                dirs = _unit(randn(B, 3))
        for i, p in enumerate(profiles):
            if getattr(p, dir_name) is not None:
                dirs[i] = _unit(torch.tensor(getattr(p, dir_name), **f64))
        d[:, :, sl] = (mag[:, None] * dirs)[:, None, :].expand(B, N, 3)

    G = max(p.gust_count for p in profiles)
    gust_f, gust_t = col("gust_force"), col("gust_torque")
    if G > 0 and bool(((gust_f > 0) | (gust_t > 0)).any()):
        count = torch.tensor([p.gust_count for p in profiles], device=gdev)
        dmin, dmax = torch.tensor([p.gust_duration for p in profiles], **f64).unbind(-1)
        horizon = (N - 1) * dt
        dur = dmin[:, None] + (dmax - dmin)[:, None] * rand(B, G)
        t0 = (horizon - dur).clamp_min(0.0) * rand(B, G)
        intensity = 0.5 + 0.5 * rand(B, G)
        ones = torch.ones(B, **f64)
        squash = torch.stack([ones, ones, col("gust_vertical")], dim=-1)[:, None, :]  # wind is mostly horizontal
        dir_f = _unit(randn(B, G, 3) * squash)
        dir_t = _unit(randn(B, G, 3))
        active = (torch.arange(G, device=gdev)[None, :] < count[:, None]).to(torch.float64)
        for g in range(G):
            shape = _gust_shape(t, t0[:, g], dur[:, g]) * (intensity[:, g] * active[:, g])[:, None]  # (B, N)
            d[:, :, 0:3] += (gust_f[:, None] * shape)[..., None] * dir_f[:, None, g]
            d[:, :, 3:6] += (gust_t[:, None] * shape)[..., None] * dir_t[:, None, g]

    for sl, name in ((slice(0, 3), "noise_force"), (slice(3, 6), "noise_torque")):
        sigma = col(name)
        if bool((sigma > 0).any()):
            # exact discretisation, per task since tasks may have different time constants
            d[:, :, sl] += _gauss_markov(randn(B, N, 3), sigma, torch.exp(-dt / col("noise_tau")))

    return d.to(dtype=dtype, device=device if device is not None else gdev)


def _gauss_markov(xi, sigma, a, chunk: int = 64):
    """Stationary first-order low-pass noise; xi (B, N, 3) standard normal, sigma and pole a (B,).

    ``x_k = Σ_{j<=k} a^{k-j} e_j`` with ``e_0 = ξ_0`` (stationary start) and ``e_j = √(1−a²) ξ_j``,
    evaluated chunk by chunk with a lower-triangular ``a^{i-j}`` matrix: only non-negative
    powers of ``a`` appear (no overflow), and the Python loop runs N/chunk times, not N.
    """
    B, N, _ = xi.shape
    e = xi * torch.sqrt(1 - a * a)[:, None, None]
    e[:, 0] = xi[:, 0]
    L = min(chunk, N)
    i = torch.arange(L, dtype=xi.dtype, device=xi.device)
    lag = i[:, None] - i[None, :]
    powers = torch.where(lag >= 0, a[:, None, None] ** lag.clamp_min(0), torch.zeros((), dtype=xi.dtype, device=xi.device))
    carry = a[:, None] ** (i + 1)  # (B, L): decay of the previous chunk's last state
    x = torch.empty_like(xi)
    prev = torch.zeros(B, 3, dtype=xi.dtype, device=xi.device)
    for s in range(0, N, L):
        n = min(L, N - s)
        # einsum rather than @: batched float64 matmul with 3 columns is ~10x slower on CPU
        x[:, s:s + n] = torch.einsum("bij,bjc->bic", powers[:, :n, :n], e[:, s:s + n]) + carry[:, :n, None] * prev[:, None, :]
        prev = x[:, s + n - 1]
    return x * sigma[:, None, None]

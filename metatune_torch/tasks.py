"""Tasks and the task distribution: reference trajectory × wind × sensor noise.

A :class:`TaskBatch` holds everything the closed loop needs for B tasks of N steps
(reference tensor, disturbance, noise sequence, initial states) plus what the policy
reads (``task_features``) and what a report needs (kind, speed, wind, seed). A
:class:`TaskDistribution` is plain data (from config) and samples batches from a seed.

Every closed curve is flown at the smallest size >= its nominal one that the vehicle can
fly (``make_tasks(flyable=...)``, ``trajectories.reach``: peak thrust <= 0.9 · 4 T_max and
tilt <= 55° with the vehicle's drag, by differential flatness): the evaluation grid builds its
tasks here, so every backend flies the same, flyable references. The training distribution
keeps its nominal sizes unless ``TaskDistribution.flyable`` says otherwise (see there).

``task_features`` (B, N, 15) is, at each step, the local degree-4 Taylor expansion of the
reference position in physical time, ``[p, v, a/2, j/6, s/24]`` (world NED, SI): for a
minimum-snap reference these are the active segment's polynomial coefficients
re-expanded about ``t_k``; for the closed curves, their local polynomial.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Optional, Sequence

import torch

from .disturbances import WindProfile, sample_disturbance
from .reference import flat_reference, initial_states
from .trajectories import TRAJECTORY_KINDS, TrajectorySamples, sample_min_snap, sample_trajectory
from .trajectories.reach import ReachLimits, flyable_sizes
from .vehicles import SIH_QUADX, VehicleParams

KINDS = tuple(TRAJECTORY_KINDS) + ("min_snap",)

# Curve size per kind relative to ``size``: a 2 m double-eight at 4 m/s asks for 67° of tilt
# and 24 rad/s of body rate, past the SIH quad-X with its motor lag; 1.5× keeps the task
# distribution's 4 m/s within what the vehicle can fly.
SIZE_SCALE = {"double_eight": 1.5}

# make_tasks' default: references within the rotors' reach (trajectories.reach)
FLYABLE = ReachLimits(thrust_fraction=0.9, tilt_max_deg=55.0)


@dataclass(frozen=True)
class SensorNoise:
    """Standard deviations of the additive sensor noise (white, per axis)."""

    pos: float = 0.005    # m
    att: float = 0.002    # rad (rotation vector)
    rate: float = 0.01    # rad/s

    def __post_init__(self):
        for name in ("pos", "att", "rate"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"noise.{name} must be a finite number >= 0, got {v!r}")

    def sample(self, B, N, generator, dtype, device, scale=None):
        """White noise (B, N+1, 9); ``scale`` (B,) multiplies each task's standard deviations."""
        std = torch.tensor((self.pos,) * 3 + (self.att,) * 3 + (self.rate,) * 3, dtype=torch.float64)
        if float(std.max()) == 0:
            return torch.zeros(B, N + 1, 9, dtype=dtype, device=device)
        n = torch.randn(B, N + 1, 9, generator=generator, dtype=torch.float64) * std
        if scale is not None:
            n = n * torch.as_tensor(scale, dtype=torch.float64).reshape(B, 1, 1)
        return n.to(dtype=dtype, device=device)


def _range(name, value, lo_ok=None, hi_ok=None, integer=False):
    """A validated ``(lo, hi)`` pair of the randomisation (``lo == hi``: fixed)."""
    try:
        lo, hi = (float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"task.randomise.{name} must be a pair [lo, hi], got {value!r}") from None
    ok = math.isfinite(lo) and math.isfinite(hi) and lo <= hi
    ok = ok and (lo_ok is None or lo >= lo_ok) and (hi_ok is None or hi <= hi_ok)
    ok = ok and (not integer or (lo == int(lo) and hi == int(hi)))
    if not ok:
        bounds = f"within [{lo_ok}, {hi_ok}]" if hi_ok is not None else f">= {lo_ok}"
        raise ValueError(f"task.randomise.{name} must be [lo, hi] with lo <= hi{' integers' if integer else ''} "
                         f"{bounds}, got {list(value)}")
    return (int(lo), int(hi)) if integer else (lo, hi)


@dataclass(frozen=True)
class DomainRandomisation:
    """Per-task plant parameters drawn around the vehicle's (uniform in each range).

    mass_rel, inertia_rel   relative change (−0.15, 0.15) = ±15 %; inertia per axis
    drag_scale              factor on the vehicle's linear drag (N/(m/s))
    damping_scale           factor on the vehicle's angular damping (N·m/(rad/s))
    motor_tau               motor time constant, s
    t_max_rel               relative change of the maximum rotor thrust
    latency_steps           measurement delay in whole control steps, inclusive
                            (``layout.MAX_DELAY`` at most; one 5 ms step = the evaluation plant)
    noise_scale             factor on the sensor noise standard deviations

    ``DomainRandomisation.nominal()`` is the vehicle itself with one step of latency.
    """

    mass_rel: tuple = (-0.15, 0.15)
    inertia_rel: tuple = (-0.15, 0.15)
    drag_scale: tuple = (0.5, 1.5)
    damping_scale: tuple = (0.5, 1.5)
    motor_tau: tuple = (0.03, 0.07)
    t_max_rel: tuple = (-0.1, 0.1)
    latency_steps: tuple = (0, 2)
    noise_scale: tuple = (0.5, 1.5)

    def __post_init__(self):
        from . import layout as L
        for name, lo, hi in (("mass_rel", -0.9, 10.0), ("inertia_rel", -0.9, 10.0), ("drag_scale", 0.0, None),
                             ("damping_scale", 0.0, None), ("motor_tau", 0.0, None), ("t_max_rel", -0.9, 10.0),
                             ("noise_scale", 0.0, None)):
            object.__setattr__(self, name, _range(name, getattr(self, name), lo, hi))
        object.__setattr__(self, "latency_steps", _range("latency_steps", self.latency_steps, 0, L.MAX_DELAY,
                                                         integer=True))

    @classmethod
    def nominal(cls, vehicle: VehicleParams = SIH_QUADX, latency_steps: int = 1) -> "DomainRandomisation":
        return cls(mass_rel=(0.0, 0.0), inertia_rel=(0.0, 0.0), drag_scale=(1.0, 1.0), damping_scale=(1.0, 1.0),
                   motor_tau=(vehicle.motor_tau,) * 2, t_max_rel=(0.0, 0.0), latency_steps=(latency_steps,) * 2,
                   noise_scale=(1.0, 1.0))

    def sample(self, batch: int, vehicle: VehicleParams, dt: float, generator) -> tuple:
        """``(plant parameters (B, X_PAR_DIM) float64, noise scale (B,))`` for ``batch`` tasks."""
        from .dynamics import plant_parameters
        u = lambda r, *s: r[0] + (r[1] - r[0]) * torch.rand(batch, *s, generator=generator,  # noqa: E731
                                                             dtype=torch.float64)
        J = torch.tensor(vehicle.inertia, dtype=torch.float64)
        lo, hi = self.latency_steps
        delay = torch.randint(lo, hi + 1, (batch,), generator=generator)
        par = plant_parameters(vehicle, dt, batch, mass=vehicle.mass * (1 + u(self.mass_rel)),
                               inertia=J * (1 + u(self.inertia_rel, 3)), drag=vehicle.drag * u(self.drag_scale),
                               angular_damping=vehicle.angular_damping * u(self.damping_scale),
                               motor_tau=u(self.motor_tau), t_max=vehicle.max_rotor_thrust * (1 + u(self.t_max_rel)),
                               delay_steps=delay, dtype=torch.float64)
        return par, u(self.noise_scale)


@dataclass
class TaskBatch:
    """B tasks of N control steps (see ``layout.py`` for every tensor's layout)."""

    ref: torch.Tensor            # (B, N, 25)
    dist: torch.Tensor           # (B, N, 6)
    noise: torch.Tensor          # (B, N+1, 9)
    x0: torch.Tensor             # (B, 22)
    xh0: torch.Tensor            # (B, 24)
    task_features: torch.Tensor  # (B, N, 15)
    kinds: tuple                 # trajectory kind per task
    speeds: torch.Tensor         # (B,) m/s
    wind: tuple                  # WindProfile per task
    seed: int
    dt: float
    sizes: Optional[torch.Tensor] = None  # (B,) m, curve size flown (min_snap: its waypoint box scale)

    @property
    def batch(self) -> int:
        return self.ref.shape[0]

    @property
    def n_steps(self) -> int:
        return self.ref.shape[1]

    def inputs(self) -> tuple:
        """``(x0, xh0, ref, dist, noise)`` in the order the rollout functions take them."""
        return self.x0, self.xh0, self.ref, self.dist, self.noise

    def to(self, dtype=None, device=None) -> "TaskBatch":
        mv = lambda t: t.to(dtype=dtype if t.is_floating_point() else None, device=device)  # noqa: E731
        return replace(self, ref=mv(self.ref), dist=mv(self.dist), noise=mv(self.noise), x0=mv(self.x0),
                       xh0=mv(self.xh0), task_features=mv(self.task_features), speeds=mv(self.speeds),
                       sizes=None if self.sizes is None else mv(self.sizes))

    def split(self, index) -> "TaskBatch":
        """The sub-batch of tasks ``index`` (a slice or a sequence of task numbers)."""
        idx = list(range(self.batch))[index] if isinstance(index, slice) else [int(i) for i in index]
        t = torch.as_tensor(idx, dtype=torch.long, device=self.ref.device)
        return replace(self, ref=self.ref[t], dist=self.dist[t], noise=self.noise[t], x0=self.x0[t],
                       xh0=self.xh0[t], task_features=self.task_features[t], kinds=tuple(self.kinds[i] for i in idx),
                       speeds=self.speeds[t.cpu()], wind=tuple(self.wind[i] for i in idx),
                       sizes=None if self.sizes is None else self.sizes[t.to(self.sizes.device)])


def taylor_features(traj: TrajectorySamples) -> torch.Tensor:
    """``[p, v, a/2, j/6, s/24]`` (B, N, 15), see the module docstring."""
    return torch.cat((traj.pos, traj.vel, traj.acc / 2, traj.jerk / 6, traj.snap / 24), dim=-1)


def _cat_samples(parts: Sequence[TrajectorySamples]) -> TrajectorySamples:
    names = ("pos", "vel", "acc", "jerk", "snap", "yaw", "yaw_rate", "yaw_acc")
    cat = {n: torch.cat([getattr(p, n) for p in parts], 0) for n in names}
    return TrajectorySamples(**cat, coeffs=torch.zeros(*cat["yaw"].shape, 0, dtype=cat["yaw"].dtype))


def make_tasks(kinds: Sequence[str], speeds, winds: Sequence[WindProfile], n_steps: int, dt: float = 0.005,
               noise: SensorNoise = SensorNoise(), seed: int = 0, dtype=torch.float64, device=None,
               min_snap_waypoints: int = 5, size: float = 2.0, altitude: float = 2.0,
               vehicle: VehicleParams = SIH_QUADX, randomise: "DomainRandomisation" = None,
               flyable: Optional[ReachLimits] = FLYABLE, heading_deg: float = 0.0) -> TaskBatch:
    """Build the tasks ``kinds[i]`` at ``speeds[i]`` (m/s) in wind ``winds[i]``, deterministically
    from ``seed``. The training plant of each task is ``vehicle`` with parameters drawn by
    ``randomise`` (None: the vehicle itself, one step of latency); the flight starts on the
    reference with the motors delivering its thrust.

    A closed curve's nominal size is ``size · SIZE_SCALE[kind]`` (m); with ``flyable`` (default
    :data:`FLYABLE`) it grows, shape and mean speed kept, to the smallest size whose reference
    asks at most ``flyable`` of the nominal ``vehicle`` (``reach.flyable_sizes``; a speed that
    no size makes flyable is a ``ValueError``); None: the nominal size. ``min_snap`` keeps
    ``size``. The sizes flown are ``TaskBatch.sizes``. ``heading_deg`` turns every reference
    (path and yaw) about the world's vertical axis by that angle (deg, NED: positive from north
    towards east), the wind and the plants unchanged: the same tasks seen from another heading."""
    B = len(kinds)
    speeds = torch.as_tensor(speeds, dtype=torch.float64).reshape(-1)
    if speeds.numel() == 1:
        speeds = speeds.expand(B).clone()
    if speeds.numel() != B or len(winds) != B:
        raise ValueError(f"tasks: kinds ({B}), speeds ({speeds.numel()}) and winds ({len(winds)}) must have one entry per task")
    for k in kinds:
        if k not in KINDS:
            raise ValueError(f"task.kind must be one of {list(KINDS)}, got {k!r}")
    if not bool(torch.isfinite(speeds).all()) or bool((speeds < 0).any()):
        raise ValueError(f"task.speed must be finite and >= 0 m/s, got {speeds.tolist()}")
    if flyable is not None and not isinstance(flyable, ReachLimits):
        raise ValueError(f"task.flyable must be a ReachLimits or None, got {type(flyable).__name__}")
    gen = torch.Generator().manual_seed(int(seed))
    parts, order, sizes = [], [], torch.full((B,), float(size), dtype=torch.float64)
    for kind in dict.fromkeys(kinds):
        idx = [i for i, k in enumerate(kinds) if k == kind]
        order += idx
        if kind == "min_snap":
            parts.append(_random_min_snap(speeds[idx], n_steps, dt, gen, min_snap_waypoints, size, altitude))
        else:
            nominal = size * SIZE_SCALE.get(kind, 1.0)
            s = torch.full((len(idx),), float(nominal), dtype=torch.float64) if flyable is None else \
                flyable_sizes(kind, speeds[idx], vehicle, nominal, flyable)
            sizes[idx] = s
            parts.append(sample_trajectory(kind, speeds[idx], dt, n_steps, size=s, altitude=altitude))
    inv = torch.argsort(torch.as_tensor(order))
    traj = _cat_samples(parts)
    traj = TrajectorySamples(*(getattr(traj, n)[inv] for n in ("pos", "vel", "acc", "jerk", "snap", "yaw",
                                                                 "yaw_rate", "yaw_acc", "coeffs")))
    if heading_deg:
        traj = _turned(traj, math.radians(float(heading_deg)))
    ref = flat_reference(traj, vehicle.gravity)
    rnd = DomainRandomisation.nominal(vehicle) if randomise is None else randomise
    par, noise_scale = rnd.sample(B, vehicle, dt, gen)
    x0, xh0 = initial_states(ref, vehicle, dt, par)
    dist = sample_disturbance(list(winds), n_steps, dt, generator=gen, dtype=torch.float64)
    n = noise.sample(B, n_steps, gen, torch.float64, None, scale=noise_scale)
    mv = lambda t: t.to(dtype=dtype, device=device)  # noqa: E731
    return TaskBatch(ref=mv(ref), dist=mv(dist), noise=mv(n), x0=mv(x0), xh0=mv(xh0),
                     task_features=mv(taylor_features(traj)), kinds=tuple(kinds), speeds=speeds.to(device=device),
                     wind=tuple(winds), seed=int(seed), dt=dt, sizes=sizes.to(device=device))


def _turned(traj: TrajectorySamples, psi: float) -> TrajectorySamples:
    """``traj`` turned by ``psi`` rad about the world's vertical (z, NED) axis through the origin."""
    c, s = math.cos(psi), math.sin(psi)
    rz = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=traj.pos.dtype)
    turn = lambda v: v @ rz.T  # noqa: E731
    return TrajectorySamples(turn(traj.pos), turn(traj.vel), turn(traj.acc), turn(traj.jerk), turn(traj.snap),
                             traj.yaw + psi, traj.yaw_rate, traj.yaw_acc, traj.coeffs)


def _random_min_snap(speeds, n_steps, dt, gen, M, size, altitude) -> TrajectorySamples:
    """Random waypoints in a box (±2·size m horizontally, altitude ± size/2), segment times
    from distance / speed (at least 1 s), so the mean speed is at most the requested one."""
    B = speeds.numel()
    horiz = (torch.rand(B, M, 2, generator=gen, dtype=torch.float64) * 2 - 1) * 2 * size
    z = -(altitude + (torch.rand(B, M, 1, generator=gen, dtype=torch.float64) - 0.5) * size)
    wp = torch.cat((horiz, z), -1)
    dist = (wp[:, 1:] - wp[:, :-1]).norm(dim=-1)
    # min-snap starts and stops at rest: 1.5× the distance/speed time keeps peaks moderate,
    # and at least 1 s a segment keeps two close waypoints from asking for a violent jerk
    durations = (1.5 * dist / speeds.clamp_min(0.5)[:, None]).clamp_min(1.0)
    return sample_min_snap(wp, durations, dt, n_steps)


@dataclass(frozen=True)
class TaskDistribution:
    """p(T): kinds drawn uniformly, speed uniform in ``speed`` (m/s), wind with a constant
    force uniform in ``[0, force]`` N (random horizontal direction), constant body torque
    uniform in ``[0, torque]`` N·m, ``gusts`` 1−cos gusts of up to ``gust_force`` N /
    ``gust_torque`` N·m, and low-pass turbulence of std ``noise_force`` N / ``noise_torque`` N·m
    per axis (time constant 0.5 s, as the grid's). ``duration`` s of flight at control period
    ``dt`` s.

    ``coupled_wind`` (default False): one wind strength ``a`` uniform in [0, 1] per task scales
    every magnitude above together (constant force and torque, gusts, turbulence), as the
    evaluation grid's levels do (level 2 is level 1 doubled; ``a`` = 0, ½, 1 are levels 0, 1, 2
    for the PX4 preset's ``conf/task/px4.yaml``). False: the constant force and torque are drawn
    independently and the gusts and turbulence are the same for every task.

    ``flyable`` (a ``ReachLimits`` or its fields as a mapping; default None) grows each curve to
    what the nominal vehicle can fly, as the evaluation grid does; None keeps the nominal sizes:
    a task's plant is randomised around the vehicle (mass, T_max, drag), so the nominal
    vehicle's reach is no guarantee per task anyway, and the results measured so far were
    trained on the nominal sizes."""

    kinds: tuple = ("circle_2d", "circle_3d", "figure8", "double_eight", "min_snap")
    speed: tuple = (2.0, 4.0)
    force: float = 2.0
    torque: float = 0.05
    gusts: int = 1
    gust_force: float = 1.0
    gust_torque: float = 0.02
    noise_force: float = 0.0
    noise_torque: float = 0.0
    coupled_wind: bool = False
    duration: float = 5.0
    dt: float = 0.005
    noise: SensorNoise = field(default_factory=SensorNoise)
    randomise: Optional[DomainRandomisation] = field(default_factory=DomainRandomisation)
    flyable: Optional[ReachLimits] = None
    heading_deg: float = 0.0   # deg: every task's path and yaw turned about the vertical (make_tasks)

    def __post_init__(self):
        object.__setattr__(self, "kinds", tuple(self.kinds))
        if not (isinstance(self.heading_deg, (int, float)) and -360.0 <= float(self.heading_deg) <= 360.0):
            raise ValueError(f"task.heading_deg must be a number of degrees in [-360, 360], got {self.heading_deg!r}")
        if not self.kinds:
            raise ValueError("task.kinds must name at least one kind")
        for k in self.kinds:
            if k not in KINDS:
                raise ValueError(f"task.kinds: each must be one of {list(KINDS)}, got {k!r}")
        lo, hi = (float(v) for v in self.speed)
        if not (0 <= lo <= hi and math.isfinite(hi)):
            raise ValueError(f"task.speed must be [lo, hi] with 0 <= lo <= hi m/s, got {self.speed}")
        for name in ("force", "torque", "gust_force", "gust_torque", "noise_force", "noise_torque"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v >= 0):
                raise ValueError(f"task.{name} must be a finite number >= 0, got {v!r}")
        if not isinstance(self.coupled_wind, bool):
            raise ValueError(f"task.coupled_wind must be true or false, got {self.coupled_wind!r}")
        if not (self.duration > 0 and self.dt > 0 and self.duration >= self.dt):
            raise ValueError(f"task.duration ({self.duration} s) and task.dt ({self.dt} s) must be > 0, duration >= dt")
        if isinstance(self.noise, dict):
            object.__setattr__(self, "noise", SensorNoise(**self.noise))
        if isinstance(self.randomise, dict):
            object.__setattr__(self, "randomise", DomainRandomisation(**self.randomise))
        if self.flyable is not None and not isinstance(self.flyable, ReachLimits):
            try:
                object.__setattr__(self, "flyable", ReachLimits(**dict(self.flyable)))
            except TypeError as e:
                raise ValueError(f"task.flyable: {e}") from None

    @property
    def n_steps(self) -> int:
        return int(round(self.duration / self.dt))

    def wind(self, a: float, b: float) -> WindProfile:
        """One task's wind from its two uniform draws ``a``, ``b`` in [0, 1] (class docstring)."""
        if self.coupled_wind:
            g = n = b = a
        else:
            g = n = 1.0
        return WindProfile(force=float(self.force * a), torque=float(self.torque * b), gust_count=self.gusts,
                           gust_force=float(self.gust_force * g), gust_torque=float(self.gust_torque * g),
                           noise_force=float(self.noise_force * n), noise_torque=float(self.noise_torque * n))

    def sample(self, batch: int, seed: int, dtype=torch.float64, device=None,
               vehicle: VehicleParams = SIH_QUADX) -> TaskBatch:
        if batch < 1:
            raise ValueError(f"batch must be >= 1, got {batch}")
        g = torch.Generator().manual_seed(int(seed))
        kinds = [self.kinds[int(i)] for i in torch.randint(len(self.kinds), (batch,), generator=g)]
        lo, hi = self.speed
        speeds = lo + (hi - lo) * torch.rand(batch, generator=g, dtype=torch.float64)
        u = torch.rand(batch, 2, generator=g, dtype=torch.float64)
        winds = [self.wind(a, b) for a, b in u.tolist()]
        return make_tasks(kinds, speeds, winds, self.n_steps, self.dt, self.noise, seed=seed * 7919 + 1,
                          dtype=dtype, device=device, vehicle=vehicle, randomise=self.randomise,
                          flyable=self.flyable, heading_deg=self.heading_deg)

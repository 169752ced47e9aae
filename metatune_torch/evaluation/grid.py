"""The paper's evaluation grid (Table II): speed × wind level × trajectory × seed.

A *cell* is (speed m/s, wind level, trajectory kind); each cell is flown once per seed by
every method (``baseline``, ``policy``) on the same tasks: a seed fixes the wind
realisation and the sensor noise, shared by all kinds and speeds of that wind level, so the
comparison is paired. Flights are batched: ``cells_per_batch`` cells × all seeds go to one
``Backend.fly`` call (a batch costs about as much as one flight on CPU).

Wind levels (``WIND_LEVELS``), physical quantities for the 1 kg SIH quad-X (weight 9.81 N,
roll/pitch torque authority ≈ 2 N·m at hover thrust), force in world NED, torque in body FRD:

* level 0 — calm: no disturbance.
* level 1 — moderate wind: a constant horizontal force of 1 N (≈ 10 % of the weight; with the
  SIH drag of 1 N/(m/s) it is the push of a steady 1 m/s wind) in a random azimuth, a constant
  0.02 N·m torque about a random body axis (≈ 1 % of the authority; a 2 mm lateral c.g.
  offset at hover thrust), two 1−cos gusts of 0.5–1 N and 0.01–0.02 N·m lasting 0.5–2 s
  (mostly horizontal), and turbulence: low-pass (τ = 0.5 s) noise of 0.2 N / 0.004 N·m std
  per axis.
* level 2 — strong wind: every magnitude of level 1 doubled (2 N constant ≈ 12° of lean to
  hold, gusts up to 2 N / 0.04 N·m, turbulence 0.4 N / 0.008 N·m). It is at the top of the
  training distribution's range (``TaskDistribution``: up to 2 N, 0.05 N·m) and survivable
  for the SIH quad-X with gains whose rotational ESO respects its 50 ms motor lag.

References (``cell_tasks``): one per (speed, kind), the same at every wind level so that the
levels compare like with like. Each is sized to be within the rotors' reach *in the strongest
wind*: ``GRID_REACH`` keeps, on top of the reference's own demand (≤ 0.9 · 4 T_max, ≤ 55°),
the largest horizontal force of the wind levels in reserve (level 2: 2 N constant + a 2 N
gust = 4 N, in any azimuth; ``trajectories.reach``). A curve that asks more grows, shape and
speed kept. On the SIH quad-X this grows the 4 m/s 3D circle (2.02 -> 3.26 m) and the 3 and
4 m/s figure-8s (2 -> 2.34 m, 2.94 -> 4.63 m; ``python benchmarks/reach.py``): sized for
calm air only, the 4 m/s figure-8 asked 56–57° in levels 1 and 2 on PX4 SITL and crashed for
every method, PX4's own position controller included.

Per flight: position RMSE ``sqrt(mean_k ‖p_k − p_ref,k‖²)`` (m) over the whole flight,
ground truth of the backend, and a status: ``ok``, ``crash`` (the controller diverged: no
RMSE, never averaged) or ``aborted:<reason>`` (the flight was cut short by something that is
not the controller: link loss, a companion that could not keep up, Ctrl-C, ...; no RMSE,
neither averaged nor counted as a crash; ``evaluation.backend``). Per cell and method: mean
± sample std (ddof = 1; 0 for one flight) over the ``ok`` flights, the crash and abort counts.

A grid that cannot finish (the backend lost its vehicle, Ctrl-C) returns what was flown:
every flight it did not fly is ``aborted:not_flown`` and ``GridResult.halted`` says why.
"""
from __future__ import annotations

import functools
import logging
import math
import os
from dataclasses import dataclass, field, replace
from typing import Dict, List, Optional, Sequence

import torch

from ..artefact import Artefact, _int, _real
from .backend import BackendError, is_aborted
from ..disturbances import WindProfile, sample_disturbance
from ..tasks import FLYABLE, KINDS, SensorNoise, TaskBatch, make_tasks
from ..trajectories.reach import ReachLimits
from ..vehicles import VehicleParams

log = logging.getLogger(__name__)

WIND_LEVELS: Dict[int, WindProfile] = {
    0: WindProfile(),
    1: WindProfile(force=1.0, torque=0.02, gust_count=2, gust_force=1.0, gust_torque=0.02,
                   gust_duration=(0.5, 2.0), noise_force=0.2, noise_torque=0.004, noise_tau=0.5),
    2: WindProfile(force=2.0, torque=0.04, gust_count=2, gust_force=2.0, gust_torque=0.04,
                   gust_duration=(0.5, 2.0), noise_force=0.4, noise_torque=0.008, noise_tau=0.5),
}
# What every cell's reference leaves the rotors: make_tasks' limits, and the strongest level's
# constant force plus its strongest gust in reserve, horizontal (module docstring). The gusts'
# small vertical part and the turbulence (not bounded) are left to the 10 % thrust margin.
GRID_REACH = ReachLimits(FLYABLE.thrust_fraction, FLYABLE.tilt_max_deg,
                         wind_force=max(w.force + w.gust_force for w in WIND_LEVELS.values()))
WIND_LABELS = {0: "0 (calm)", 1: "1 (1 N, 0.02 N·m)", 2: "2 (2 N, 0.04 N·m)"}
GRID_KINDS = ("circle_2d", "circle_3d", "figure8")
METHODS = ("baseline", "policy")


# Accepted ranges of the grid's values (GridSpec names them in its errors). A speed also has to be
# one the flown vehicle can fly on every kind of the grid (check_reach, before anything flies).
MAX_SPEED = 50.0        # m/s (180 km/h): beyond the multirotors this package models; the SIH
#                         quad-X's own drag limits it to ~15 m/s (check_reach)
MAX_SEEDS = 1000        # seeds per cell
MAX_SEED = 2 ** 63 - 1  # torch.Generator.manual_seed takes [0, 2^64); one bound for every backend
MAX_DURATION = 600.0    # s per flight
# Peak memory of one Backend.fly batch per flight and control tick: the tasks (reference,
# disturbance, noise, features and make_tasks' intermediates) dominate, the flight's logs reuse
# that memory (``python benchmarks/eval_memory.py``: 2.0-2.1 KB measured; 3 KB keeps a margin).
BYTES_PER_FLIGHT_TICK = 3072


@dataclass(frozen=True)
class GridSpec:
    """What to fly. speeds m/s in (0, MAX_SPEED]; wind_levels keys of ``WIND_LEVELS``; kinds
    trajectory kinds (``tasks.KINDS``); seeds (distinct ints in [0, MAX_SEED], or a count n in
    [1, MAX_SEEDS] meaning 0..n−1); duration s per flight in (0, MAX_DURATION]; no value repeated.
    Every error is one line naming the field (``grid.<field>``) and the accepted range."""

    speeds: tuple = (2.0, 3.0, 4.0)
    wind_levels: tuple = (0, 1, 2)
    kinds: tuple = GRID_KINDS
    seeds: tuple = (0, 1, 2)
    duration: float = 10.0
    cells_per_batch: int = 9

    def __post_init__(self):
        set_ = lambda n, v: object.__setattr__(self, n, v)  # noqa: E731
        speeds = _seq("grid.speeds", self.speeds, f"speeds in (0, {MAX_SPEED:g}] m/s")
        for s in speeds:
            if not (_real(s) and math.isfinite(s) and 0 < s <= MAX_SPEED):
                raise ValueError(f"grid.speeds: each speed must lie in (0, {MAX_SPEED:g}] m/s (mean speed of the "
                                 f"reference; no multirotor modelled here flies faster), got {s!r}")
        set_("speeds", _distinct("grid.speeds", [float(s) for s in speeds]))
        levels = _seq("grid.wind_levels", self.wind_levels, f"levels from {sorted(WIND_LEVELS)}")
        for w in levels:
            if not (_real(w) and w in WIND_LEVELS):
                raise ValueError(f"grid.wind_levels: each level must be one of {sorted(WIND_LEVELS)}, got {w!r}")
        set_("wind_levels", _distinct("grid.wind_levels", [int(w) for w in levels]))
        kinds = _seq("grid.kinds", self.kinds, f"kinds from {list(KINDS)}")
        for k in kinds:
            if not isinstance(k, str) or k not in KINDS:
                raise ValueError(f"grid.kinds: each kind must be one of {list(KINDS)}, got {k!r}")
        set_("kinds", _distinct("grid.kinds", kinds))
        seeds, what = self.seeds, f"a count n in [1, {MAX_SEEDS}] (seeds 0..n-1) or a list of distinct seeds in " \
                                  f"[0, {MAX_SEED}]"
        if _int(seeds):
            if not 1 <= seeds <= MAX_SEEDS:
                raise ValueError(f"grid.seeds must be {what}, got {seeds}")
            seeds = list(range(seeds))
        elif isinstance(seeds, (str, bytes)) or not hasattr(seeds, "__iter__"):
            raise ValueError(f"grid.seeds must be {what}, got {seeds!r}")
        seeds = _seq("grid.seeds", seeds, what)
        for s in seeds:
            if not (_int(s) and 0 <= s <= MAX_SEED):
                raise ValueError(f"grid.seeds: each seed must be an integer in [0, {MAX_SEED}], got {s!r}")
        if len(seeds) > MAX_SEEDS:
            raise ValueError(f"grid.seeds must be {what}, got {len(seeds)} seeds")
        set_("seeds", _distinct("grid.seeds", seeds))
        d = self.duration
        if not (_real(d) and math.isfinite(d) and 0 < d <= MAX_DURATION):
            raise ValueError(f"grid.duration must lie in (0, {MAX_DURATION:g}] s per flight, got {d!r}")
        c = self.cells_per_batch
        if not (_int(c) and c >= 1):
            raise ValueError(f"grid.cells_per_batch must be an integer >= 1, got {c!r}")

    @property
    def cells(self) -> List[tuple]:
        """``(speed, wind_level, kind)`` in table order (speed, then wind, then kind)."""
        return [(s, w, k) for s in self.speeds for w in self.wind_levels for k in self.kinds]


def _seq(field_name, v, what):
    if isinstance(v, (str, bytes, dict)) or not hasattr(v, "__iter__"):
        raise ValueError(f"{field_name} must be a list of {what}, got {v!r}")
    v = list(v)
    if not v:
        raise ValueError(f"{field_name} must not be empty (a list of {what})")
    return v


def _distinct(field_name, values) -> tuple:
    seen = set()
    for v in values:
        if v in seen:
            raise ValueError(f"{field_name} must not repeat a value, got {v!r} twice in {list(values)}")
        seen.add(v)
    return tuple(values)


def batch_bytes(spec: GridSpec, dt: float) -> tuple:
    """``(flights, ticks, bytes)`` of the largest ``Backend.fly`` batch of ``spec`` at control
    period ``dt`` s: peak memory estimate ``flights · ticks · BYTES_PER_FLIGHT_TICK``."""
    flights = min(spec.cells_per_batch, len(spec.cells)) * len(spec.seeds)
    ticks = max(1, int(round(spec.duration / dt)))
    return flights, ticks, flights * ticks * BYTES_PER_FLIGHT_TICK


def memory_budget() -> int:
    """Bytes a batch may take: half of this machine's physical memory (8 GiB where unknown)."""
    try:
        return os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE") // 2
    except (ValueError, OSError, AttributeError):
        return 8 << 30


def check_size(spec: GridSpec, dt: float, budget: Optional[int] = None):
    """Refuse (``ValueError`` naming the grid fields) a grid whose batch would not fit in
    ``budget`` bytes (default :func:`memory_budget`), before anything is allocated."""
    budget = memory_budget() if budget is None else budget
    flights, ticks, need = batch_bytes(spec, dt)
    if need > budget:
        gib = lambda b: f"{b / 2 ** 30:.3g} GiB"  # noqa: E731
        raise ValueError(f"grid: one batch of {flights} flights x {ticks} ticks ({spec.duration:g} s at dt {dt:g} s) "
                         f"needs about {gib(need)}, more than the {gib(budget)} allowed (half of this machine's "
                         f"memory); lower grid.cells_per_batch (now {spec.cells_per_batch}), grid.seeds or "
                         "grid.duration")


def check_reach(spec: GridSpec, dt: float, vehicle: Optional[VehicleParams] = None):
    """Refuse (``ValueError`` naming ``grid.speeds`` and the accepted range) a speed at which the
    grid cannot build a kind's reference for ``vehicle``: ``tasks.make_tasks`` refuses a closed
    curve that no size makes flyable (the vehicle's drag alone is beyond its thrust or tilt), and
    that is said here, before anything flies, rather than part way through the grid. What is
    buildable is make_tasks' to say (this asks it, at the grid's fastest speed per kind: the
    demand at any size grows with the speed); the range is the fastest buildable speed, found by
    bisection to 0.05 m/s only when a speed is refused."""
    fastest = max(spec.speeds)
    for kind in spec.kinds:
        why = _unbuildable(kind, fastest, dt, vehicle)
        if why is None:
            continue
        lo, hi = 0.0, fastest   # 0 m/s (hover) always builds
        while hi - lo > 0.05:
            mid = 0.5 * (lo + hi)
            lo, hi = (lo, mid) if _unbuildable(kind, mid, dt, vehicle) else (mid, hi)
        name = vehicle.name if vehicle is not None else "the default vehicle"
        top = math.floor(lo / 0.05 + 1e-9) * 0.05   # on the buildable side
        raise ValueError(f"grid.speeds: each speed must lie in (0, {top:.2f}] m/s for a {kind} on vehicle {name}, "
                         f"got {fastest:g} ({why})")


@functools.lru_cache(maxsize=256)
def _unbuildable(kind: str, speed: float, dt: float, vehicle: Optional[VehicleParams]) -> Optional[str]:
    """Why ``make_tasks`` refuses ``kind`` at ``speed`` m/s (None: it builds). Cached: prepare()
    and run_grid() both ask, and a task's reference can take a second to size."""
    try:
        cell_tasks([(speed, 0, kind)], [0], 2, dt, SensorNoise(0.0, 0.0, 0.0), vehicle=vehicle)
    except ValueError as e:
        return str(e)
    return None


@dataclass
class Flight:
    """One flight's result. rmse m (None unless ok); rmse_est m against the backend's own
    position estimate (None unless ok, or not logged); crash_step first flagged tick;
    status ok | crash | aborted:<reason> (None: from ``crashed``)."""

    speed: float
    wind_level: int
    kind: str
    seed: int
    method: str
    crashed: bool
    crash_step: int
    rmse: Optional[float]
    rmse_est: Optional[float] = None
    status: Optional[str] = None

    def __post_init__(self):
        if self.status is None:
            self.status = "crash" if self.crashed else "ok"
        if self.status not in ("ok", "crash") and not is_aborted(self.status):
            raise ValueError(f"flight status must be ok, crash or aborted:<reason>, got {self.status!r}")
        self.crashed = self.status == "crash"

    @property
    def ok(self) -> bool:
        return self.status == "ok"

    @property
    def aborted(self) -> bool:
        return is_aborted(self.status)


@dataclass
class GridResult:
    """All flights, plus the error time series of the plotted flights.

    traces[(kind, method)] = {"t": (N,), "err": (N, 3) p − p_ref world NED m, "crash_step": int,
    "crashed": bool, "status": str, "gains": (N, 18) or None} for the flight at ``trace_cell``
    speed and wind level and the first seed. ``halted``: why the grid stopped early (None: it did not).
    """

    spec: GridSpec
    flights: List[Flight]
    labels: Dict[str, str]
    backend: str
    traces: dict = field(default_factory=dict)
    trace_cell: tuple = ()
    halted: Optional[str] = None


def cell_tasks(cells: Sequence[tuple], seeds: Sequence[int], n_steps: int, dt: float,
               noise: SensorNoise = SensorNoise(), dtype=torch.float64,
               vehicle: Optional[VehicleParams] = None, reach: ReachLimits = GRID_REACH) -> TaskBatch:
    """Tasks for ``cells × seeds`` (row ``i·S + j`` = cell i, seed j). The references come
    from ``make_tasks`` sized by ``reach`` (default ``GRID_REACH``; ``tasks.FLYABLE``: calm air,
    the rule before the wind reserve) for ``vehicle`` (the airframe flown; None: make_tasks'
    default); the
    disturbance and the sensor noise of (wind level, seed) are drawn from
    ``torch.Generator().manual_seed(seed)``, so they do not depend on the kind, the speed or on
    which other cells are in the grid."""
    rows = [(c, s) for c in cells for s in seeds]
    kw = {} if vehicle is None else {"vehicle": vehicle}
    tasks = make_tasks([c[2] for c, _ in rows], [c[0] for c, _ in rows], [WindProfile()] * len(rows),
                       n_steps, dt, SensorNoise(0.0, 0.0, 0.0), seed=0, dtype=dtype, flyable=reach, **kw)
    draws = {}
    for level in dict.fromkeys(c[1] for c in cells):
        for s in seeds:
            g = torch.Generator().manual_seed(int(s))
            d = sample_disturbance(WIND_LEVELS[level], n_steps, dt, generator=g, batch=1)
            n = noise.sample(1, n_steps, g, torch.float64, None)
            draws[level, s] = (d, n)
    dist = torch.cat([draws[c[1], s][0] for c, s in rows]).to(dtype)
    sensor = torch.cat([draws[c[1], s][1] for c, s in rows]).to(dtype)
    return replace(tasks, dist=dist, noise=sensor, wind=tuple(WIND_LEVELS[c[1]] for c, _ in rows))


def flight_rmse(pos: torch.Tensor, pos_ref: torch.Tensor) -> torch.Tensor:
    """Position RMSE (B,) m over the ticks of (B, N, 3) positions."""
    return (pos - pos_ref).pow(2).sum(-1).mean(-1).sqrt()


def _check_artefacts(artefacts: Dict[str, Artefact]) -> float:
    """Validate each artefact (labelled by its method) and return the common control period."""
    for m, a in artefacts.items():
        a.validate(m)
    dts = {m: a.dt for m, a in artefacts.items()}
    dt = next(iter(dts.values()))
    for m, d in dts.items():
        if not math.isclose(d, dt, rel_tol=0, abs_tol=1e-12):
            raise ValueError(f"{m}.dt ({d} s) differs from the other artefact's control period ({dt} s); "
                             "both must be flown at the same rate")
    return dt


def check_grid(artefacts: Dict[str, Artefact], spec: GridSpec, vehicle: Optional[VehicleParams] = None) -> float:
    """Everything :func:`run_grid` checks before it flies (``ValueError`` naming the field): the
    artefacts (labelled by their method) and their common control period, the grid's batch size
    against memory (:func:`check_size`) and its speeds against what ``vehicle`` can fly
    (:func:`check_reach`). Returns the control period, s."""
    dt = _check_artefacts(artefacts)
    check_size(spec, dt)
    check_reach(spec, dt, vehicle)
    return dt


def run_grid(backend, artefacts: Dict[str, Artefact], spec: GridSpec, noise: SensorNoise = SensorNoise(),
             labels: Optional[Dict[str, str]] = None, progress: bool = True,
             vehicle: Optional[VehicleParams] = None) -> GridResult:
    """Fly every cell × seed with each artefact (``{"baseline": a, "policy": b}``); the
    references are built for ``vehicle`` (the airframe the backend flies; None: make_tasks' default).

    Everything is checked first (:func:`check_grid`, errors name the method or the grid field).
    A flight that diverges is the backend's ``crash`` (``OnlineController`` turns a diverged
    estimate into a non-finite command, never an exception), and the grid flies on.
    A Ctrl-C, a ``FlightLog.halt`` or a :class:`BackendError` after the first flight stop the
    grid: the result holds what was flown and ``halted`` says why (module docstring); a
    ``BackendError`` before any flight is raised."""
    from tqdm import tqdm

    dt = check_grid(artefacts, spec, vehicle)
    n_steps = max(1, int(round(spec.duration / dt)))
    cells, S = spec.cells, len(spec.seeds)
    trace_cell = (max(spec.speeds), max(spec.wind_levels))
    flights, traces = [], {}
    halted = None
    rows_of = lambda chunk: [(c, s) for c in chunk for s in spec.seeds]  # noqa: E731

    def unflown(chunk, method, status):
        for cell, seed in rows_of(chunk):
            flights.append(Flight(speed=cell[0], wind_level=cell[1], kind=cell[2], seed=seed, method=method,
                                  crashed=False, crash_step=0, rmse=None, status=status))

    bar = tqdm(total=len(cells), desc=f"grid ({backend.name})", unit="cell", disable=not progress)
    for c0 in range(0, len(cells), spec.cells_per_batch):
        chunk = cells[c0:c0 + spec.cells_per_batch]
        if halted is not None:
            for method in artefacts:
                unflown(chunk, method, "aborted:not_flown")
            continue
        tasks = cell_tasks(chunk, spec.seeds, n_steps, dt, noise, vehicle=vehicle)
        n0 = len(flights)
        for method, art in artefacts.items():
            if halted is not None:
                unflown(chunk, method, "aborted:not_flown")
                continue
            try:
                fl = backend.fly(art, tasks)
            except KeyboardInterrupt as e:  # Ctrl-C: keep what the backend flew (if it says) and stop
                fl = getattr(e, "flight_log", None)
                halted = "interrupted by the operator (Ctrl-C)"
                log.error("grid: %s during %s's flight of cells %d-%d", halted, method, c0 + 1, c0 + len(chunk))
                if fl is None:
                    unflown(chunk, method, "aborted:operator")
                    continue
            except BackendError as e:
                if not flights:
                    raise
                halted = str(e)
                log.error("grid: %s; stopping with the flights flown so far", halted)
                unflown(chunk, method, "aborted:not_flown")
                continue
            _record(fl, chunk, spec.seeds, method, flights, traces, trace_cell)
            if fl.halt and halted is None:
                halted = fl.halt
                log.error("grid: %s; stopping with the flights flown so far", halted)
        new = flights[n0:]
        log.info("cells %d-%d of %d flown (%d flights: %d ok, %d crashed, %d aborted)", c0 + 1, c0 + len(chunk),
                 len(cells), len(new), sum(f.ok for f in new), sum(f.crashed for f in new),
                 sum(f.aborted for f in new))
        bar.update(len(chunk))
    bar.close()
    return GridResult(spec=spec, flights=flights, labels=dict(labels or {m: m for m in artefacts}),
                      backend=backend.name, traces=traces, trace_cell=trace_cell, halted=halted)


def _record(fl, chunk, seeds, method, flights, traces, trace_cell):
    """Append the flights of one ``Backend.fly`` call (rows cell-major, as ``cell_tasks``)."""
    status = fl.statuses()
    rmse = flight_rmse(fl.pos, fl.pos_ref).tolist()
    rmse_est = None if fl.pos_est is None else flight_rmse(fl.pos_est, fl.pos_ref).tolist()
    for i, (cell, seed) in enumerate((c, s) for c in chunk for s in seeds):
        st = status[i]
        ok = st == "ok"
        flights.append(Flight(speed=cell[0], wind_level=cell[1], kind=cell[2], seed=seed, method=method,
                              crashed=st == "crash", crash_step=int(fl.crash_step[i]),
                              rmse=rmse[i] if ok and math.isfinite(rmse[i]) else None,
                              rmse_est=rmse_est[i] if ok and rmse_est is not None and math.isfinite(rmse_est[i])
                              else None, status=st))
        if ok and not math.isfinite(rmse[i]):  # a backend that says ok must have logged the whole flight
            flights[-1].status, flights[-1].crashed = "crash", True
        if cell[:2] == trace_cell and seed == seeds[0]:
            traces[cell[2], method] = {"t": fl.t.cpu(), "err": (fl.pos[i] - fl.pos_ref[i]).cpu(),
                                       "crash_step": int(fl.crash_step[i]), "crashed": st == "crash", "status": st,
                                       "gains": None if fl.gains is None else fl.gains[i].detach().cpu()}


@dataclass
class CellStats:
    """Aggregate of one (cell, method): RMSE mean and sample std (m) over its ``ok`` flights;
    how many crashed and how many were aborted."""

    speed: float
    wind_level: int
    kind: str
    method: str
    n_flights: int
    n_crashed: int
    mean: Optional[float]
    std: Optional[float]
    n_aborted: int = 0


def aggregate(flights: Sequence[Flight]) -> Dict[tuple, CellStats]:
    """``{(speed, wind_level, kind, method): CellStats}``; crashed and aborted flights are
    counted, not averaged."""
    groups: Dict[tuple, List[Flight]] = {}
    for f in flights:
        groups.setdefault((f.speed, f.wind_level, f.kind, f.method), []).append(f)
    out = {}
    for key, fs in groups.items():
        ok = [f.rmse for f in fs if f.ok]
        mean = sum(ok) / len(ok) if ok else None
        std = None if not ok else (math.sqrt(sum((r - mean) ** 2 for r in ok) / (len(ok) - 1)) if len(ok) > 1 else 0.0)
        out[key] = CellStats(*key, n_flights=len(fs), n_crashed=sum(f.crashed for f in fs), mean=mean, std=std,
                             n_aborted=sum(f.aborted for f in fs))
    return out


HEADLINE_SPEEDS = (2.0, 3.0, 4.0)


def rel_change(flights: Sequence[Flight], speed: float) -> tuple:
    """``(mean policy RMSE / mean baseline RMSE − 1, number of pairs)`` at ``speed`` m/s over
    the flights (same cell and seed) that both methods flew ``ok``: paired, so a method is
    neither rewarded for crashing on the hard ones nor for an aborted flight (nan, 0 if none)."""
    by = {(f.speed, f.wind_level, f.kind, f.seed, f.method): f for f in flights if f.speed == speed}
    pairs = [(by[k[:4] + ("baseline",)].rmse, f.rmse) for k, f in by.items()
             if k[4] == "policy" and k[:4] + ("baseline",) in by and f.ok and by[k[:4] + ("baseline",)].ok]
    if not pairs:
        return float("nan"), 0
    b = sum(p[0] for p in pairs) / len(pairs)
    p = sum(p[1] for p in pairs) / len(pairs)
    return p / b - 1.0, len(pairs)


def headline(flights: Sequence[Flight], methods: Sequence[str] = METHODS, speed: float = 4.0) -> dict:
    """The numbers of the final line.

    mean_rmse_<m>: mean RMSE over method m's ok flights (nan if none);
    crashes_<m> / aborted_<m>: its number of crashed / aborted flights;
    rmse_<s>ms_rel_change for s = 2, 3, 4 m/s: :func:`rel_change` (policy / baseline − 1 of the
    paired mean RMSE at that speed), with rmse_<s>ms_pairs. ``speed`` (default 4) is kept for
    callers that ask for another speed: it adds rmse_<speed>ms_rel_change too.
    """
    out = {}
    for m in methods:
        ok = [f.rmse for f in flights if f.method == m and f.ok]
        out[f"mean_rmse_{m}"] = sum(ok) / len(ok) if ok else float("nan")
        out[f"crashes_{m}"] = sum(1 for f in flights if f.method == m and f.crashed)
        out[f"aborted_{m}"] = sum(1 for f in flights if f.method == m and f.aborted)
    for s in dict.fromkeys(HEADLINE_SPEEDS + (float(speed),)):
        out[f"rmse_{s:g}ms_rel_change"], out[f"rmse_{s:g}ms_pairs"] = rel_change(flights, s)
    return out

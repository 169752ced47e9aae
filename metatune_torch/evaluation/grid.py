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

import logging
import math
from dataclasses import dataclass, field, replace
from typing import Dict, List, Optional, Sequence

import torch

from ..artefact import Artefact
from .backend import BackendError, is_aborted
from ..disturbances import WindProfile, sample_disturbance
from ..tasks import KINDS, SensorNoise, TaskBatch, make_tasks

log = logging.getLogger(__name__)

WIND_LEVELS: Dict[int, WindProfile] = {
    0: WindProfile(),
    1: WindProfile(force=1.0, torque=0.02, gust_count=2, gust_force=1.0, gust_torque=0.02,
                   gust_duration=(0.5, 2.0), noise_force=0.2, noise_torque=0.004, noise_tau=0.5),
    2: WindProfile(force=2.0, torque=0.04, gust_count=2, gust_force=2.0, gust_torque=0.04,
                   gust_duration=(0.5, 2.0), noise_force=0.4, noise_torque=0.008, noise_tau=0.5),
}
WIND_LABELS = {0: "0 (calm)", 1: "1 (1 N, 0.02 N·m)", 2: "2 (2 N, 0.04 N·m)"}
GRID_KINDS = ("circle_2d", "circle_3d", "figure8")
METHODS = ("baseline", "policy")


@dataclass(frozen=True)
class GridSpec:
    """What to fly. speeds m/s (> 0); wind_levels keys of ``WIND_LEVELS``; kinds trajectory
    kinds (``tasks.KINDS``); seeds (ints, or a count n meaning 0..n−1); duration s per flight."""

    speeds: tuple = (2.0, 3.0, 4.0)
    wind_levels: tuple = (0, 1, 2)
    kinds: tuple = GRID_KINDS
    seeds: tuple = (0, 1, 2)
    duration: float = 10.0
    cells_per_batch: int = 9

    def __post_init__(self):
        set_ = lambda n, v: object.__setattr__(self, n, v)  # noqa: E731
        set_("speeds", tuple(_seq("grid.speeds", self.speeds)))
        for s in self.speeds:
            if isinstance(s, bool) or not isinstance(s, (int, float)) or not math.isfinite(s) or s <= 0:
                raise ValueError(f"grid.speeds: each speed must be a finite number > 0 m/s, got {s!r}")
        set_("speeds", tuple(float(s) for s in self.speeds))
        set_("wind_levels", tuple(_seq("grid.wind_levels", self.wind_levels)))
        for w in self.wind_levels:
            if isinstance(w, bool) or w not in WIND_LEVELS:
                raise ValueError(f"grid.wind_levels: each level must be one of {sorted(WIND_LEVELS)}, got {w!r}")
        set_("wind_levels", tuple(int(w) for w in self.wind_levels))
        set_("kinds", tuple(_seq("grid.kinds", self.kinds)))
        for k in self.kinds:
            if k not in KINDS:
                raise ValueError(f"grid.kinds: each kind must be one of {list(KINDS)}, got {k!r}")
        seeds = self.seeds
        if isinstance(seeds, int) and not isinstance(seeds, bool):
            if seeds < 1:
                raise ValueError(f"grid.seeds: a count of seeds must be >= 1, got {seeds}")
            seeds = tuple(range(seeds))
        seeds = tuple(_seq("grid.seeds", seeds))
        for s in seeds:
            if isinstance(s, bool) or not isinstance(s, int) or s < 0:
                raise ValueError(f"grid.seeds: each seed must be an int >= 0, got {s!r}")
        if len(set(seeds)) != len(seeds):
            raise ValueError(f"grid.seeds must not repeat a seed, got {list(seeds)}")
        set_("seeds", seeds)
        d = self.duration
        if isinstance(d, bool) or not isinstance(d, (int, float)) or not math.isfinite(d) or d <= 0:
            raise ValueError(f"grid.duration must be a finite number > 0 s, got {d!r}")
        c = self.cells_per_batch
        if isinstance(c, bool) or not isinstance(c, int) or c < 1:
            raise ValueError(f"grid.cells_per_batch must be an int >= 1, got {c!r}")

    @property
    def cells(self) -> List[tuple]:
        """``(speed, wind_level, kind)`` in table order (speed, then wind, then kind)."""
        return [(s, w, k) for s in self.speeds for w in self.wind_levels for k in self.kinds]


def _seq(field_name, v):
    if isinstance(v, (str, bytes)) or not hasattr(v, "__iter__"):
        raise ValueError(f"{field_name} must be a list, got {v!r}")
    v = list(v)
    if not v:
        raise ValueError(f"{field_name} must not be empty")
    return v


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
               noise: SensorNoise = SensorNoise(), dtype=torch.float64) -> TaskBatch:
    """Tasks for ``cells × seeds`` (row ``i·S + j`` = cell i, seed j). The references come
    from ``make_tasks``; the disturbance and the sensor noise of (wind level, seed) are
    drawn from ``torch.Generator().manual_seed(seed)``, so they do not depend on the kind,
    the speed or on which other cells are in the grid."""
    rows = [(c, s) for c in cells for s in seeds]
    tasks = make_tasks([c[2] for c, _ in rows], [c[0] for c, _ in rows], [WindProfile()] * len(rows),
                       n_steps, dt, SensorNoise(0.0, 0.0, 0.0), seed=0, dtype=dtype)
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


def run_grid(backend, artefacts: Dict[str, Artefact], spec: GridSpec, noise: SensorNoise = SensorNoise(),
             labels: Optional[Dict[str, str]] = None, progress: bool = True) -> GridResult:
    """Fly every cell × seed with each artefact (``{"baseline": a, "policy": b}``).

    Every artefact is validated first (``Artefact.validate``, errors name the method).
    A Ctrl-C, a ``FlightLog.halt`` or a :class:`BackendError` after the first flight stop the
    grid: the result holds what was flown and ``halted`` says why (module docstring); a
    ``BackendError`` before any flight is raised."""
    from tqdm import tqdm

    dt = _check_artefacts(artefacts)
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
        tasks = cell_tasks(chunk, spec.seeds, n_steps, dt, noise)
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

"""Issue 24 ("Trust II"), items 6-11: evaluate.py driven from a shell as a user does.

6  a grid value out of range (a speed no vehicle flies, a bad kind / wind level / seed, a
   grid too large for memory) is one line naming grid.<field> and the accepted range, exit 2,
   before anything flies;
7  a flight whose controller diverges to inf (it raised "math domain error" in the one-vehicle
   float path of the numpy engine this package had; the generated C++ step gets NaN there) is
   a ``crash`` row and the rest of the grid flies, in both engines;
8  every artefact field is validated at load (loop.limits out of range / unknown / a list,
   dt = 1e9, a mode that is not train.py's or does not fit the file);
9  a policy's declared sizes are checked against its tensors before any module is built;
10 a run where some method flew no flight ok exits 1 with one line, the report written;
11 a multirun runs every job whatever an earlier one ended with, then one summary line.

The CLI tests run ``evaluate.py`` in a subprocess on the smallest grid (one kind, one speed,
calm, one seed, a fraction of a second of flight); several cases share one process through a
Hydra multirun, which is item 11's behaviour anyway. Bad artefacts are real ones (written by
``Artefact.save`` with the training loop's own ``loop_settings``) with fields rewritten as
plain data.
"""
from __future__ import annotations

import copy
import csv
import json
import os
import re
import subprocess
import sys
import textwrap

import pytest
import torch

from conftest import load_script
from metatune_torch import artefact as A
from metatune_torch.artefact import Artefact, load_artefact
from metatune_torch.closed_loop import ClosedLoop, loop_settings
from metatune_torch.evaluation import grid as G
from metatune_torch.evaluation.grid import GridSpec
from metatune_torch.evaluation.sim_backend import SimBackend
from metatune_torch.gains import DEFAULT_GAINS
from metatune_torch.online import OnlineController
from metatune_torch.policy import GainPolicy
from metatune_torch import layout as L
from metatune_torch.vehicles import SIH_QUADX

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SMALL = ["grid.kinds=[circle_2d]", "grid.speeds=[2]", "grid.wind_levels=[0]", "grid.seeds=1", "grid.duration=0.2",
         "plots=false", "progress=false"]
ERROR = re.compile(r"^\[[^]]+\]\[[^]]+\]\[ERROR\] - (.*)$")
REPORT = ("table2.md", "table2.csv", "flights.csv", "summary.json")


def _evaluate(args, env=None, wrap_rss=False):
    """``evaluate.py args`` in a subprocess from the repo root; with ``wrap_rss`` a parent
    python runs it and appends its peak RSS (``maxrss_kb <n>``) to stderr."""
    cmd = [sys.executable, os.path.join(ROOT, "evaluate.py"), *args]
    if wrap_rss:
        cmd = [sys.executable, "-c", "import resource, subprocess, sys; r = subprocess.run(sys.argv[1:]); "
               "print('maxrss_kb', resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss, file=sys.stderr); "
               "sys.exit(r.returncode)", *cmd]
    return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600,
                          env=None if env is None else {**os.environ, **env})


def _errors(r):
    """The messages of the ERROR log lines (each one line), in order."""
    return [m.group(1) for m in map(ERROR.match, r.stderr.splitlines()) if m]


def _rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def _rewrite(src, dst, fn):
    """Load the artefact ``src`` as the plain data it is, apply ``fn`` to the dict, save as ``dst``."""
    d = torch.load(str(src), weights_only=True)
    d = copy.deepcopy(d)
    fn(d)
    torch.save(d, str(dst))
    return str(dst)


@pytest.fixture(scope="session")
def arts(tmp_path_factory):
    """Real artefacts (saved by Artefact.save with the training loop's loop_settings) and
    rewritten ones. ``diverging``: the fixed gains with the model of a 1e-4 kg·m² airframe and
    an ESO that predicts with the raw command (``eso_saturation: false``, as artefacts from
    before that setting fly): on the SIH quad-X its body-rate estimate blows up within ~60
    ticks (to 1e200 rad/s: squaring h·Ω then overflows, whose sin is NaN in the C++ step, where
    the numpy engine's float path raised "math domain error")."""
    d = tmp_path_factory.mktemp("artefacts")
    loop = loop_settings(ClosedLoop.default())
    fixed, pol = d / "fixed.pt", d / "policy.pt"
    Artefact(mode="adj_fixed", vehicle=SIH_QUADX, dt=0.005, gains=torch.tensor(DEFAULT_GAINS), loop=loop).save(
        str(fixed))
    Artefact(mode="metatune", vehicle=SIH_QUADX, dt=0.005, policy=GainPolicy(hidden=8),
             loop={**loop, "rate_limit": 0.05}).save(str(pol))
    out = {"dir": d, "fixed": str(fixed), "policy": str(pol)}

    def sizes(n_in, hidden):
        def fn(x):
            x["policy"]["in_features"], x["policy"]["hidden"] = n_in, hidden
        return fn

    cases = {
        "lim_range": (pol, lambda x: x["loop"]["limits"].__setitem__("tilt_max_deg", 120.0)),
        "lim_unknown": (pol, lambda x: x["loop"]["limits"].__setitem__("tilt_max", 45.0)),
        "lim_list": (pol, lambda x: x["loop"].__setitem__("limits", [55.0, 0.1, 0.9])),
        "dt_huge": (fixed, lambda x: x.__setitem__("dt", 1e9)),
        "mode_unknown": (fixed, lambda x: x.__setitem__("mode", "tuned_by_hand")),
        "mode_mismatch": (pol, lambda x: x.__setitem__("mode", "adj_fixed")),
        "sizes_20000": (pol, sizes(20000, 20000)),
        "sizes_1e6": (pol, sizes(1_000_000, 1_000_000)),
        "hidden_20000": (pol, sizes(62, 20000)),
        "diverging": (fixed, lambda x: (x["vehicle"].__setitem__("inertia", [1e-4, 1e-4, 1e-4]),
                                        x["loop"].__setitem__("eso_saturation", False))),
    }
    for name, (src, fn) in cases.items():
        out[name] = _rewrite(src, d / f"{name}.pt", fn)
    return out


# -- item 6 ------------------------------------------------------------------------------------

def test_cli_speed_no_vehicle_flies_is_refused_and_multirun_flies_the_next_job(tmp_path):
    """Items 6 and 11: ``-m grid.speeds=[100],[2]``: job 0 is refused before flying (one line,
    the field and the range), job 1 still flies and writes its report; then the summary line."""
    r = _evaluate(["-m", "grid.speeds=[100],[2]", *SMALL[:1], *SMALL[2:], f"hydra.sweep.dir={tmp_path}"])
    assert "Traceback" not in r.stderr, r.stderr[-3000:]
    speed_line = ("grid.speeds: each speed must lie in (0, 50] m/s (mean speed of the reference; no multirotor "
                  "modelled here flies faster), got 100")
    errors = _errors(r)
    assert errors[0] == speed_line, errors
    assert len(errors) == 2 and errors[1] == (
        "multirun: 2 job(s) run, 1 failed: #0 exit 2 (grid.speeds=[100] grid.kinds=[circle_2d] grid.wind_levels=[0] "
        "grid.seeds=1 grid.duration=0.2 plots=False progress=False): " + speed_line), errors
    assert r.returncode == 2
    assert not any((tmp_path / "0" / f).exists() for f in REPORT)          # refused: nothing flown
    assert all((tmp_path / "1" / f).is_file() for f in REPORT)             # the next job flew
    assert [row["status"] for row in _rows(tmp_path / "1" / "flights.csv")] == ["ok", "ok"]
    assert len([line for line in r.stdout.splitlines() if line.startswith("eval: ")]) == 1
    jobs = json.loads((tmp_path / "multirun_summary.json").read_text())["jobs"]
    assert [(j["num"], j["exit"], j["why"]) for j in jobs] == [(0, 2, speed_line), (1, 0, "")]
    assert jobs[1]["dir"] == str(tmp_path / "1")


@pytest.mark.parametrize("field,value,message", [
    ("speeds", [0.0], "grid.speeds: each speed must lie in (0, 50] m/s (mean speed of the reference; no multirotor "
                      "modelled here flies faster), got 0.0"),
    ("speeds", [float("nan")], "grid.speeds: each speed must lie in (0, 50] m/s (mean speed of the reference; no "
                               "multirotor modelled here flies faster), got nan"),
    ("speeds", [2.0, 2.0], "grid.speeds must not repeat a value, got 2.0 twice in [2.0, 2.0]"),
    ("speeds", "fast", "grid.speeds must be a list of speeds in (0, 50] m/s, got 'fast'"),
    ("wind_levels", [3], "grid.wind_levels: each level must be one of [0, 1, 2], got 3"),
    ("wind_levels", [1.5], "grid.wind_levels: each level must be one of [0, 1, 2], got 1.5"),
    ("kinds", ["square"], "grid.kinds: each kind must be one of ['circle_2d', 'circle_3d', 'figure8', "
                          "'double_eight', 'min_snap'], got 'square'"),
    ("kinds", ["figure8", "figure8"], "grid.kinds must not repeat a value, got 'figure8' twice in "
                                      "['figure8', 'figure8']"),
    ("seeds", 0, f"grid.seeds must be a count n in [1, 1000] (seeds 0..n-1) or a list of distinct seeds in "
                 f"[0, {2 ** 63 - 1}], got 0"),
    ("seeds", 10 ** 9, f"grid.seeds must be a count n in [1, 1000] (seeds 0..n-1) or a list of distinct seeds in "
                       f"[0, {2 ** 63 - 1}], got 1000000000"),
    ("seeds", [-1], f"grid.seeds: each seed must be an integer in [0, {2 ** 63 - 1}], got -1"),
    ("seeds", [2 ** 64], f"grid.seeds: each seed must be an integer in [0, {2 ** 63 - 1}], got {2 ** 64}"),
    ("seeds", [1.5], f"grid.seeds: each seed must be an integer in [0, {2 ** 63 - 1}], got 1.5"),
    ("seeds", "3", f"grid.seeds must be a count n in [1, 1000] (seeds 0..n-1) or a list of distinct seeds in "
                   f"[0, {2 ** 63 - 1}], got '3'"),
    ("duration", 601.0, "grid.duration must lie in (0, 600] s per flight, got 601.0"),
])
def test_every_grid_field_is_refused_with_its_range(field, value, message):
    with pytest.raises(ValueError) as e:
        GridSpec(**{field: value})
    assert str(e.value) == message


def test_a_grid_too_large_for_memory_is_refused_before_allocating(tmp_path):
    """27 cells × 1000 seeds × 120 000 ticks in one batch: ~9.7 TB (3 KB per flight tick),
    refused by prepare() (exit 2 from the CLI) before any task is built."""
    ev = load_script("evaluate.py")
    from hydra import compose, initialize_config_dir
    with initialize_config_dir(config_dir=os.path.join(ROOT, "conf"), version_base="1.3"):
        cfg = compose(config_name="evaluate", overrides=["grid.seeds=1000", "grid.duration=600",
                                                         "grid.cells_per_batch=27"])
    with pytest.raises(ValueError) as e:
        ev.prepare(cfg, str(tmp_path))
    msg = str(e.value)
    assert msg.startswith("grid: one batch of 27000 flights x 120000 ticks (600 s at dt 0.005 s) needs about "
                          "9.27e+03 GiB, more than the ") and msg.endswith(
        "lower grid.cells_per_batch (now 27), grid.seeds or grid.duration"), msg
    assert G.batch_bytes(GridSpec(seeds=1000, duration=600.0, cells_per_batch=27), 0.005) == (
        27000, 120000, 27000 * 120000 * G.BYTES_PER_FLIGHT_TICK)


def test_a_speed_the_vehicle_cannot_fly_names_the_range_it_can(monkeypatch):
    """check_reach asks make_tasks (through cell_tasks) whether a kind's reference can be built
    at the grid's fastest speed, and bisects the fastest one that can for the message. A stand-in
    for make_tasks' refusal (beyond 7 m/s) keeps this independent of any vehicle's numbers."""
    real = G.cell_tasks
    calls = []

    def cell_tasks(cells, seeds, n_steps, dt, noise=None, dtype=torch.float64, vehicle=None):
        calls.append(cells[0][0])
        if cells[0][0] > 7.0:
            raise ValueError(f"reach.speed {cells[0][0]:g} m/s: beyond the vehicle's drag")
        return real(cells, seeds, n_steps, dt, noise, dtype, vehicle)

    monkeypatch.setattr(G, "cell_tasks", cell_tasks)
    G._unbuildable.cache_clear()
    try:
        with pytest.raises(ValueError) as e:
            G.check_reach(GridSpec(speeds=(2.0, 9.0), kinds=("circle_2d",)), 0.005, SIH_QUADX)
        assert re.fullmatch(r"grid\.speeds: each speed must lie in \(0, (6\.95|7\.00)\] m/s for a circle_2d on "
                            r"vehicle sih_quadx, got 9 \(reach\.speed 9 m/s: beyond the vehicle's drag\)",
                            str(e.value)), str(e.value)
        assert calls[0] == 9.0 and 2.0 not in calls       # the fastest speed is asked first, and only it
        n = len(calls)
        G.check_reach(GridSpec(speeds=(2.0, 7.0), kinds=("circle_2d",)), 0.005, SIH_QUADX)
        G.check_reach(GridSpec(speeds=(2.0, 7.0), kinds=("circle_2d",)), 0.005, SIH_QUADX)
        assert len(calls) == n + 1                          # asked once, then cached
    finally:
        G._unbuildable.cache_clear()


# -- items 7 and 10 ----------------------------------------------------------------------------

def test_cli_diverging_flight_is_a_crash_row_in_both_engines_and_the_grid_flies_on(arts, tmp_path):
    """Items 7, 10, 11: the diverging artefact as the policy, two cells flown one after the
    other, once on the float64 cpp engine (one vehicle: where the numpy engine's float path
    raised "math domain error") and once on the torch engine (float32). Every policy flight is a crash row,
    the baseline's are ok, the second cell flies after the first crashed; no flight of the
    policy flew ok, so each job exits 1 saying so, and so does the multirun."""
    r = _evaluate(["-m", f"policy={arts['diverging']}", "backend.dtype=float64,float32",
                   "grid.kinds=[circle_2d,circle_3d]", "grid.cells_per_batch=1", "grid.duration=0.5",
                   *[a for a in SMALL if not a.startswith(("grid.kinds", "grid.duration"))],
                   f"hydra.sweep.dir={tmp_path}"])
    assert "Traceback" not in r.stderr and "math domain error" not in r.stderr, r.stderr[-3000:]
    assert "RuntimeWarning" not in r.stderr
    no_ok = ("no flight of policy flew ok (2 of 2 crash): nothing to compare; the report covers every flight "
             "(status column of flights.csv)")
    errors = _errors(r)
    assert errors[:2] == [no_ok, no_ok], errors
    assert errors[2].startswith("multirun: 2 job(s) run, 2 failed: #0 exit 1 (") and len(errors) == 3, errors
    assert r.returncode == 1
    for job in ("0", "1"):
        rows = _rows(tmp_path / job / "flights.csv")
        assert [(row["kind"], row["method"], row["status"]) for row in rows] == [
            ("circle_2d", "baseline", "ok"), ("circle_2d", "policy", "crash"),
            ("circle_3d", "baseline", "ok"), ("circle_3d", "policy", "crash")], (job, rows)
        assert all(row["rmse_m"] == "" for row in rows if row["method"] == "policy")
        assert all(0 < float(row["rmse_m"]) < 0.2 for row in rows if row["method"] == "baseline")
        table = (tmp_path / job / "table2.md").read_text()
        row = next(line for line in table.splitlines() if line.startswith("| 2 m/s"))
        assert row.count("| crash |") == 2 and row.count(" ± ") == 2, row
        summary = json.loads((tmp_path / job / "summary.json").read_text())
        assert summary["status_counts"]["policy"] == {"crash": 2}
    finals = [line for line in r.stdout.splitlines() if line.startswith("eval: ")]
    assert len(finals) == 2 and all("crashes_baseline=0 crashes_policy=2" in f for f in finals)


ABORTING = textwrap.dedent('''
    """A backend whose every flight is aborted by something that is not the controller."""
    import torch
    from metatune_torch.evaluation.backend import FlightLog


    class AbortingBackend:
        name = "aborting"

        def __init__(self, **settings):
            self.settings = settings

        def fly(self, artefact, tasks):
            B, N = tasks.batch, tasks.n_steps
            ref = tasks.ref[..., 0:3]
            return FlightLog(t=torch.arange(N) * tasks.dt, pos=torch.full_like(ref, float("nan")), pos_ref=ref,
                             att=torch.zeros(B, N, 9), crashed=torch.zeros(B, dtype=torch.bool),
                             crash_step=torch.full((B,), N), status=["aborted:link"] * B)
''')


def test_cli_every_flight_aborted_exits_1_with_one_line_and_the_report(tmp_path):
    """Item 10, single run: a backend (chosen by its _target_, as any user backend) that
    aborts every flight: the report is written, one line says why, exit 1 (it was 0)."""
    (tmp_path / "aborting_backend.py").write_text(ABORTING)
    run = tmp_path / "run"
    r = _evaluate(["backend._target_=aborting_backend.AbortingBackend", *SMALL, f"hydra.run.dir={run}"],
                  env={"PYTHONPATH": os.pathsep.join(filter(None, (str(tmp_path), os.environ.get("PYTHONPATH"))))})
    assert "Traceback" not in r.stderr, r.stderr[-3000:]
    assert _errors(r) == ["no flight of baseline flew ok (1 of 1 aborted:link); no flight of policy flew ok (1 of 1 "
                          "aborted:link): nothing to compare; the report covers every flight (status column of "
                          "flights.csv)"]
    assert r.returncode == 1
    assert all((run / f).is_file() for f in REPORT)
    assert [row["status"] for row in _rows(run / "flights.csv")] == ["aborted:link", "aborted:link"]
    assert r.stdout.startswith("eval: backend=aborting mean_rmse_baseline=nan mean_rmse_policy=nan crashes_baseline=0 "
                               "crashes_policy=0 ")


@pytest.mark.parametrize("dtype,batch", [(torch.float64, 1), (torch.float64, 2), (torch.float32, 1),
                                         (torch.float32, 2)], ids=["cpp-B1", "cpp-B2", "torch-B1", "torch-B2"])
def test_divergence_is_a_crash_in_every_engine(arts, dtype, batch):
    """Every engine of OnlineController (float64: the generated C++ step, one vehicle and a
    loop over two; float32: torch) flies the diverging artefact to a crash without raising."""
    from metatune_torch.evaluation.grid import cell_tasks
    art = load_artefact(arts["diverging"])
    tasks = cell_tasks([(2.0, 0, "circle_2d")], list(range(batch)), 100, 0.005)
    fl = SimBackend(dtype=dtype).fly(art, tasks)
    assert fl.statuses() == ["crash"] * batch and bool((fl.crash_step < 100).all())
    assert bool(torch.isfinite(fl.pos).all())           # the plant froze the crashed vehicles, finite


@pytest.mark.parametrize("engine,batch", [("cpp", 1), ("cpp", 2), ("torch", 2)])
def test_an_estimate_at_1e170_rad_s_marks_only_that_vehicle_diverged(engine, batch):
    """White-box: an ESO whose body-rate estimate has reached 1e170 rad/s. (h·Ω)² overflows
    (the numpy engine's float path then raised "math domain error" on math.sin(inf)). That
    vehicle's command is NaN (and stays so), ``diverged`` says which, the other flies on."""
    art = Artefact(mode="adj_fixed", vehicle=SIH_QUADX, dt=0.005, gains=torch.tensor(DEFAULT_GAINS))
    ctrl = OnlineController(art, batch, n_steps=10, engine=engine)
    r = torch.zeros(batch, L.R_RREF.stop, dtype=torch.float64)      # hover at the origin
    r[:, L.R_RREF] = torch.eye(3, dtype=torch.float64).reshape(9)
    y = torch.zeros(batch, 15, dtype=torch.float64)
    y[:, L.Y_R] = torch.eye(3, dtype=torch.float64).reshape(9)
    ctrl.step(y, r)
    assert bool(torch.isfinite(ctrl.u).all()) and not bool(ctrl.diverged.any())
    xh = ctrl.xh.clone()
    xh[0, L.XH_W] = 1e170
    ctrl.xh = xh
    for _ in range(3):
        u = ctrl.step(y, r)
        assert bool(torch.isnan(u[0]).all())
        assert ctrl.diverged.tolist() == [True] + [False] * (batch - 1)
        if batch > 1:
            assert bool(torch.isfinite(u[1]).all())


# -- items 8 and 9 -----------------------------------------------------------------------------

def test_cli_bad_artefact_fields_one_line_each_no_module_built_and_every_job_runs(arts, tmp_path):
    """Items 8, 9, 11 in one multirun: each rewritten artefact is refused at load with one
    line naming the file and the field and its range; none costs memory (a policy declaring
    in_features = hidden = 20000 used 1.85 GB before being refused; 1e6 was a traceback); the
    multirun runs every job and ends with the summary line, exit 2."""
    names = ["lim_range", "lim_unknown", "lim_list", "dt_huge", "mode_unknown", "mode_mismatch", "sizes_20000",
             "sizes_1e6", "hidden_20000"]
    r = _evaluate(["-m", "policy=" + ",".join(arts[n] for n in names), *SMALL, f"hydra.sweep.dir={tmp_path}"],
                  wrap_rss=True)
    assert "Traceback" not in r.stderr, r.stderr[-3000:]
    lim = "['drag_ff', 'tilt_max_deg', 'thrust_min_frac', 'thrust_max_frac', 'yaw_torque_max']"
    modes = "['metatune', 'adj_fixed', 'dt_base', 'dt_fixed', 'adj_adaptive', 'dt_adaptive_history', 'dt_adaptive_ctg']"
    want = {
        "lim_range": "loop.limits.tilt_max_deg must lie in (0, 90) deg, got 120.0",
        "lim_unknown": f"loop.limits: unknown field(s) ['tilt_max'] (known: {lim})",
        "lim_list": f"loop.limits must be null (no limits) or a dict of ControllerLimits fields {lim}, got list "
                    "[55.0, 0.1, 0.9]",
        "dt_huge": "dt must lie in [0.0001, 0.05] s (a control rate of 20 to 10000 Hz), got 1000000000.0",
        "mode_unknown": f"mode must be one of {modes} (the train.py modes), got 'tuned_by_hand'",
        "mode_mismatch": "mode 'adj_fixed' exports gains, but the file holds a policy",
        "sizes_20000": "policy.in_features must be 62 (policy.N_FEATURES, the features the flown loop computes), "
                       "got 20000",
        "sizes_1e6": "policy.in_features must be 62 (policy.N_FEATURES, the features the flown loop computes), "
                     "got 1000000",
        "hidden_20000": "policy.hidden must be an integer in [1, 4096], got 20000",
    }
    errors = _errors(r)
    assert errors[:-1] == [f"policy: {arts[n]!r}: {want[n]}" for n in names], errors
    assert errors[-1].startswith(f"multirun: {len(names)} job(s) run, {len(names)} failed: #0 exit 2 ("), errors[-1]
    assert all(f"#{i} exit 2 (policy_artefact={arts[n]} " in errors[-1] for i, n in enumerate(names))
    assert r.returncode == 2 and r.stdout == ""
    rss_mb = int(re.search(r"maxrss_kb (\d+)", r.stderr).group(1)) / 1024
    assert rss_mb < 1024, f"evaluate took {rss_mb:.0f} MB refusing the artefacts"   # the 20000 x 20000 layer is 1.6 GB


def test_declared_sizes_are_checked_before_any_module_is_built(arts, monkeypatch):
    built = []
    monkeypatch.setattr(A, "GainPolicy", lambda *a, **k: built.append(a) or GainPolicy(*a, **k))
    for name in ("sizes_20000", "sizes_1e6", "hidden_20000"):
        with pytest.raises(ValueError, match=r"^policy: .* policy\.(in_features|hidden) must be"):
            load_artefact(arts[name], label="policy")
    assert built == []
    bad = _rewrite(arts["policy"], arts["dir"] / "short_layer.pt",
                   lambda x: x["policy"]["state_dict"].__setitem__("net.2.weight", torch.zeros(18, 7)))
    with pytest.raises(ValueError) as e:
        load_artefact(bad, label="policy")
    assert str(e.value).endswith("policy.state_dict['net.2.weight'] must be a float tensor of shape (18, 8) for "
                                 "in_features=62, hidden=8, got float32 (18, 7)")
    assert built == []
    load_artefact(arts["policy"], label="policy")          # the real one is built, once
    assert len(built) == 1


@pytest.mark.parametrize("fn,message", [
    (lambda x: x["loop"].__setitem__("rate_limit", 2.0),
     "loop.rate_limit must be a number in [0, 1] (fraction of a gain's span per policy update; 0 = none), got 2.0"),
    (lambda x: x["loop"].__setitem__("motor_lag", "yes"), "loop.motor_lag must be true or false, got 'yes'"),
    (lambda x: x["loop"].__setitem__("gain_scheduler", "pid"), "loop: unknown field(s) ['gain_scheduler'] (known: "),
    (lambda x: x["loop"]["limits"].__setitem__("thrust_max_frac", 0.05),
     "loop.limits.thrust_max_frac must lie in (thrust_min_frac, 1] = (0.1, 1] (fraction of 4·max_rotor_thrust), "
     "got 0.05"),
    (lambda x: x.__setitem__("dt", 1e-9), "dt must lie in [0.0001, 0.05] s (a control rate of 20 to 10000 Hz), "
                                          "got 1e-09"),
    (lambda x: x.__setitem__("period_steps", 10 ** 9),
     "period_steps must be an integer in [1, 10000] (control steps per gain interval), got 1000000000"),
    (lambda x: x["vehicle"].__setitem__("mass", "heavy"), "vehicle.mass must be a finite number, got 'heavy'"),
    (lambda x: x["vehicle"].__setitem__("inertia", [0.02, 0.02]),
     "vehicle.inertia must be a list of 3 finite numbers, got [0.02, 0.02]"),
    (lambda x: x["eso"].__setitem__("alpha1", None), "eso.alpha1 must be a finite number, got None"),
    (lambda x: x.__setitem__("gains", x["gains"].repeat(3, 1)),
     "mode 'adj_fixed' exports one gain vector (J = 1), got a schedule of J = 3"),
])
def test_every_artefact_field_is_validated_at_load(arts, fn, message):
    p = _rewrite(arts["fixed"], arts["dir"] / "field.pt", fn)
    with pytest.raises(ValueError) as e:
        load_artefact(p, label="baseline")
    assert str(e.value).startswith(f"baseline: {p!r}: ") and message in str(e.value), str(e.value)
    assert "\n" not in str(e.value)


def test_a_policy_whose_bounds_exclude_the_default_gains_loads(tmp_path):
    """Loading rebuilds the policy before its weights go in; it must not need the default gains
    inside the policy's bounds (a PX4-bounded k_Ω,z <= 0.24 excludes their 0.5)."""
    from metatune_torch.gains import GainBounds
    d = GainBounds.default()
    hi = list(d.hi)
    hi[L.G_KW.stop - 1] = 0.24
    bounds = GainBounds(d.lo, tuple(hi))
    mid = tuple(0.5 * (a + b) for a, b in zip(bounds.lo, bounds.hi))
    art = Artefact(mode="metatune", vehicle=SIH_QUADX, dt=0.005,
                   policy=GainPolicy(bounds=bounds, hidden=8, init_gains=mid))
    art.save(str(tmp_path / "px4_policy.pt"))
    back = load_artefact(str(tmp_path / "px4_policy.pt"))
    x = torch.randn(3, back.policy.net[0].in_features, dtype=torch.float64)
    torch.testing.assert_close(back.policy(x), art.policy.double()(x))
    assert back.gain_bounds == bounds and float(back.policy(x)[:, L.G_KW.stop - 1].max()) <= 0.24


def test_a_file_too_large_to_be_an_artefact_is_not_read(arts, monkeypatch):
    monkeypatch.setattr(A, "MAX_FILE_BYTES", 1024)
    size = os.path.getsize(arts["fixed"])
    with pytest.raises(ValueError) as e:
        load_artefact(arts["fixed"], label="baseline")
    assert str(e.value) == (f"baseline: {arts['fixed']!r} is {size} bytes, more than the 1024 a file of this kind "
                            "can be; refused unread")


def test_artefact_modes_are_the_modes_train_py_exports():
    from metatune_torch.training.trainer import MODES
    assert sorted(A.MODES) == sorted(MODES)
    assert set(A.loop_keys()) == set(loop_settings(ClosedLoop.default()))


# -- item 11 -----------------------------------------------------------------------------------

def test_finish_exit_codes_and_summary(tmp_path):
    import logging

    from metatune_torch.multirun import Job, Jobs

    def jobs(*entries, multirun=True, sweep=None):
        j = Jobs(logging.getLogger("test"))
        j.done = [Job(n if multirun else None, f"grid.seeds={n + 1}", f"/out/{n}", code, why, multirun, sweep)
                  for n, (code, why) in enumerate(entries)]
        return j

    assert jobs().finish() == 0 and jobs().finish(interrupted=True) == 130
    assert jobs((1, "x"), multirun=False).finish() == 1                      # a single run: its own code
    assert jobs((0, ""), (0, "")).finish() == 0
    assert jobs((2, "a"), (0, ""), (2, "b")).finish() == 2                    # the failed jobs agree
    assert jobs((2, "a"), (1, "b")).finish() == 1                             # they differ
    assert jobs((0, ""), sweep=str(tmp_path)).finish(interrupted=True) == 130
    assert json.loads((tmp_path / "multirun_summary.json").read_text()) == {
        "interrupted": True, "jobs": [{"num": 0, "overrides": "grid.seeds=1", "dir": "/out/0", "exit": 0, "why": ""}]}

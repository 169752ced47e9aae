"""Flyable references (issue 22.4): every evaluation-grid cell asks at most 0.9 · 4 T_max of
thrust and 55° of tilt of the vehicle flown, with its known linear drag; the size rule of
``trajectories.reach`` grows a curve only where needed, keeps its shape and mean speed, and
rejects bad input naming the field."""
from __future__ import annotations

import math
import os
import subprocess
import sys

import pytest
import torch
from hydra.utils import instantiate
from omegaconf import OmegaConf

from metatune_torch import layout as L
from metatune_torch.disturbances import WindProfile
from metatune_torch.evaluation.grid import GRID_KINDS, GRID_REACH, WIND_LEVELS, GridSpec, cell_tasks
from metatune_torch.reference import flatness_thrust
from metatune_torch.tasks import FLYABLE, TaskDistribution, make_tasks
from metatune_torch.trajectories import sample_trajectory
from metatune_torch.trajectories.reach import (ReachLimits, curve_reach, flyable_size, flyable_sizes, peak_reach,
                                               thrust_tilt)
from metatune_torch.vehicles import SIH_QUADX, X500, VehicleParams

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
F64 = torch.float64
SPEEDS = GridSpec().speeds          # 2, 3, 4 m/s
GRID_STEPS = 2000                   # a 10 s grid flight at 5 ms
SLACK = 1e-7                        # relative: the rule's peak over a period is refined to ~1e-8


@pytest.fixture(autouse=True)
def _one_thread():
    """One thread: these ops are small, and on a loaded 2-core machine a second thread only waits."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _conf_vehicle(name) -> VehicleParams:
    """The vehicle as evaluate.py builds it (conf/vehicle/<name>.yaml through Hydra)."""
    return instantiate(OmegaConf.load(os.path.join(ROOT, "conf", "vehicle", f"{name}.yaml")))


VEHICLES = {"sih_quadx": _conf_vehicle("sih_quadx"), "x500": _conf_vehicle("x500")}


def _cells():
    return [(v, 0, k) for v in SPEEDS for k in GRID_KINDS]


def _grid_tasks(vehicle):
    """The grid's references for the vehicle flown, as the grid builds them (``cell_tasks``)."""
    return cell_tasks(_cells(), [0], GRID_STEPS, 0.005, vehicle=vehicle)


def _assert_within(tasks, vehicle, limits=GRID_REACH):
    thrust, tilt = peak_reach(tasks.ref[..., L.R_A], tasks.ref[..., L.R_V], vehicle, limits.wind_force)
    lim = limits.thrust_limit(vehicle)
    for i in range(tasks.batch):
        where = f"{tasks.kinds[i]} at {float(tasks.speeds[i]):g} m/s, size {float(tasks.sizes[i]):.3f} m"
        assert float(thrust[i]) <= lim * (1 + SLACK), f"{where}: {float(thrust[i]):.3f} N > {lim:.3f} N"
        assert float(tilt[i]) <= limits.tilt_max_deg * (1 + SLACK), f"{where}: {float(tilt[i]):.2f} deg"
    return thrust, tilt


def test_vehicle_configs_are_the_presets():
    assert VEHICLES["sih_quadx"] == SIH_QUADX and VEHICLES["x500"] == X500


def test_the_grid_flies_references_within_the_sih_quadx_reach():
    tasks = cell_tasks(_cells(), [0], GRID_STEPS, 0.005)   # no vehicle given: make_tasks' SIH quad-X
    thrust, tilt = _assert_within(tasks, SIH_QUADX)
    # the rule did something: the 4 m/s figure-8 at its nominal 2 m asks 21.8 N and 63°
    nominal = make_tasks(list(tasks.kinds), tasks.speeds, list(tasks.wind), GRID_STEPS, flyable=None)
    f0, t0 = peak_reach(nominal.ref[..., L.R_A], nominal.ref[..., L.R_V], SIH_QUADX)
    i = [k for k in range(tasks.batch) if tasks.kinds[k] == "figure8" and float(tasks.speeds[k]) == 4.0][0]
    assert float(f0[i]) > 21.0 and float(t0[i]) > 62.0
    assert float(thrust[i]) < 18.0 and float(tasks.sizes[i]) > 4.5
    torch.testing.assert_close(tasks.ref, _grid_tasks(SIH_QUADX).ref, rtol=0, atol=0)


@pytest.mark.parametrize("name", sorted(VEHICLES))
def test_every_grid_cell_is_within_reach_of_the_vehicle(name):
    vehicle = VEHICLES[name]
    tasks = _grid_tasks(vehicle)
    _assert_within(tasks, vehicle)
    assert bool((tasks.sizes >= 2.0).all())
    same = make_tasks(list(tasks.kinds), tasks.speeds, list(tasks.wind), GRID_STEPS, vehicle=vehicle,
                      flyable=GRID_REACH)
    assert torch.equal(same.sizes, tasks.sizes)          # the grid's sizes are make_tasks' rule
    # and the rule is what made it so: some cell at its nominal size is beyond this vehicle's reach
    f, t = curve_reach("figure8", 4.0, 2.0, vehicle)
    assert not bool(FLYABLE.within(f, t, vehicle))


def test_grid_keeps_the_strongest_wind_in_reserve_in_every_azimuth():
    """The grid's reserve is level 2's 2 N constant force plus its 2 N gust, horizontal. Against a
    brute force over 360 azimuths of that force added to every sample's thrust vector, the closed
    form (along F's horizontal part) is the worst case, and every grid reference stays within
    0.9 · 4 T_max and 55° with it. Sized for calm air only, the 4 m/s figure-8 (2.94 m, the size
    that crashed on PX4 SITL in wind) is beyond reach with it."""
    D = GRID_REACH.wind_force
    assert D == max(w.force + w.gust_force for w in WIND_LEVELS.values()) == 4.0
    tasks = cell_tasks(_cells(), [0], GRID_STEPS, 0.005)
    F = -tasks.ref[..., L.R_A] + torch.tensor([0.0, 0.0, SIH_QUADX.gravity], dtype=F64)
    F = SIH_QUADX.mass * F - SIH_QUADX.drag * tasks.ref[..., L.R_V]
    psi = torch.arange(360, dtype=F64) * (math.pi / 180)
    push = D * torch.stack((psi.cos(), psi.sin(), torch.zeros_like(psi)), -1)       # (360, 3) N
    Fw = F[..., None, :] + push                                                      # (B, N, 360, 3)
    brute_thrust = Fw.norm(dim=-1).amax(-1)
    brute_tilt = torch.rad2deg(torch.atan2(Fw[..., :2].norm(dim=-1), Fw[..., 2])).amax(-1)
    thrust, tilt = thrust_tilt(tasks.ref[..., L.R_A], tasks.ref[..., L.R_V], SIH_QUADX, D)
    assert bool((thrust >= brute_thrust - 1e-9).all()) and float((thrust - brute_thrust).max()) < 1e-3
    assert bool((tilt >= brute_tilt - 1e-9).all()) and float((tilt - brute_tilt).max()) < 1e-2
    _assert_within(tasks, SIH_QUADX)
    f, t = curve_reach("figure8", 4.0, 2.936, SIH_QUADX, wind_force=D)
    assert not bool(GRID_REACH.within(f, t, SIH_QUADX)) and float(t) > 60.0
    f, t = curve_reach("figure8", 4.0, 2.936, SIH_QUADX)
    assert bool(FLYABLE.within(f, t, SIH_QUADX))
    # one size per (speed, kind) whatever the wind level: levels compare like with like
    windy = cell_tasks([(4.0, w, "figure8") for w in (0, 1, 2)], [0, 1], GRID_STEPS, 0.005)
    assert torch.equal(windy.ref, windy.ref[:1].expand_as(windy.ref))


def test_the_size_rule_keeps_the_nominal_size_where_already_flyable():
    kinds, speeds = ["circle_2d", "circle_2d", "figure8", "figure8", "circle_3d"], [2.0, 4.0, 2.0, 3.0, 3.0]
    for kind, v in zip(kinds, speeds):
        f, t = curve_reach(kind, v, 2.0, SIH_QUADX)
        assert bool(FLYABLE.within(f, t, SIH_QUADX)), (kind, v)
        assert flyable_size(kind, v, SIH_QUADX, 2.0) == 2.0
    on = make_tasks(kinds, speeds, [WindProfile()] * 5, 200, seed=1)
    off = make_tasks(kinds, speeds, [WindProfile()] * 5, 200, seed=1, flyable=None)
    assert torch.equal(on.ref, off.ref) and torch.equal(on.x0, off.x0) and torch.equal(on.sizes, off.sizes)


@pytest.mark.parametrize("name", sorted(VEHICLES))
@pytest.mark.parametrize("kind", ["figure8", "circle_3d"])
def test_a_grown_curve_is_the_smallest_flyable_one(name, kind):
    vehicle = VEHICLES[name]
    s = flyable_size(kind, 4.0, vehicle, 2.0)
    assert s > 2.0
    f, t = curve_reach(kind, 4.0, torch.tensor([s, s * (1 - 1e-4)], dtype=F64), vehicle)
    within = FLYABLE.within(f, t, vehicle)
    assert within.tolist() == [True, False]
    # at the edge: one limit binds
    edge = max(float(f[0]) / FLYABLE.thrust_limit(vehicle), float(t[0]) / FLYABLE.tilt_max_deg)
    assert 1 - 1e-4 < edge <= 1


def test_a_grown_curve_keeps_its_shape_and_speed():
    s = flyable_size("figure8", 4.0, SIH_QUADX, 2.0)
    theta = torch.linspace(0, 2 * math.pi, 64, dtype=F64)
    big = sample_trajectory("figure8", 4.0, 1.0, 1, size=s, phase=theta, altitude=0.0)
    small = sample_trajectory("figure8", 4.0, 1.0, 1, size=2.0, phase=theta, altitude=0.0)
    torch.testing.assert_close(big.pos / s, small.pos / 2.0, rtol=0, atol=1e-12)        # same shape
    torch.testing.assert_close(big.vel, small.vel, rtol=1e-12, atol=1e-12)              # same speed along it
    torch.testing.assert_close(big.acc * s, small.acc * 2.0, rtol=1e-12, atol=1e-12)    # a ∝ v² / size
    tasks = make_tasks(["figure8"], [4.0], [WindProfile()], 300)
    assert float(tasks.sizes[0]) == s
    torch.testing.assert_close(tasks.ref[0, :, L.R_P], sample_trajectory("figure8", 4.0, 0.005, 300, size=s).pos[0],
                               rtol=0, atol=0)


@pytest.mark.parametrize("name", sorted(VEHICLES))
def test_demand_never_grows_with_size_and_size_never_shrinks_with_speed(name):
    vehicle = VEHICLES[name]
    sizes = torch.linspace(1.0, 12.0, 45, dtype=F64)
    for kind in GRID_KINDS:
        for v in SPEEDS:
            f, t = curve_reach(kind, v, sizes, vehicle)
            assert float((f[1:] - f[:-1]).max()) <= 1e-12, (kind, v)
            assert float((t[1:] - t[:-1]).max()) <= 1e-10, (kind, v)
        speeds = torch.linspace(2.0, 6.0, 5, dtype=F64)
        s = flyable_sizes(kind, speeds, vehicle, 2.0)
        assert bool((s[1:] >= s[:-1]).all()) and float(s[-1]) > float(s[0]), kind
        # looser limits never need a larger curve; stricter never a smaller one
        loose = flyable_sizes(kind, speeds, vehicle, 2.0, ReachLimits(1.0, 60.0))
        strict = flyable_sizes(kind, speeds, vehicle, 2.0, ReachLimits(0.8, 50.0))
        assert bool((loose <= s).all() and (strict >= s).all()) and bool((strict > loose).any()), kind


def test_batched_rule_is_the_scalar_rule_and_deterministic():
    speeds = torch.tensor([4.0, 2.0, 4.0, 3.5], dtype=F64)
    batched = flyable_sizes("figure8", speeds, SIH_QUADX, 2.0)
    assert torch.equal(batched, flyable_sizes("figure8", speeds, SIH_QUADX, 2.0))
    assert batched.tolist() == [flyable_size("figure8", float(v), SIH_QUADX, 2.0) for v in speeds]
    assert batched[0] == batched[2] and batched[1] == 2.0


def test_thrust_and_tilt_by_hand():
    m, g, c = SIH_QUADX.mass, SIH_QUADX.gravity, SIH_QUADX.drag
    z = torch.zeros(3, dtype=F64)
    f, t = thrust_tilt(z, z, SIH_QUADX)                                    # hover
    assert math.isclose(float(f), m * g, rel_tol=1e-14) and float(t) == 0.0
    f, t = thrust_tilt(torch.tensor([g, 0.0, 0.0], dtype=F64), z, SIH_QUADX)   # a_x = g: 45°
    assert math.isclose(float(f), m * g * math.sqrt(2), rel_tol=1e-14) and math.isclose(float(t), 45.0, rel_tol=1e-12)
    v = torch.tensor([0.0, m * g / c, 0.0], dtype=F64)                      # drag alone = weight: 45°
    f, t = thrust_tilt(z, v, SIH_QUADX)
    assert math.isclose(float(t), 45.0, rel_tol=1e-12)
    a = torch.randn(4, 5, 3, generator=torch.Generator().manual_seed(0), dtype=F64)
    v = torch.randn(4, 5, 3, generator=torch.Generator().manual_seed(1), dtype=F64)
    f, t = thrust_tilt(a, v, X500)
    torch.testing.assert_close(f, flatness_thrust(a, X500.mass, X500.gravity, v=v, drag=X500.drag)[..., 0])
    fz = X500.mass * (X500.gravity - a[..., 2]) - X500.drag * v[..., 2]   # the vertical part, by hand
    torch.testing.assert_close(t, torch.rad2deg(torch.acos(fz / f)), rtol=1e-10, atol=1e-9)


def test_peak_over_a_period_matches_a_dense_sampling():
    for kind in GRID_KINDS:
        f, t = curve_reach(kind, 4.0, 2.5, SIH_QUADX)
        fd, td = curve_reach(kind, 4.0, 2.5, SIH_QUADX, n_samples=1 << 15)
        assert abs(float(f / fd) - 1) < 1e-7 and abs(float(t / td) - 1) < 1e-7, kind


def test_training_distribution_keeps_its_sizes_unless_asked():
    kw = dict(kinds=("figure8",), speed=(4.0, 4.0), randomise=None, duration=0.05)
    assert torch.equal(TaskDistribution(**kw).sample(2, seed=0).sizes, torch.full((2,), 2.0, dtype=F64))
    grown = TaskDistribution(**kw, flyable={"thrust_fraction": 0.9, "tilt_max_deg": 55.0}).sample(2, seed=0)
    assert torch.equal(grown.sizes, torch.full((2,), flyable_size("figure8", 4.0), dtype=F64))
    part = grown.split([1])
    assert part.sizes.tolist() == [grown.sizes[1].item()]
    assert grown.to(dtype=torch.float32).sizes.tolist() == [float(torch.tensor(grown.sizes[0].item(), dtype=torch.float32))] * 2


@pytest.mark.parametrize("call, field", [
    (lambda: flyable_size("figure8", -1.0), "reach.speed"),
    (lambda: flyable_size("figure8", float("nan")), "reach.speed"),
    (lambda: flyable_size("figure8", 4.0, size=0.0), "reach.size"),
    (lambda: flyable_size("figure8", 4.0, thrust_fraction=0.0), "reach.thrust_fraction"),
    (lambda: flyable_size("figure8", 4.0, thrust_fraction=1.5), "reach.thrust_fraction"),
    (lambda: flyable_size("figure8", 4.0, tilt_max_deg=90.0), "reach.tilt_max_deg"),
    (lambda: flyable_size("figure8", 4.0, tilt_max_deg=-5.0), "reach.tilt_max_deg"),
    (lambda: flyable_size("min_snap", 4.0), "reach.kind"),
    (lambda: flyable_size("circle_2d", 25.0), "reach.speed"),          # its drag alone is beyond 18 N
    (lambda: curve_reach("figure8", 4.0, 2.0, n_samples=2), "reach.n_samples"),
    (lambda: make_tasks(["figure8"], [4.0], [WindProfile()], 10, flyable=0.9), "task.flyable"),
    (lambda: TaskDistribution(flyable={"thrust": 0.9}), "task.flyable"),
    (lambda: TaskDistribution(flyable={"tilt_max_deg": 95.0}), "reach.tilt_max_deg"),
])
def test_bad_input_names_the_field(call, field):
    with pytest.raises(ValueError, match=field.replace(".", r"\.")):
        call()


def _script(*args):
    return subprocess.run([sys.executable, os.path.join(ROOT, "benchmarks", "reach.py"), *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=300)


def test_reach_script_reports_every_grid_cell_within_reach():
    r = _script("--vehicle", "x500")
    assert r.returncode == 0, r.stderr
    rows = [ln for ln in r.stdout.splitlines() if ln.startswith("| ") and "m/s" not in ln]
    assert len(rows) == len(GRID_KINDS) * len(SPEEDS)
    for ln in rows:
        cols = [c.strip() for c in ln.strip("|").split("|")]
        assert float(cols[5]) >= float(cols[2]) and float(cols[8]) <= 30.78 + 0.01 and float(cols[9]) <= 55.0
        assert float(cols[8]) > float(cols[6]) and float(cols[9]) > float(cols[7])   # the wind in reserve
    final = r.stdout.strip().splitlines()[-1]
    assert final.startswith("reach: vehicle=x500 ") and "figure8@4:3.7" in final and "wind_force_n=4 " in final
    calm = _script("--vehicle", "x500", "--wind-force", "0")
    assert calm.returncode == 0 and "figure8@4:3.1" in calm.stdout.strip().splitlines()[-1]
    bad = _script("--thrust-fraction", "1.5")
    assert bad.returncode == 2 and "reach.thrust_fraction" in bad.stderr and "Traceback" not in bad.stderr
    assert len(bad.stderr.strip().splitlines()) == 1

"""What each evaluation-grid cell asks of the rotors, at the nominal size and at the size flown.

For every kind × speed of the evaluation grid (``evaluation.grid.GRID_KINDS`` × the default
``GridSpec`` speeds), prints a Markdown table: the nominal curve size (m) and the peak
collective thrust (N) and tilt (deg) its reference asks for over one period, by differential
flatness with the vehicle's mass and known linear drag (``trajectories.reach.curve_reach``);
then the size the tasks are built with (``tasks.make_tasks``, the grid's construction, with
``flyable`` limits) and its thrust and tilt, alone and with ``--wind-force`` N of horizontal
force in reserve in the worst azimuth (default: the grid's, ``evaluation.grid.GRID_REACH``, the
strongest wind level's constant force plus its strongest gust; 0: calm air). Limits:
``--thrust-fraction`` of 4 · max_rotor_thrust and ``--tilt-max`` deg. The last line::

    reach: vehicle=<name> limit_n=<N> tilt_max_deg=<deg> worst_before_n=<N> worst_before_deg=<deg>
           worst_after_n=<N> worst_after_deg=<deg> wind_force_n=<N> grown=<kind>@<v>:<m>,...

(``worst_after_*``: with the wind force in reserve.)

Run::

    python benchmarks/reach.py                      # the SIH quad-X (the default vehicle)
    python benchmarks/reach.py --vehicle x500       # a preset of metatune_torch.vehicles
    python benchmarks/reach.py --speeds 2 4 5 --thrust-fraction 0.8
    python benchmarks/reach.py --wind-force 0        # sized for calm air

A bad value is one line naming it, exit 2.
"""
from __future__ import annotations

import argparse
import logging

from _common import setup
from metatune_torch.disturbances import WindProfile
from metatune_torch.evaluation.grid import GRID_KINDS, GRID_REACH, GridSpec
from metatune_torch.tasks import SIZE_SCALE, make_tasks
from metatune_torch.trajectories.reach import ReachLimits, curve_reach
from metatune_torch.vehicles import PRESETS, get_vehicle

log = logging.getLogger("reach")


def reach_table(vehicle, limits: ReachLimits, kinds, speeds, size: float = 2.0) -> list:
    """Rows ``(kind, speed, (size, thrust, tilt) nominal, (size, thrust, tilt) flown, (thrust, tilt)
    flown with ``limits.wind_force`` in reserve)``."""
    cells = [(k, float(v)) for k in kinds for v in speeds]
    tasks = make_tasks([k for k, _ in cells], [v for _, v in cells], [WindProfile()] * len(cells), 1,
                       vehicle=vehicle, flyable=limits, size=size)
    rows = []
    for (kind, v), flown in zip(cells, tasks.sizes.tolist()):
        nominal = size * SIZE_SCALE.get(kind, 1.0)
        before = (nominal, *(float(x) for x in curve_reach(kind, v, nominal, vehicle)))
        after = (flown, *(float(x) for x in curve_reach(kind, v, flown, vehicle)))
        reserve = tuple(float(x) for x in curve_reach(kind, v, flown, vehicle,
                                                      wind_force=limits.wind_force))
        rows.append((kind, v, before, after, reserve))
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--vehicle", default="sih_quadx", help=f"vehicle preset, one of {sorted(PRESETS)}")
    ap.add_argument("--kinds", nargs="+", default=list(GRID_KINDS), help="closed-curve kinds (default: the grid's)")
    ap.add_argument("--speeds", nargs="+", type=float, default=list(GridSpec().speeds), help="mean speeds, m/s")
    ap.add_argument("--size", type=float, default=2.0, help="nominal size, m (make_tasks' default 2)")
    ap.add_argument("--thrust-fraction", type=float, default=0.9, help="of 4 max_rotor_thrust, in (0, 1]")
    ap.add_argument("--tilt-max", type=float, default=55.0, help="deg, in (0, 90)")
    ap.add_argument("--wind-force", type=float, default=GRID_REACH.wind_force,
                    help="N of horizontal wind force kept in reserve in the worst azimuth, >= 0 (default: the grid's)")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    setup(args.threads)
    try:
        vehicle = get_vehicle(args.vehicle)
        limits = ReachLimits(args.thrust_fraction, args.tilt_max, args.wind_force)
        rows = reach_table(vehicle, limits, args.kinds, args.speeds, args.size)
    except ValueError as e:
        ap.exit(2, f"reach.py: {e}\n")
    lim = limits.thrust_limit(vehicle)
    lines = [f"Reach of the evaluation grid on {vehicle.name} (mass {vehicle.mass:g} kg, 4 x {vehicle.max_rotor_thrust:g} N, "
             f"drag {vehicle.drag:g} N/(m/s)); limits {lim:.2f} N ({limits.thrust_fraction:g} of "
             f"{vehicle.max_total_thrust:g} N) and {limits.tilt_max_deg:g} deg, with {limits.wind_force:g} N "
             "in reserve; peaks over one period\n",
             "| kind | speed m/s | nominal size m | thrust N | tilt deg | flown size m | thrust N | tilt deg "
             "| with reserve: thrust N | tilt deg |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    D = limits.wind_force
    for kind, v, (s0, f0, t0), (s1, f1, t1), (f2, t2) in rows:
        # make_tasks grows exactly the curves beyond the limits (wind reserve included) at their nominal size
        mark = " (beyond)" if s1 != s0 else ""
        lines.append(f"| {kind} | {v:g} | {s0:.3f} | {f0:.2f} | {t0:.1f}{mark} | {s1:.3f} | {f1:.2f} | {t1:.1f} "
                     f"| {f2:.2f} | {t2:.1f} |")
    log.info("\n".join(lines))
    grown = ",".join(f"{k}@{v:g}:{a[0]:.3f}" for k, v, b, a, _ in rows if a[0] != b[0]) or "none"
    print(f"reach: vehicle={vehicle.name} limit_n={lim:.2f} tilt_max_deg={limits.tilt_max_deg:g} "
          f"worst_before_n={max(r[2][1] for r in rows):.2f} worst_before_deg={max(r[2][2] for r in rows):.1f} "
          f"worst_after_n={max(r[4][0] for r in rows):.2f} worst_after_deg={max(r[4][1] for r in rows):.1f} "
          f"wind_force_n={D:g} grown={grown}", flush=True)


if __name__ == "__main__":
    main()

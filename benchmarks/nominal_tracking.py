"""Nominal tracking of the default gains on every reference kind (issue: foundation).

Prints a Markdown table of position RMSE (m) for the default gains on each reference
kind at 2 and 4 m/s, without and with wind, sensor noise on; then the ESO's
steady-state disturbance estimate error in hover under a constant 1 N force and
0.05 N·m torque; and ends with one line::

    rmse_circle_2ms=<m> rmse_fig8_4ms=<m> eso_force_rel_err=<x> eso_torque_rel_err=<x>

Run: ``python benchmarks/nominal_tracking.py [--duration S] [--quick]``.
"""
from __future__ import annotations

import argparse
import logging
import math
import sys

import torch

from metatune_torch.closed_loop import ClosedLoop
from metatune_torch.disturbances import WindProfile
from metatune_torch.gains import default_gains
from metatune_torch.rollout import rollout
from metatune_torch.tasks import KINDS, SensorNoise, make_tasks

log = logging.getLogger("nominal_tracking")

WIND = WindProfile(force=1.5, force_dir=(1.0, 0.5, 0.0), torque=0.03, torque_dir=(1.0, -1.0, 0.2),
                   gust_count=2, gust_force=1.0, gust_torque=0.02)


def tracking_table(duration: float, dt: float = 0.005):
    """RMSE per (kind, speed, wind) for the default gains; returns the rows and a lookup."""
    kinds = [k for k in KINDS]
    cases = [(k, v, w) for k in kinds for v in (2.0, 4.0) for w in (False, True)]
    n = int(round(duration / dt))
    tasks = make_tasks([c[0] for c in cases], [c[1] for c in cases],
                       [WIND if c[2] else WindProfile() for c in cases], n, dt, SensorNoise(), seed=0)
    ro = rollout(ClosedLoop.default(dt=dt), default_gains(tasks.batch, 1), *tasks.inputs())
    rmse = ro.position_rmse(tasks.ref)
    return {c: float(r) for c, r in zip(cases, rmse)}


def eso_steady_state(duration: float = 6.0, dt: float = 0.005, settle: float = 3.0):
    """Relative error of the ESO's mean disturbance estimate over the last ``duration − settle`` s
    of hover under a constant 1 N force (world x) and 0.05 N·m torque (body x), noise on."""
    wind = WindProfile(force=1.0, force_dir=(1.0, 0.0, 0.0), torque=0.05, torque_dir=(1.0, 0.0, 0.0))
    n = int(round(duration / dt))
    tasks = make_tasks(["circle_2d"], [0.0], [wind], n, dt, SensorNoise(), seed=1)
    ro = rollout(ClosedLoop.default(dt=dt), default_gains(1, 1), *tasks.inputs())
    k0 = int(round(settle / dt))
    d_true = tasks.dist[0, k0:].mean(0)
    d_hat = torch.cat((ro.xh[0, k0:-1, 6:9], ro.xh[0, k0:-1, 21:24]), -1).mean(0)
    f_err = float((d_hat[:3] - d_true[:3]).norm() / d_true[:3].norm())
    t_err = float((d_hat[3:] - d_true[3:]).norm() / d_true[3:].norm())
    return f_err, t_err, d_hat.tolist()


def _cell(rmse: float) -> str:
    return "crash" if math.isnan(rmse) else f"{rmse:.4f}"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=10.0, help="flight time per task, s (default 10)")
    ap.add_argument("--quick", action="store_true", help="5 s flights")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s", stream=sys.stdout)
    duration = 5.0 if args.quick else args.duration
    table = tracking_table(duration)
    lines = ["| reference | 2 m/s, no wind | 2 m/s, wind | 4 m/s, no wind | 4 m/s, wind |", "|---|---|---|---|---|"]
    for k in KINDS:
        cells = [_cell(table[(k, v, w)]) for v in (2.0, 4.0) for w in (False, True)]
        lines.append(f"| {k} | " + " | ".join(cells) + " |")
    log.info("Position RMSE (m), default gains, %.0f s flights, sensor noise on, 50 ms motor lag; wind = "
             "1.5 N + 0.03 N·m constant and two gusts of up to 1 N / 0.02 N·m; crash = diverged; "
             "sizes as the task sampler draws them (tasks.SIZE_SCALE)\n", duration)
    log.info("\n".join(lines))
    f_err, t_err, d_hat = eso_steady_state()
    log.info("\nESO steady state in hover (1 N, 0.05 N·m constant; mean over the last 3 s): "
             "d_f_hat = (%.4f, %.4f, %.4f) N, d_tau_hat = (%.4f, %.4f, %.4f) N·m", *d_hat)
    print(f"rmse_circle_2ms={table[('circle_2d', 2.0, False)]:.4f} rmse_fig8_4ms={table[('figure8', 4.0, False)]:.4f} "
          f"eso_force_rel_err={f_err:.4f} eso_torque_rel_err={t_err:.4f}")


if __name__ == "__main__":
    main()

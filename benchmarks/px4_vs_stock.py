"""The companion loop against PX4's own position controller, on one real PX4 SITL (SIH quad-X).

On one running SITL (started here with ``px4_bridge.sitl`` when ``--px4`` is given, stopped
at the end), for every repeat, in turn:

* **stock**: PX4's ``mc_pos_control`` with its stock parameters, fed
  SET_POSITION_TARGET_LOCAL_NED (position + velocity + acceleration + yaw of the reference)
  at ``--setpoint-rate`` (50 Hz) through OFFBOARD (``px4_bridge.stock.StockPX4``);
* **ours**: the tuned ESO + geometric controller on the companion (``PX4Backend.fly``) with
  ``--artefact`` (default: the package's default gains, ``adj_fixed``, ``--dt``);

both on the same references (``metatune_torch.evaluation.grid.cell_tasks``: ``--kinds`` ×
``--speeds``, calm air, ``--duration`` s) and the same plan (take-off, lead-in, task, brake,
landing; ``--cells-per-flight`` tasks per flight). Prints a Markdown table per cell: position
RMSE mean ± std (ddof 1) over the ok flights, against PX4's estimate (EKF) and against SIH's
ground truth (HIL_STATE_QUATERNION; PX4 sends ``time_usec = 0`` in it, so the truth is timed by
its arrival), the stock/ours ratio, the aborts; then one row per flight (statuses, late ticks);
and a final line::

    px4: stock=<m> ours=<m> ratio=<stock/ours> aborts=<n> late_frac=<x> ratio_<v>ms=<x> ...

stock / ours: the mean over the cells of each cell's mean RMSE against the estimate (cells
where that method has an ok flight; nan for none); ratio: the same means over the cells where
both have one; aborts: task flights of either method that did not end ok
(``crash`` included); late_frac: the companion loop's late ticks / ticks, mean over its flights;
ratio_<v>ms: the ratio over the kinds flown at speed v. Each cell's row also gives the peak
collective thrust and tilt its reference asks for (``reference.flatness_thrust``, with the
vehicle's known linear drag), against the rotors' 4 · max_rotor_thrust. ``--logs DIR`` keeps
every flight's per-tick log; ``--methods ours`` flies the companion alone (no ratio).

Run::

    python benchmarks/px4_vs_stock.py --px4 <PX4 checkout> --repeats 3
    python benchmarks/px4_vs_stock.py --px4 <PX4 checkout> --speed-factor 0.5   # slow motion (lockstep)
    python benchmarks/px4_vs_stock.py --px4 <PX4 checkout> --instance 1   # PX4 instance 1 (UDP 14541): beside another SITL
    python benchmarks/px4_vs_stock.py --url udpin:127.0.0.1:14540               # a SITL already running
"""
from __future__ import annotations

import argparse
import json
import logging
import math
import os
import statistics
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import torch  # noqa: E402

from metatune_torch.artefact import Artefact, load_artefact  # noqa: E402
from metatune_torch.evaluation.grid import cell_tasks  # noqa: E402
from metatune_torch.gains import DEFAULT_GAINS  # noqa: E402
from metatune_torch.vehicles import SIH_QUADX  # noqa: E402
from px4_bridge.backend import PX4Backend  # noqa: E402
from px4_bridge.flightlog import save_flight  # noqa: E402
from px4_bridge.link import DEFAULT_URL  # noqa: E402
from px4_bridge.offboard import MODES, parse_setting  # noqa: E402
from px4_bridge.stock import StockPX4  # noqa: E402

log = logging.getLogger("px4_vs_stock")
METHODS = ("stock", "ours")


def default_artefact(dt: float) -> Artefact:
    return Artefact(mode="adj_fixed", vehicle=SIH_QUADX, dt=dt, gains=torch.tensor(DEFAULT_GAINS, dtype=torch.float64))


def _ms(xs):
    xs = [x for x in xs if x is not None and math.isfinite(x)]
    if not xs:
        return None, None
    return statistics.fmean(xs), (statistics.stdev(xs) if len(xs) > 1 else 0.0)


def _fmt(xs) -> str:
    m, s = _ms(xs)
    return "—" if m is None else f"{m:.3f} ± {s:.3f}"


def run(args) -> int:
    try:
        overrides = dict(parse_setting(x) for x in args.offboard)
        if args.mode is not None:
            overrides["mode"] = args.mode
    except ValueError as e:
        raise SystemExit(f"--offboard: {e}") from None
    sitl = None
    if args.px4:
        from px4_bridge.sitl import SitlProcess
        from px4_bridge.mocap import boot_env
        sitl = SitlProcess(args.px4, speed_factor=args.speed_factor, instance=args.instance,
                           extra_env=boot_env(overrides.get("state_source", "gps")))
        sitl.start(args.start_timeout)
        if args.url is None:
            args.url = sitl.url
    try:
        return _bench(args, sitl, overrides)
    finally:
        if sitl is not None:
            sitl.stop()


def _bench(args, sitl, overrides: dict) -> int:
    if args.url is None:
        args.url = f"udpin:127.0.0.1:{14540 + args.instance}"
    art = load_artefact(args.artefact) if args.artefact else default_artefact(args.dt)
    label = args.artefact or f"default gains (adj_fixed, dt {art.dt:g} s)"
    time_scale = args.time_scale if args.time_scale is not None else (args.speed_factor or 1.0)
    n_steps = max(1, int(round(args.duration / art.dt)))
    cells = [(float(v), 0, k) for k in args.kinds for v in args.speeds]
    tasks = cell_tasks(cells, [0], n_steps, art.dt, vehicle=SIH_QUADX)
    # every control tick (OffboardConfig's default, 200 Hz, capped at 1/dt by the loop): a 10 ms
    # hold of a 5 ms controller's command cost the tuned policy half its margin on the peer
    rate = args.rate if args.rate else 1.0 / art.dt

    def backends():
        be = PX4Backend(args.url, connect_timeout=args.connect_timeout, time_scale=time_scale, vehicle=SIH_QUADX,
                        originals_file=args.originals_file, **{"setpoint_rate_hz": rate, **overrides})
        return be, StockPX4(be, setpoint_rate_hz=args.setpoint_rate)

    be, stock = backends()
    restarts = 0
    log.info("px4_vs_stock: %s vs PX4's position controller on %s; %d cells (%s), %d repeat(s), %g s tasks, "
             "%d per flight, time scale %g%s", label, args.url, len(cells),
             ", ".join(f"{k} {v:g} m/s" for v, _, k in cells), args.repeats, args.duration, args.cells_per_flight,
             time_scale, f" (SITL speed factor {args.speed_factor:g})" if args.speed_factor else "")
    methods = tuple(m for m in METHODS if m in args.methods)
    res = {m: {c: {"est": [], "truth": [], "status": []} for c in range(len(cells))} for m in METHODS}
    flights = []
    t0 = time.monotonic()
    try:
        for rep in range(args.repeats):
            for c0 in range(0, len(cells), args.cells_per_flight):
                idx = list(range(c0, min(c0 + args.cells_per_flight, len(cells))))
                sub = tasks.split(idx)
                order = methods if rep % 2 == 0 else methods[::-1]  # alternate who flies first
                for m in order:
                    t1 = time.monotonic()
                    fl = stock.fly(sub) if m == "stock" else be.fly(art, sub)
                    info, st = fl.info, fl.statuses()
                    for j, c in enumerate(idx):
                        r = res[m][c]
                        r["status"].append(st[j])
                        r["est"].append(info["rmse_est"][j] if st[j] == "ok" else None)
                        r["truth"].append(info["rmse_truth"][j] if st[j] == "ok" else None)
                    ticks = max(int(info.get("ticks", 0)), 1)
                    flights.append({"repeat": rep, "method": m, "cells": idx, "status": st,
                                    "ticks": int(info.get("ticks", 0)), "late": int(info.get("overruns", 0)),
                                    "late_frac": int(info.get("overruns", 0)) / ticks,
                                    "late_p99_ms": info.get("tick_late_ms", {}).get("p99"),
                                    "coasted": int(info.get("coasted_ticks", 0)), "wall_s": time.monotonic() - t1,
                                    "rmse_est": info["rmse_est"], "rmse_truth": info["rmse_truth"],
                                    "aborted": info.get("aborted")})
                    if args.logs:
                        _save_log(args.logs, len(flights), m, rep, idx, cells, fl)
                    log.info("repeat %d %s cells %s: %s; RMSE est %s truth %s; %d/%d ticks late (%.1f s)",
                             rep + 1, m, idx, st, _r(info["rmse_est"]), _r(info["rmse_truth"]),
                             flights[-1]["late"], flights[-1]["ticks"], flights[-1]["wall_s"])
                    if fl.halt:
                        flights[-1]["halt"] = fl.halt
                        if sitl is None or restarts >= args.max_restarts:
                            raise RuntimeError(f"backend halted: {fl.halt}")
                        # PX4 went away mid-flight (on a shared machine: killed from outside; px4.log says
                        # "PX4 Exiting..." for a signal): a fresh SITL and a fresh link, then on
                        restarts += 1
                        tail = sitl.log_text()[-400:].strip().splitlines()[-3:]
                        log.error("PX4 stopped answering (%s; its log ends %s): restarting the SITL (%d/%d)",
                                  "still running" if sitl.running else "process gone", tail, restarts,
                                  args.max_restarts)
                        be.close()
                        sitl.stop()
                        sitl.start(args.start_timeout)
                        be, stock = backends()
    finally:
        be.close()
    print(_report(args, cells, res, flights, label, time_scale, time.monotonic() - t0, restarts,
                  reach=_reach(tasks, SIH_QUADX)))
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"cells": cells, "results": {m: {str(c): v for c, v in r.items()} for m, r in res.items()},
                       "flights": flights, "args": vars(args)}, f, indent=1, default=str)
    return 0


def _save_log(folder: str, n: int, method: str, rep: int, idx, cells, fl) -> None:
    """One flight's per-tick log as ``<folder>/flight<n>_<method>.npz`` (``px4_bridge.flightlog``)."""
    save_flight(os.path.join(folder, f"flight{n}_{method}.npz"), fl, [f"{cells[c][2]} {cells[c][0]:g}" for c in idx],
                repeat=rep)


def _reach(tasks, vehicle) -> list:
    """Per task: ``(peak collective thrust N, peak tilt deg)`` the reference asks for with the
    vehicle's mass, gravity and known linear drag (``trajectories.reach``, the rule that sizes
    the grid's curves), against ``4 max_rotor_thrust``."""
    from metatune_torch import layout as L
    from metatune_torch.trajectories.reach import peak_reach
    f, tilt = peak_reach(tasks.ref[..., L.R_A], tasks.ref[..., L.R_V], vehicle)
    return list(zip(f.tolist(), tilt.tolist()))


def _r(xs) -> str:
    return "[" + ", ".join("nan" if not math.isfinite(x) else f"{x:.3f}" for x in xs) + "]"


def _report(args, cells, res, flights, label, time_scale, wall, restarts=0, reach=None) -> str:
    out = [f"\n### PX4 SITL (SIH quad-X): PX4's position controller (stock) vs the companion loop ({label})",
           f"{args.repeats} repeat(s), {args.duration:g} s tasks, time scale {time_scale:g}"
           f"{f', PX4_SIM_SPEED_FACTOR {args.speed_factor:g}' if args.speed_factor else ''}, "
           f"stock setpoints {args.setpoint_rate:g} Hz"
           f"{'; companion ' + ', '.join(args.offboard) if args.offboard else ''}; RMSE m, mean ± std over the ok flights; {wall:.0f} s wall"
           f"{f'; SITL restarted {restarts}x (PX4 went away)' if restarts else ''}\n",
           "| cell | stock vs est | ours vs est | ratio (est) | stock vs truth | ours vs truth | ratio (truth) "
           "| stock ok/n | ours ok/n | not ok | peak thrust / tilt asked |",
           "|---|---|---|---|---|---|---|---|---|---|---|"]
    f_max = 4 * SIH_QUADX.max_rotor_thrust
    by_speed = {}
    means = {m: [] for m in METHODS}
    common = []
    aborts = 0
    for c, (v, _, kind) in enumerate(cells):
        s, o = res["stock"][c], res["ours"][c]
        se, oe = _ms(s["est"])[0], _ms(o["est"])[0]
        st_, ot = _ms(s["truth"])[0], _ms(o["truth"])[0]
        bad = [f"{m}:{x}" for m in METHODS for x in res[m][c]["status"] if x != "ok"]
        aborts += len(bad)
        for m, x in (("stock", se), ("ours", oe)):
            if x is not None:
                means[m].append(x)
        if se is not None and oe is not None:
            common.append((se, oe))
            by_speed.setdefault(v, []).append((se, oe))
        asked = "—" if reach is None else \
            f"{reach[c][0]:.1f} N{' > ' if reach[c][0] > f_max else ' of '}{f_max:g} N, {reach[c][1]:.0f}°"
        ratio = lambda a, b: "—" if a is None or b is None or b <= 0 else f"{a / b:.2f}"  # noqa: E731
        out.append(f"| {kind} {v:g} m/s | {_fmt(s['est'])} | {_fmt(o['est'])} | {ratio(se, oe)} | {_fmt(s['truth'])} "
                   f"| {_fmt(o['truth'])} | {ratio(st_, ot)} | {s['status'].count('ok')}/{len(s['status'])} "
                   f"| {o['status'].count('ok')}/{len(o['status'])} | {', '.join(bad) or '—'} | {asked} |")
    out += ["", "| flight | method | cells | statuses | late ticks | late frac | late p99 ms | coasted | wall s |",
            "|---|---|---|---|---|---|---|---|---|"]
    for i, f in enumerate(flights):
        p99 = f["late_p99_ms"]
        out.append(f"| {i + 1} (rep {f['repeat'] + 1}) | {f['method']} | {','.join(map(str, f['cells']))} "
                   f"| {' '.join(f['status'])} | {f['late']}/{f['ticks']} | {f['late_frac']:.3f} "
                   f"| {'—' if p99 is None else f'{p99:.1f}'} | {f['coasted']} | {f['wall_s']:.0f} |")
    so = statistics.fmean(means["stock"]) if means["stock"] else float("nan")
    ou = statistics.fmean(means["ours"]) if means["ours"] else float("nan")
    ours_late = [f["late_frac"] for f in flights if f["method"] == "ours"]
    late = statistics.fmean(ours_late) if ours_late else float("nan")
    # the ratio only over the cells both flew ok (nan when there are none)
    ratio = (statistics.fmean(a for a, _ in common) / statistics.fmean(b for _, b in common)) if common \
        else float("nan")
    # per speed: the same ratio of means over the kinds flown at that speed
    speeds = " ".join(f"ratio_{v:g}ms={statistics.fmean(a for a, _ in p) / statistics.fmean(b for _, b in p):.2f}"
                      for v, p in sorted(by_speed.items()))
    out += ["", f"px4: stock={so:.3f} ours={ou:.3f} ratio={ratio:.2f} aborts={aborts} late_frac={late:.3f} {speeds}"]
    return "\n".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog=__doc__.split("Run::")[1])
    ap.add_argument("--px4", default=None, help="a built PX4 checkout: start a fresh SITL there (and stop it after)")
    ap.add_argument("--speed-factor", type=float, default=None,
                    help="PX4_SIM_SPEED_FACTOR for the SITL started with --px4 (lockstep); the bridge's time scale "
                         "follows unless --time-scale")
    ap.add_argument("--time-scale", type=float, default=None, help="bridge time scale (default: --speed-factor or 1)")
    ap.add_argument("--instance", type=int, default=0,
                    help="PX4 instance (px4 -i; its offboard link sends to UDP 14540 + i; default 0)")
    ap.add_argument("--url", default=None,
                    help=f"MAVLink URL of PX4's offboard link (default udpin:127.0.0.1:14540 + instance: {DEFAULT_URL})")
    ap.add_argument("--artefact", default=None, help="artefact.pt to fly (default: the default gains)")
    ap.add_argument("--dt", type=float, default=0.005, help="control period of the default-gains artefact (s)")
    ap.add_argument("--rate", type=float, default=None,
                    help="companion SET_ATTITUDE_TARGET rate, Hz (default 1/dt: every control tick)")
    ap.add_argument("--setpoint-rate", type=float, default=50.0, help="stock SET_POSITION_TARGET rate, Hz (default 50)")
    ap.add_argument("--kinds", nargs="+", default=["circle_2d", "figure8"])
    ap.add_argument("--speeds", nargs="+", type=float, default=[2.0, 3.0, 4.0])
    ap.add_argument("--duration", type=float, default=10.0, help="s per task (default 10)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--cells-per-flight", type=int, default=1000,
                    help="tasks flown in one flight (take-off .. landing; default all cells)")
    ap.add_argument("--connect-timeout", type=float, default=15.0)
    ap.add_argument("--start-timeout", type=float, default=90.0, help="s for the SITL to be ready (with --px4)")
    ap.add_argument("--originals-file", default=None, help="where the MC_* originals are kept during our flights")
    ap.add_argument("--mode", default=None, choices=MODES,
                    help="the tuned loop: the companion's setpoints (rates: default, attitude) or inside PX4 (onboard: "
                         "the metatune_onboard module of a 'sitl build --onboard' build)")
    ap.add_argument("--offboard", action="append", default=[], metavar="KEY=VALUE",
                    help="an OffboardConfig setting for the companion loop (repeatable), e.g. coast_after=1.0")
    ap.add_argument("--max-restarts", type=int, default=3,
                    help="with --px4: restart a SITL that stopped answering this many times (default 3)")
    ap.add_argument("--json", default=None, help="also write every figure to this JSON file")
    ap.add_argument("--logs", default=None, metavar="DIR",
                    help="also save each flight's per-tick log (truth, estimate, reference, gains; the companion's "
                         "command, ESO state and sample times) as DIR/flight<n>_<method>.npz")
    ap.add_argument("--methods", nargs="+", choices=METHODS, default=list(METHODS),
                    help="which to fly (default both; one alone gives no ratio)")
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args(argv)
    if a.repeats < 1 or a.cells_per_flight < 1:
        ap.error("--repeats and --cells-per-flight must be >= 1")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    torch.set_num_threads(a.threads)
    return run(a)


if __name__ == "__main__":
    sys.exit(main())

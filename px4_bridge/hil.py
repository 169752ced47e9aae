"""Table II on PX4 SITL in one command: baseline, policy and PX4's stock controller, every cell.

``python -m px4_bridge.hil --px4 <PX4 checkout> --baseline <adj_fixed>/artefact.pt --policy <metatune>/artefact.pt``
(or ``--url <MAVLink URL>`` for a vehicle that is already running: another SITL, the in-repo peer)

1. builds the SITL if ``<px4>/build/px4_sitl_sih/bin/px4`` is missing (``sitl.build``: the
   package's patches, wind included), and starts a fresh one (``--speed-factor``: lockstep);
2. flies, for every chunk of ``--cells-per-flight`` cells (kind × speed × wind level) and every
   seed, the three methods one after another, in an order that rotates: ``baseline`` and
   ``policy`` (the companion loop, ``PX4Backend.fly``) and ``stock`` (PX4's position
   controller fed position + velocity + acceleration setpoints, ``stock.StockPX4``), all in
   the same wind (the tasks' own, streamed to the patched SIH: ``wind.py``) and on the same
   state source (``--state-source mocap``, the default: SIH's truth plus mocap-like noise fused
   by EKF2 instead of GPS, ``mocap.py``; ``gps``: PX4's own set-up);
3. a SITL that stops answering, or whose vehicle is still armed when a take-off is due (an
   AUTO.LAND that never disarmed, a failsafe), is restarted (``--max-restarts``) and the chunk
   flown again;
   the cells a crash left unflown in its take-off fly in another one;
   every flight is appended to ``flights.csv`` as it lands, so nothing flown is lost;
4. writes ``table2.md`` / ``table2.csv`` (per cell, mean ± std over the seeds' ok flights,
   RMSE against the truth and against PX4's estimate; the policy/baseline and stock/policy
   ratios), ``summary.json`` and, with ``--logs``, each flight's per-tick log
   (``flightlog.py``); stops the SITL; every parameter the bridge changed is restored and read
   back (exit 1 if one is not).

Stdout's last line::

    hil: policy_over_baseline_<v>ms=<x> ... policy_over_baseline_wind2_4ms=<x> stock_over_policy_min=<x>
         crashes=<n> aborts=<n> source=<truth|estimate> ...

each ratio a mean over the cells of that speed (kinds × winds) of the per-cell mean RMSE against
the truth (then the same against the estimate with the suffix ``_est``); ``stock_over_policy_min``
the smallest per-cell stock/policy ratio. Exit 0 when every flight flew ok, 1 otherwise.
"""
from __future__ import annotations

import argparse
import csv
import json
import logging
import math
import os
import statistics
import sys
import time
from typing import Dict, List, Optional

import torch

from .link import VehicleStuck
from .offboard import MODES, OffboardConfig, parse_setting

log = logging.getLogger("px4_bridge.hil")

METHODS = ("baseline", "policy", "stock")
KINDS = ("circle_2d", "circle_3d", "figure8")
NOT_FLOWN = "aborted:not_flown"   # a cell an earlier crash or abort of its take-off left unflown
FIELDS = ("method", "kind", "speed", "wind", "seed", "status", "rmse_truth", "rmse_est", "wind_applied",
          "state_source", "est_truth_gap", "late_frac", "flight", "sitl_restarts", "host_load")


def _mean_std(xs):
    xs = [x for x in xs if x is not None and math.isfinite(x)]
    if not xs:
        return None, None
    return statistics.fmean(xs), (statistics.stdev(xs) if len(xs) > 1 else 0.0)


class Hil:
    """The grid on one SITL (see the module docstring); ``args`` the parsed command line."""

    def __init__(self, args):
        self.args = args
        self.rows: List[dict] = []
        self.restarts = 0
        self.sitl = None
        self.be = self.stock = None
        self.flight_no = 0

    # -- set-up ---------------------------------------------------------------------------------
    def _sitl(self):
        from .sitl import SitlProcess, build
        a = self.args
        if a.px4 is None:   # --url: a vehicle that is already running (another SITL, the in-repo peer)
            return None
        from .mocap import boot_env
        sitl = SitlProcess(a.px4, speed_factor=a.speed_factor, instance=a.instance,
                           extra_env=boot_env(a.state_source))
        if not sitl.built:
            log.info("hil: no SITL binary in %s: building it (7-15 min)", a.px4)
            build(a.px4, jobs=a.jobs)
        return sitl

    @property
    def url(self) -> str:
        return self.args.url if self.sitl is None else self.sitl.url

    def _backends(self):
        from metatune_torch.vehicles import SIH_QUADX
        from .backend import PX4Backend
        from .stock import StockPX4
        a = self.args
        be = PX4Backend(self.url, time_scale=a.speed_factor, vehicle=SIH_QUADX,
                        originals_file=os.path.join(a.out, "px4_params_original.json"),
                        **{"state_source": a.state_source, "setpoint_rate_hz": 200.0, **a.offboard})
        return be, StockPX4(be, setpoint_rate_hz=a.stock_rate)

    # -- flying ---------------------------------------------------------------------------------
    def run(self, arts: Dict[str, object]) -> int:
        from metatune_torch.evaluation.grid import cell_tasks
        a = self.args
        dt = arts["policy"].dt
        n_steps = max(1, int(round(a.duration / dt)))
        cells = [(float(v), int(w), k) for w in a.wind_levels for v in a.speeds for k in a.kinds]
        os.makedirs(a.out, exist_ok=True)
        self.csv_path = os.path.join(a.out, "flights.csv")
        with open(self.csv_path, "w", newline="") as f:
            csv.DictWriter(f, FIELDS).writeheader()
        self.sitl = self._sitl()
        if self.sitl is not None:
            self.sitl.start(a.start_timeout)
        self.be, self.stock = self._backends()
        t0 = time.monotonic()
        n_chunks = math.ceil(len(cells) / a.cells_per_flight) * len(a.seeds)
        done = 0
        try:
            for si, seed in enumerate(a.seeds):
                for c0 in range(0, len(cells), a.cells_per_flight):
                    chunk = cells[c0:c0 + a.cells_per_flight]
                    tasks = cell_tasks(chunk, [seed], n_steps, dt)
                    order = list(a.methods)
                    k = (si + c0 // a.cells_per_flight) % len(order)
                    for m in order[k:] + order[:k]:   # who flies first rotates
                        self._fly_chunk(m, arts, chunk, seed, tasks)
                    done += 1
                    log.info("hil: %d/%d chunks flown (%.0f s)", done, n_chunks, time.monotonic() - t0)
        finally:
            left = self._close()
        summary = self._report(cells, time.monotonic() - t0, left)
        print(summary["line"])
        bad = [r for r in self.rows if r["status"] != "ok"]
        return 1 if bad or left else 0

    def _fly_once(self, method, arts, tasks):
        """One take-off flying ``tasks``; a SITL that stops answering is restarted and the flight
        flown again (``--max-restarts``)."""
        for attempt in range(self.args.max_restarts + 1):
            try:
                fl = self.stock.fly(tasks) if method == "stock" else self.be.fly(arts[method], tasks)
                halt = fl.halt
            except VehicleStuck as e:
                # still armed from the last take-off (AUTO.LAND that never disarmed, a failsafe of a
                # starved SITL): nothing was flown, and only a fresh SITL flies again
                fl, halt = None, str(e)
            if not halt:
                return fl
            if attempt == self.args.max_restarts or self.sitl is None:
                raise RuntimeError(f"hil: PX4 stopped answering ({attempt + 1} time(s); "
                                   f"{'no SITL of ours to restart' if self.sitl is None else 'restarts used up'}): "
                                   f"{halt}")
            self._restart(halt)

    def _fly_chunk(self, method, arts, chunk, seed, tasks):
        """Fly ``chunk``'s cells in one take-off; the cells a crash or abort left unflown
        (``aborted:not_flown``) go up again in another take-off, so one cell's crash costs
        no other cell (each take-off settles at least its first cell)."""
        todo = list(range(len(chunk)))
        while todo:
            t1 = time.monotonic()
            sub = [chunk[j] for j in todo]
            sub_tasks = tasks if len(todo) == len(chunk) else tasks.split(todo)
            fl = self._fly_once(method, arts, sub_tasks)
            info, st = fl.info, fl.statuses()
            rest = [i for i, x in enumerate(st) if x == NOT_FLOWN]
            if len(rest) == len(sub):  # nothing settled: record them as they are (no loop)
                rest = []
            self.flight_no += 1
            ticks = max(int(info.get("ticks", 0)), 1)
            load = host_load()   # one reading per take-off, shared by its cells
            rows = []
            for i, (v, w, kind) in enumerate(sub):
                if i in rest:
                    continue
                rows.append({"method": method, "kind": kind, "speed": v, "wind": w, "seed": seed, "status": st[i],
                             "rmse_truth": info["rmse_truth"][i], "rmse_est": info["rmse_est"][i],
                             "wind_applied": bool(info.get("wind_applied")) if w > 0 else "",
                             "state_source": info.get("state_source"), "est_truth_gap": info["est_truth_gap_rmse"][i],
                             "late_frac": int(info.get("overruns", 0)) / ticks, "flight": self.flight_no,
                             "sitl_restarts": self.restarts, "host_load": load})
            self.rows += rows
            with open(self.csv_path, "a", newline="") as f:
                csv.DictWriter(f, FIELDS).writerows(rows)
            if self.args.logs:
                from .flightlog import save_flight
                save_flight(os.path.join(self.args.logs, f"flight{self.flight_no}_{method}.npz"), fl,
                            [f"{k} {v:g} wind{w}" for v, w, k in sub], dist=sub_tasks.dist.numpy(), seed=seed)
            log.info("hil: %s seed %d %s: %s; RMSE truth %s est %s (%.0f s)", method, seed,
                     ", ".join(f"{k} {v:g} w{w}" for v, w, k in sub), st,
                     [round(float(x), 3) for x in info["rmse_truth"]], [round(float(x), 3) for x in info["rmse_est"]],
                     time.monotonic() - t1)
            if rest:
                log.warning("hil: %s: %d cell(s) left unflown by that take-off (%s): flying them in another",
                            method, len(rest), ", ".join(f"{sub[i][2]} {sub[i][0]:g} w{sub[i][1]}" for i in rest))
            todo = [todo[i] for i in rest]

    def _restart(self, why: str):
        self.restarts += 1
        log.error("hil: PX4 stopped answering (%s; %s): restarting the SITL (%d/%d)", why,
                  "still running" if self.sitl.running else "process gone", self.restarts, self.args.max_restarts)
        self.be.close()
        self.sitl.stop()
        self.sitl.start(self.args.start_timeout)
        self.be, self.stock = self._backends()

    def _close(self) -> dict:
        """Restore what is pending, stop the SITL; returns the parameters left changed."""
        left = {}
        try:
            if self.be is not None:
                self.be.close()
                if self.be.originals is not None:
                    left = self.be.originals.snapshot()
        finally:
            if self.sitl is not None:
                self.sitl.stop()
        return left

    # -- report ---------------------------------------------------------------------------------
    def _cell(self, m, v, w, k, src):
        xs = [r[f"rmse_{src}"] for r in self.rows
              if (r["method"], r["speed"], r["wind"], r["kind"]) == (m, v, w, k) and r["status"] == "ok"]
        return _mean_std(xs)[0]

    def _report(self, cells, wall, left) -> dict:
        a = self.args
        lines = ["# Table II on PX4 v1.16 SITL (SIH quad-X)", "",
                 f"Position RMSE (m), mean ± std over seeds {a.seeds} of the ok flights, {a.duration:g} s tasks, "
                 f"speed factor {a.speed_factor:g}, state source `{a.state_source}`; baseline `{a.baseline}`, "
                 f"policy `{a.policy}`; stock = PX4's mc_pos_control (stock parameters). "
                 f"Against the truth (SIH) and against PX4's estimate (EKF2).", "",
                 "| kind | speed | wind | " + " | ".join(f"{m} truth" for m in a.methods) + " | "
                 + " | ".join(f"{m} est" for m in a.methods) + " | policy/baseline | stock/policy |",
                 "|" + "---|" * (3 + 2 * len(a.methods) + 2)]
        csv_rows = []
        stock_ratios = []
        for v, w, k in sorted(cells):
            cols, rec = [], {"kind": k, "speed": v, "wind": w}
            for src in ("truth", "est"):
                for m in a.methods:
                    xs = [r[f"rmse_{src}"] for r in self.rows if (r["method"], r["speed"], r["wind"], r["kind"])
                          == (m, v, w, k) and r["status"] == "ok"]
                    mu, sd = _mean_std(xs)
                    bad = [r["status"] for r in self.rows if (r["method"], r["speed"], r["wind"], r["kind"])
                           == (m, v, w, k) and r["status"] != "ok"]
                    cols.append(("—" if mu is None else f"{mu:.3f} ± {sd:.3f}") + (f" ({len(bad)} not ok)" if bad
                                                                                   else ""))
                    rec[f"{m}_{src}"] = mu
            pb = _ratio(rec.get("policy_truth"), rec.get("baseline_truth"))
            sp = _ratio(rec.get("stock_truth"), rec.get("policy_truth"))
            if sp is not None:
                stock_ratios.append(sp)
            cols += ["—" if pb is None else f"{pb:.2f}", "—" if sp is None else f"{sp:.2f}"]
            lines.append(f"| {k} | {v:g} m/s | {w} | " + " | ".join(cols) + " |")
            csv_rows.append(rec)
        head = {}
        for src, suffix in (("truth", ""), ("est", "_est")):
            for v in a.speeds:
                head[f"policy_over_baseline_{v:g}ms{suffix}"] = self._speed_ratio(v, src, a.wind_levels)
            if 2 in a.wind_levels and 4.0 in a.speeds:
                head[f"policy_over_baseline_wind2_4ms{suffix}"] = self._speed_ratio(4.0, src, [2])
        head["stock_over_policy_min"] = min(stock_ratios) if stock_ratios else None
        status = {m: {} for m in a.methods}
        for r in self.rows:
            status[r["method"]][r["status"]] = status[r["method"]].get(r["status"], 0) + 1
        crashes = sum(1 for r in self.rows if r["status"] == "crash")
        aborts = sum(1 for r in self.rows if r["status"].startswith("aborted"))
        lines += ["", f"Flights per method and status: {json.dumps(status)}; SITL restarts: {self.restarts}; "
                      f"wall {wall / 60:.1f} min; parameters left changed: {left or 'none'}.", "",
                  load_line(self.rows), "",
                  "Headline (mean over the cells of a speed of the per-cell policy/baseline ratio of mean RMSE):",
                  "", *(f"- {k}: {_fmtx(v)}" for k, v in head.items())]
        with open(os.path.join(a.out, "table2.md"), "w") as f:
            f.write("\n".join(lines) + "\n")
        with open(os.path.join(a.out, "table2.csv"), "w", newline="") as f:
            wr = csv.DictWriter(f, list(csv_rows[0]) if csv_rows else ["kind"])
            wr.writeheader()
            wr.writerows(csv_rows)
        line = "hil: " + " ".join(f"{k}={_fmtx(v)}" for k, v in head.items()) + \
            f" crashes={crashes} aborts={aborts} restarts={self.restarts} source={a.state_source}"
        summary = {"headline": head, "status": status, "restarts": self.restarts, "wall_s": wall,
                   "params_left_changed": left, "line": line, "args": {k: v for k, v in vars(a).items()}}
        with open(os.path.join(a.out, "summary.json"), "w") as f:
            json.dump(summary, f, indent=1, default=str)
        log.info("hil: wrote table2.md, table2.csv, flights.csv, summary.json to %s\n%s", a.out, "\n".join(lines))
        return summary

    def _speed_ratio(self, v, src, winds) -> Optional[float]:
        rs = []
        for w in winds:
            for k in self.args.kinds:
                r = _ratio(self._cell("policy", v, w, k, src), self._cell("baseline", v, w, k, src))
                if r is not None:
                    rs.append(r)
        return statistics.fmean(rs) if rs else None


def host_load() -> float:
    """The host's 1-minute load average at the end of a take-off (NaN where the OS has none).
    A grid flown beside other work is not the quiet grid its table may be taken for: one 0.5x grid
    flown beside a CI suite and a training lost most of the policy's margin in wind 2 x 4 m/s
    (0.84 against 0.67 flown again quietly); the column makes such a grid visible."""
    try:
        return round(os.getloadavg()[0], 2)
    except (AttributeError, OSError):
        return float("nan")


def load_line(rows) -> str:
    """One line on the host's load over the rows' take-offs (rows of older files have none)."""
    xs = [x for x in (float(r.get("host_load") or "nan") for r in rows) if math.isfinite(x)]
    if not xs:
        return "Host load: not recorded."
    return (f"Host load (1-min average at each take-off's end): min {min(xs):.2f}, "
            f"median {statistics.median(xs):.2f}, max {max(xs):.2f}.")


def _ratio(num, den) -> Optional[float]:
    if num is None or den is None or not den > 0:
        return None
    return num / den


def _fmtx(v) -> str:
    return "nan" if v is None else f"{v:.3f}"


def report_from_csv(a) -> int:
    """``--report``: the table of the rows in ``a.report`` (flights.csv files), the grid (kinds,
    speeds, winds, seeds, methods) being what the rows hold; exit 0 when every cell's last row is ok."""
    rows = {}
    for path in a.report:
        with open(path, newline="") as f:
            for r in csv.DictReader(f):
                r = dict(r, speed=float(r["speed"]), wind=int(r["wind"]), seed=int(r["seed"]),
                         rmse_truth=float(r["rmse_truth"] or "nan"), rmse_est=float(r["rmse_est"] or "nan"))
                rows[(r["method"], r["kind"], r["speed"], r["wind"], r["seed"])] = r
    if not rows:
        raise ValueError(f"no flights in {a.report}")
    rs = list(rows.values())
    a.methods = [m for m in METHODS if any(r["method"] == m for r in rs)]
    a.kinds = [k for k in KINDS if any(r["kind"] == k for r in rs)]
    a.speeds = sorted({r["speed"] for r in rs})
    a.wind_levels = sorted({r["wind"] for r in rs})
    a.seeds = sorted({r["seed"] for r in rs})
    a.state_source = ",".join(sorted({r["state_source"] for r in rs}))
    a.baseline = a.baseline or "(as flown)"
    a.policy = a.policy or "(as flown)"
    h = Hil(a)
    h.rows = rs
    os.makedirs(a.out, exist_ok=True)
    cells = sorted({(r["speed"], r["wind"], r["kind"]) for r in rs})
    summary = h._report(cells, 0.0, {})
    print(summary["line"])
    return 0 if all(r["status"] == "ok" for r in rs) else 1


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m px4_bridge.hil", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog="example:\n  python -m px4_bridge.hil --px4 ~/px4/PX4 --baseline "
                                        "outputs/paper/baseline/artefact.pt --policy outputs/paper/policy/artefact.pt "
                                        "--out outputs/hil")
    where = ap.add_mutually_exclusive_group(required=True)
    where.add_argument("--px4", help="a PX4-Autopilot v1.16 checkout (python -m px4_bridge.sitl checkout): built if "
                                     "needed, a fresh SITL started, restarted if it dies, and stopped at the end")
    where.add_argument("--url", help="fly a vehicle that is already running on this MAVLink URL instead (e.g. "
                                     "udpin:127.0.0.1:14540; no restarts)")
    where.add_argument("--report", nargs="+", metavar="FLIGHTS_CSV",
                       help="fly nothing: write table2.md / table2.csv / summary.json into --out from the flights.csv "
                            "of earlier runs (e.g. cells flown again, or seeds flown separately; per method, kind, "
                            "speed, wind and seed the last file's row wins; give the runs' --duration and "
                            "--speed-factor for the header)")
    ap.add_argument("--baseline", help="the adj_fixed baseline's artefact.pt (required to fly)")
    ap.add_argument("--policy", help="the MetaTune policy's artefact.pt (required to fly)")
    ap.add_argument("--out", default="outputs/hil", help="output folder (default outputs/hil)")
    ap.add_argument("--kinds", nargs="+", default=list(KINDS), choices=KINDS)
    ap.add_argument("--speeds", nargs="+", type=float, default=[2.0, 3.0, 4.0])
    ap.add_argument("--wind-levels", nargs="+", type=int, default=[0, 1, 2], choices=[0, 1, 2])
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    ap.add_argument("--duration", type=float, default=10.0, help="s per task (default 10)")
    ap.add_argument("--cells-per-flight", type=int, default=3, help="tasks per take-off (default 3)")
    ap.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    ap.add_argument("--state-source", default="mocap", choices=("mocap", "gps"),
                    help="what EKF2 fuses (default mocap: SIH truth + mocap-like noise; gps: PX4's own)")
    ap.add_argument("--speed-factor", type=float, default=1.0, help="PX4_SIM_SPEED_FACTOR (lockstep), default 1")
    ap.add_argument("--instance", type=int, default=0, help="PX4 instance (UDP 14540 + i)")
    ap.add_argument("--stock-rate", type=float, default=50.0, help="PX4 stock setpoint rate, Hz (default 50)")
    ap.add_argument("--max-restarts", type=int, default=3, help="SITL restarts allowed (default 3)")
    ap.add_argument("--start-timeout", type=float, default=90.0)
    ap.add_argument("--jobs", type=int, default=2, help="make -j for a build")
    ap.add_argument("--logs", default=None, metavar="DIR", help="save each flight's per-tick log (.npz) here")
    ap.add_argument("--mode", default=None, choices=MODES,
                    help="how the tuned loop flies (default rates): the companion's setpoints (rates, attitude), or "
                         "inside PX4 (onboard: the metatune_onboard module, a build with sitl build --onboard); "
                         "the same as --offboard mode=...")
    ap.add_argument("--offboard", action="append", default=[], metavar="KEY=VALUE",
                    help="an OffboardConfig setting (repeatable; conf/backend/px4.yaml lists them), e.g. settle_s=0.5")
    ap.add_argument("-v", "--verbose", action="store_true")
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if a.verbose else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    for name, v, lo in (("--duration", a.duration, 0.5), ("--speed-factor", a.speed_factor, 0.05)):
        if not (math.isfinite(v) and v >= lo):
            ap.error(f"{name} must be a number >= {lo}, got {v}")
    if a.cells_per_flight < 1 or a.max_restarts < 0:
        ap.error("--cells-per-flight must be >= 1 and --max-restarts >= 0")
    if any(not (0 < v <= 10) for v in a.speeds):
        ap.error(f"--speeds must lie in (0, 10] m/s, got {a.speeds}")
    try:
        a.offboard = dict(parse_setting(x) for x in a.offboard)
        if a.mode is not None:
            if a.offboard.get("mode", a.mode) != a.mode:
                raise ValueError(f"--mode {a.mode} and mode={a.offboard['mode']} disagree")
            a.offboard["mode"] = a.mode
        OffboardConfig.from_kwargs({"state_source": a.state_source, **a.offboard})
    except ValueError as e:
        ap.error(f"--offboard: {e}")
    if a.report:
        try:
            return report_from_csv(a)
        except (OSError, ValueError, KeyError) as e:
            print(f"hil: --report: {e}", file=sys.stderr)
            return 2
    for role in ("baseline", "policy"):
        if not getattr(a, role):
            ap.error(f"--{role} is required to fly (only --report flies nothing)")
    from metatune_torch.artefact import load_artefact
    arts = {}
    for role in ("baseline", "policy"):
        try:
            arts[role] = load_artefact(getattr(a, role), label=f"--{role}")
        except (OSError, ValueError) as e:
            print(f"hil: --{role}: {e}", file=sys.stderr)
            return 2
    torch.set_num_threads(1)
    try:
        return Hil(a).run(arts)
    except KeyboardInterrupt:
        print("hil: interrupted; the flights flown are in flights.csv", file=sys.stderr)
        return 130
    except RuntimeError as e:
        print(f"{e}; the flights flown are in flights.csv", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())

"""How old the companion's estimate is when PX4 takes up the command made from it, per flight.

Matches each rate setpoint the bridge sent (``sp`` in its per-tick log, ``python -m px4_bridge.hil
--logs``) with the ``vehicle_rates_setpoint`` PX4 published on receiving it (its ulog; PX4 logs that
topic at every message with ``SDLOG_PROFILE`` bit 2, high rate: start the SITL with
``PX4_PARAM_SDLOG_PROFILE=7`` in the environment). Values match bit for bit (PX4 keeps the float32
the message carried), so the pairing needs no clock sync. All times are PX4's (vehicle time):

* ``up``    tick start − the estimate's sample time (what the bridge extrapolates over),
* ``down``  PX4's receipt − tick start (the companion's compute and the MAVLink hop),
* ``total`` PX4's receipt − the estimate's sample time.

PX4's rate loop then applies the setpoint at its next gyro sample (≤ one rate-loop period later),
which the training model holds as it does (``px4_rate_loop``); that part is not in these figures.

    python benchmarks/px4_loop_delay.py --logs <hil --logs dir> --ulogs <PX4>/build/px4_sitl_sih/rootfs/log

prints per log file and over all: ``loop_delay: files=<n> matched=<frac> up_ms=p5/p50/p95
down_ms=... total_ms=...``. Needs ``pyulog`` (``pip install -e ".[ulog]"``).
"""
from __future__ import annotations

import argparse
import glob
import logging
import os
import re
import sys

import numpy as np

log = logging.getLogger("px4_loop_delay")


def ulog_setpoints(paths) -> dict:
    """``{(roll, pitch, yaw, thrust) as float32 bytes: [timestamp s, ...]}`` over the given ulogs."""
    from pyulog import ULog
    table = {}
    for path in paths:
        try:
            ul = ULog(path, ["vehicle_rates_setpoint"])
        except Exception as e:  # a log cut off by a SITL stop is still partly readable; skip what is not
            log.warning("%s: not readable (%s)", path, e)
            continue
        for d in ul.data_list:
            f = d.data
            key = np.stack([f["roll"], f["pitch"], f["yaw"], -f["thrust_body[2]"]], -1).astype(np.float32)
            for k, t in zip(key, f["timestamp"]):
                table.setdefault(k.tobytes(), []).append(t * 1e-6)
    return table


def delays(npz_path: str, table: dict) -> tuple:
    """``(up, down, total)`` s over the ticks of one bridge log that PX4's log holds, and the count sent."""
    with np.load(npz_path, allow_pickle=False) as z:
        if "sp" not in z.files or "t_tick" not in z.files:
            raise ValueError(f"{npz_path}: no 'sp' array (flown before the bridge logged its setpoints)")
        sp, ts, tt = z["sp"], z["t_sample"], z["t_tick"]
    up, down, total, n = [], [], [], 0
    for b in range(sp.shape[0]):
        for k in np.flatnonzero(np.isfinite(sp[b]).all(-1)):
            n += 1
            hits = table.get(sp[b, k].astype(np.float32).tobytes())
            if not hits:
                continue
            t_est, t_tick = ts[b, k, 0], tt[b, k]
            t_px4 = min(hits, key=lambda t: abs(t - t_tick))   # the same value twice: the receipt nearest the tick
            up.append(t_tick - t_est)
            down.append(t_px4 - t_tick)
            total.append(t_px4 - t_est)
    return np.asarray(up), np.asarray(down), np.asarray(total), n


def pct(a) -> str:
    return "/".join(f"{x * 1e3:.1f}" for x in np.percentile(a, [5, 50, 95])) if len(a) else "nan"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    ap.add_argument("--logs", required=True, help="the bridge's per-tick logs (a folder of .npz or files)",
                    nargs="+")
    ap.add_argument("--ulogs", required=True, nargs="+", help="PX4's ulogs (folders searched recursively, or files)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    # flight2 before flight10: the per-flight lines read in the order the grid flew them
    natural = lambda p: [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", p)]  # noqa: E731
    expand = lambda xs, ext: sorted((p for x in xs for p in (glob.glob(os.path.join(x, "**", "*" + ext),  # noqa: E731
                                                                       recursive=True) if os.path.isdir(x) else [x])),
                                    key=natural)
    npzs, ulogs = expand(args.logs, ".npz"), expand(args.ulogs, ".ulg")
    if not npzs or not ulogs:
        print(f"px4_loop_delay: no {'bridge log (.npz)' if not npzs else 'ulog (.ulg)'} found", file=sys.stderr)
        return 2
    try:
        table = ulog_setpoints(ulogs)
    except ImportError:
        print('px4_loop_delay: needs pyulog (pip install -e ".[ulog]")', file=sys.stderr)
        return 2
    allv = [[], [], []]
    sent = matched = 0
    for p in npzs:
        try:
            up, down, total, n = delays(p, table)
        except ValueError as e:
            print(f"px4_loop_delay: {e}", file=sys.stderr)
            return 2
        sent, matched = sent + n, matched + len(total)
        for a, v in zip(allv, (up, down, total)):
            a.extend(v)
        log.info("%s: %d of %d setpoints found in PX4's log; up %s down %s total %s ms (p5/p50/p95)",
                 os.path.basename(p), len(total), n, pct(up), pct(down), pct(total))
    print(f"loop_delay: files={len(npzs)} matched={matched / max(sent, 1):.3f} up_ms={pct(allv[0])} "
          f"down_ms={pct(allv[1])} total_ms={pct(allv[2])}")
    return 0 if matched else 1


if __name__ == "__main__":
    sys.exit(main())

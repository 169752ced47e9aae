"""Onboard mode against companion mode, per cell, from two ``python -m px4_bridge.hil`` runs.

    python benchmarks/onboard_vs_companion.py --companion <hil out>/flights.csv \
        --onboard <hil out>/flights.csv [--onboard-trained <hil out>/flights.csv] [--out table.md]

Each run is the same grid flown by ``hil`` with ``--mode rates`` (the loop on the companion)
and ``--mode onboard`` (the loop inside PX4, the metatune_onboard module). Prints a Markdown
table: per cell (kind, speed, wind) and method, the mean RMSE over the seeds against SIH's
truth and against PX4's estimate in each mode, and the flights' statuses; then per mode the
headline policy/baseline ratios (``hil``'s own summary) and the worst late-tick fraction and
the host's load. ``--onboard-trained`` adds a third run (onboard, artefacts trained for onboard).
"""
from __future__ import annotations

import argparse
import csv
import logging
import math
import sys
from collections import defaultdict

log = logging.getLogger("onboard_vs_companion")


def _rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _cells(rows):
    """``(kind, speed, wind) -> method -> {'truth': [..], 'est': [..], 'status': [..]}``."""
    out = defaultdict(lambda: defaultdict(lambda: {"truth": [], "est": [], "status": []}))
    for r in rows:
        c = out[(r["kind"], float(r["speed"]), int(r["wind"]))][r["method"]]
        c["status"].append(r["status"])
        if r["status"] == "ok":
            c["truth"].append(float(r["rmse_truth"]))
            c["est"].append(float(r["rmse_est"]))
    return out


def _mean(x):
    return sum(x) / len(x) if x else float("nan")


def _f(v):
    return "—" if not math.isfinite(v) else f"{v:.3f}"


def headline(cells, speeds=(2.0, 3.0, 4.0)) -> dict:
    """hil's headline: per speed, the mean over its cells of policy/baseline mean RMSE (truth);
    ``w2_4`` the wind-level-2 cells at 4 m/s."""
    out = {}
    for name, pick in [(f"{v:g}", lambda c, v=v: c[1] == v) for v in speeds] + [("w2_4", lambda c: c[1] == 4.0
                                                                                   and c[2] == 2)]:
        ratios = [_mean(m["policy"]["truth"]) / _mean(m["baseline"]["truth"]) for c, m in cells.items()
                  if pick(c) and m["policy"]["truth"] and m["baseline"]["truth"]]
        out[name] = _mean(ratios)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--companion", required=True, help="flights.csv of the --mode rates run")
    ap.add_argument("--onboard", required=True, help="flights.csv of the --mode onboard run (same artefacts)")
    ap.add_argument("--onboard-trained", default=None, help="flights.csv of an onboard run with onboard-trained "
                                                             "artefacts")
    ap.add_argument("--out", default=None, help="also write the table here")
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    runs = [("companion", a.companion), ("onboard", a.onboard)]
    if a.onboard_trained:
        runs.append(("onboard, trained onboard", a.onboard_trained))
    try:
        data = [(name, _rows(p)) for name, p in runs]
    except (OSError, KeyError, ValueError) as e:
        log.error("onboard_vs_companion: %s", e)
        return 2
    cells = [(name, _cells(rows)) for name, rows in data]
    keys = sorted(set().union(*[set(c) for _, c in cells]), key=lambda k: (k[1], k[2], k[0]))
    head = "| kind | speed | wind | method | " + " | ".join(f"{n} truth | {n} est" for n, _ in cells) + " |"
    lines = [head, "|" + "---|" * (4 + 2 * len(cells))]
    for k in keys:
        for method in ("baseline", "policy"):
            vals = []
            for _, c in cells:
                m = c.get(k, {}).get(method)
                vals += ["—", "—"] if m is None else [_f(_mean(m["truth"])), _f(_mean(m["est"]))]
            lines.append(f"| {k[0]} | {k[1]:g} m/s | {k[2]} | {method} | " + " | ".join(vals) + " |")
    lines.append("")
    for (name, rows), (_, c) in zip(data, cells):
        st = defaultdict(int)
        for r in rows:
            st[r["status"]] += 1
        late = [float(r["late_frac"]) for r in rows if r.get("late_frac")]
        load = [float(r["host_load"]) for r in rows if r.get("host_load")]
        h = headline(c)
        mean = {m: _mean([_mean(v[m]["truth"]) for v in c.values() if v[m]["truth"]]) for m in ("baseline", "policy")}
        lines.append(f"- {name}: {len(rows)} flights {dict(st)}; mean RMSE over the cells (truth) baseline "
                     f"{mean['baseline']:.4f} m, policy {mean['policy']:.4f} m; policy/baseline (truth) "
                     + ", ".join(f"{k} m/s {v:.2f}" if k != "w2_4" else f"wind 2 x 4 m/s {v:.2f}" for k, v in h.items())
                     + (f"; late ticks max {max(late):.3f}" if late else "")
                     + (f"; host load {min(load):.1f}-{max(load):.1f}" if load else ""))
    text = "\n".join(lines)
    print(text)
    if a.out:
        with open(a.out, "w") as f:
            f.write(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())

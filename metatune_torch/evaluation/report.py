"""Outputs of an evaluation grid: the Table II analogue (Markdown, CSV), error plots, JSON.

Files written by :func:`write_report` into ``out_dir``:

``table2.md``       rows speed × wind level, columns kind × method, ``mean ± std`` RMSE (m),
                    ``crash`` where every flight of the cell crashed, ``(k/n crash)`` where
                    some did; the lower mean per (row, kind) in bold (a method with no
                    surviving flight is never bold).
``table2.csv``      the same aggregates in long form, one row per (cell, method).
``flights.csv``     every flight: cell, seed, method, crashed, crash tick, RMSE.
``error_<kind>.png``  x/y/z position error (m, world NED) vs time (s), baseline vs policy, at
                    the fastest speed and strongest wind of the grid, first seed (paper Fig. 5).
``summary.json``    grid, labels, wind levels, per-cell aggregates, every flight, headline numbers.
"""
from __future__ import annotations

import csv
import json
import math
import os
from dataclasses import asdict
from typing import Dict

from .grid import METHODS, WIND_LABELS, WIND_LEVELS, CellStats, GridResult, aggregate, headline

KIND_TITLES = {"circle_2d": "2D Circle", "circle_3d": "3D Circle", "figure8": "Figure-8",
               "double_eight": "Double-eight", "min_snap": "Min-snap"}


def _fmt(st: CellStats) -> str:
    if st.mean is None:
        return "crash"
    s = f"{st.mean:.4f} ± {st.std:.4f}"
    return s + (f" ({st.n_crashed}/{st.n_flights} crash)" if st.n_crashed else "")


def markdown_table(res: GridResult, cells: Dict[tuple, CellStats]) -> str:
    methods = [m for m in METHODS if m in res.labels]
    spec = res.spec
    head = ["Vel.", "Wind"] + [f"{KIND_TITLES.get(k, k)} {m}" for k in spec.kinds for m in methods]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for s in spec.speeds:
        for w in spec.wind_levels:
            row = [f"{s:g} m/s", WIND_LABELS[w]]
            for k in spec.kinds:
                stats = [cells[(s, w, k, m)] for m in methods]
                means = [st.mean for st in stats if st.mean is not None]
                best = min(means) if len(methods) > 1 and means and means.count(min(means)) == 1 else None
                for st in stats:
                    txt = _fmt(st)
                    row.append(f"**{txt}**" if best is not None and st.mean == best else txt)
            lines.append("| " + " | ".join(row) + " |")
    legend = "; ".join(f"{m} = {res.labels[m]}" for m in methods)
    return ("Position RMSE (m), mean ± std over seeds " + str(list(spec.seeds)) + f", {spec.duration:g} s flights, "
            f"backend {res.backend}; {legend}\n\n" + "\n".join(lines) + "\n")


def write_csvs(res: GridResult, cells: Dict[tuple, CellStats], out_dir: str):
    with open(os.path.join(out_dir, "table2.csv"), "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["speed_mps", "wind_level", "kind", "method", "label", "n_flights", "n_crashed",
                    "rmse_mean_m", "rmse_std_m"])
        for (s, lvl, k, m), st in cells.items():
            w.writerow([s, lvl, k, m, res.labels[m], st.n_flights, st.n_crashed,
                        "" if st.mean is None else f"{st.mean:.6f}", "" if st.std is None else f"{st.std:.6f}"])
    with open(os.path.join(out_dir, "flights.csv"), "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["speed_mps", "wind_level", "kind", "seed", "method", "crashed", "crash_step", "rmse_m", "rmse_est_m"])
        for fl in res.flights:
            w.writerow([fl.speed, fl.wind_level, fl.kind, fl.seed, fl.method, int(fl.crashed), fl.crash_step,
                        "" if fl.rmse is None else f"{fl.rmse:.6f}", "" if fl.rmse_est is None else f"{fl.rmse_est:.6f}"])


def plot_errors(res: GridResult, out_dir: str) -> list:
    """One PNG per kind: x, y, z error vs time for each method (crashed flights end at the crash)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    speed, level = res.trace_cell
    for kind in res.spec.kinds:
        fig, axes = plt.subplots(3, 1, sharex=True, figsize=(7, 6))
        for m, style in zip(METHODS, ("-", "--")):
            tr = res.traces.get((kind, m))
            if tr is None:
                continue
            n = tr["crash_step"] + 1 if tr["crashed"] else len(tr["t"])
            label = res.labels[m] + (" (crashed)" if tr["crashed"] else "")
            for a, ax in enumerate(axes):
                ax.plot(tr["t"][:n].numpy(), tr["err"][:n, a].numpy(), style, lw=1.2, label=label)
                if tr["crashed"]:
                    ax.plot(tr["t"][n - 1].item(), tr["err"][n - 1, a].item(), "kx")
        for a, ax in enumerate(axes):
            ax.set_ylabel(f"e_{'xyz'[a]} [m]")
            ax.grid(alpha=0.3)
            ax.axhline(0.0, color="k", lw=0.5)
        axes[-1].set_xlabel("t [s]")
        axes[0].legend(fontsize=8, loc="upper right")
        fig.suptitle(f"{KIND_TITLES.get(kind, kind)}: position error (world NED), {speed:g} m/s, "
                     f"wind level {level}, seed {res.spec.seeds[0]}, backend {res.backend}", fontsize=9)
        fig.tight_layout()
        path = os.path.join(out_dir, f"error_{kind}.png")
        fig.savefig(path, dpi=100)
        plt.close(fig)
        paths.append(path)
    return paths


def _num(v):
    return None if isinstance(v, float) and not math.isfinite(v) else v


def final_line(backend: str, head: dict) -> str:
    fmt = lambda v: "nan" if isinstance(v, float) and not math.isfinite(v) else (f"{v:.4f}" if isinstance(v, float) else str(v))  # noqa: E731
    return (f"eval: backend={backend} mean_rmse_baseline={fmt(head['mean_rmse_baseline'])} "
            f"mean_rmse_policy={fmt(head['mean_rmse_policy'])} crashes_baseline={head['crashes_baseline']} "
            f"crashes_policy={head['crashes_policy']} rmse_4ms_rel_change={fmt(head['rmse_4ms_rel_change'])}")


def write_report(res: GridResult, out_dir: str, plots: bool = True, extra: dict = None) -> dict:
    """Write every file of the module docstring; returns the summary (also in summary.json)."""
    os.makedirs(out_dir, exist_ok=True)
    cells = aggregate(res.flights)
    table = markdown_table(res, cells)
    with open(os.path.join(out_dir, "table2.md"), "w") as f:
        f.write(table)
    write_csvs(res, cells, out_dir)
    pngs = plot_errors(res, out_dir) if plots else []
    head = headline(res.flights)
    summary = {
        "backend": res.backend, "labels": res.labels, "grid": asdict(res.spec),
        "wind_levels": {str(k): asdict(WIND_LEVELS[k]) for k in res.spec.wind_levels},
        "headline": {k: _num(v) for k, v in head.items()},
        "cells": [{k: _num(v) for k, v in asdict(st).items()} for st in cells.values()],
        "flights": [asdict(fl) for fl in res.flights],
        "files": ["table2.md", "table2.csv", "flights.csv", "summary.json"] + [os.path.basename(p) for p in pngs],
        "final_line": final_line(res.backend, head), "table_markdown": table,
    }
    if extra:
        summary.update(extra)
    with open(os.path.join(out_dir, "summary.json"), "w") as f:
        json.dump(summary, f, indent=2, default=str)
    return summary

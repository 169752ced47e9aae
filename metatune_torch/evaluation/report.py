"""Outputs of an evaluation grid: the Table II analogue (Markdown, CSV), error plots, JSON.

Files written by :func:`write_report` into ``out_dir``:

``table2.md``       rows speed × wind level, columns kind × method, ``mean ± std`` RMSE (m),
                    ``crash`` where every flight of the cell crashed, ``(k/n crash)`` where
                    some did, ``aborted`` / ``(k/n aborted)`` likewise for aborted flights;
                    the lower mean per (row, kind) in bold (a method with no surviving flight
                    is never bold); a note under the table if the grid stopped early.
``table2.csv``      the same aggregates in long form, one row per (cell, method).
``flights.csv``     every flight: cell, seed, method, status (ok | crash | aborted:<reason>),
                    crashed, crash tick, RMSE.
``error_<kind>.png``  x/y/z position error (m, world NED) vs time (s), baseline vs policy, at
                    the fastest speed and strongest wind of the grid, first seed (paper Fig. 5).
``gains_<kind>.png``  the policy's 18 gains vs time on that same flight (where the backend
                    logged them).
``summary.json``    grid, labels, wind levels, per-cell aggregates, every flight (with its
                    status), headline numbers, ``halted`` (why the grid stopped early, or null).

The final line: ``eval: backend=<b> mean_rmse_baseline=<m> mean_rmse_policy=<m>
crashes_baseline=<n> crashes_policy=<n> rmse_2ms_rel_change=<x> rmse_3ms_rel_change=<x>
rmse_4ms_rel_change=<x>`` (``grid.headline``: policy / baseline − 1 of the paired mean RMSE at
2, 3, 4 m/s; nan where the grid has no such speed).
"""
from __future__ import annotations

import csv
import json
import math
import os
from dataclasses import asdict
from typing import Dict

from ..gains import GAIN_NAMES
from .grid import HEADLINE_SPEEDS, METHODS, WIND_LABELS, WIND_LEVELS, CellStats, GridResult, aggregate, headline

KIND_TITLES = {"circle_2d": "2D Circle", "circle_3d": "3D Circle", "figure8": "Figure-8",
               "double_eight": "Double-eight", "min_snap": "Min-snap"}


def _fmt(st: CellStats) -> str:
    if st.mean is None:
        if st.n_crashed and not st.n_aborted:
            return "crash"
        if st.n_aborted and not st.n_crashed:
            return "aborted"
        return f"crash {st.n_crashed}/{st.n_flights}, aborted {st.n_aborted}/{st.n_flights}"
    s = f"{st.mean:.4f} ± {st.std:.4f}"
    notes = [f"{n}/{st.n_flights} {what}" for n, what in ((st.n_crashed, "crash"), (st.n_aborted, "aborted")) if n]
    return s + (f" ({', '.join(notes)})" if notes else "")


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
    note = ""
    n_ab = sum(f.aborted for f in res.flights)
    if n_ab:
        note = (f"\n{n_ab} of {len(res.flights)} flights aborted (not the controller's doing: see the status "
                "column of flights.csv); they are neither averaged nor counted as crashes.\n")
    if res.halted:
        note += f"\nThe grid stopped early: {res.halted}.\n"
    return ("Position RMSE (m), mean ± std over seeds " + str(list(spec.seeds)) + f", {spec.duration:g} s flights, "
            f"backend {res.backend}; {legend}\n\n" + "\n".join(lines) + "\n" + note)


def write_csvs(res: GridResult, cells: Dict[tuple, CellStats], out_dir: str):
    with open(os.path.join(out_dir, "table2.csv"), "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["speed_mps", "wind_level", "kind", "method", "label", "n_flights", "n_crashed", "n_aborted",
                    "rmse_mean_m", "rmse_std_m"])
        for (s, lvl, k, m), st in cells.items():
            w.writerow([s, lvl, k, m, res.labels[m], st.n_flights, st.n_crashed, st.n_aborted,
                        "" if st.mean is None else f"{st.mean:.6f}", "" if st.std is None else f"{st.std:.6f}"])
    with open(os.path.join(out_dir, "flights.csv"), "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["speed_mps", "wind_level", "kind", "seed", "method", "status", "crashed", "crash_step", "rmse_m",
                    "rmse_est_m"])
        for fl in res.flights:
            w.writerow([fl.speed, fl.wind_level, fl.kind, fl.seed, fl.method, fl.status, int(fl.crashed), fl.crash_step,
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
            st = tr.get("status", "crash" if tr["crashed"] else "ok")
            label = res.labels[m] + ("" if st == "ok" else (" (crashed)" if st == "crash" else f" ({st})"))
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


def plot_gains(res: GridResult, out_dir: str, method: str = "policy") -> list:
    """One PNG per kind: the 18 gains ``method`` used vs time on its traced flight (the one of
    ``error_<kind>.png``), where the backend logged them; a crashed flight ends at the crash."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    speed, level = res.trace_cell
    for kind in res.spec.kinds:
        tr = res.traces.get((kind, method))
        if tr is None or tr.get("gains") is None:
            continue
        g, t = tr["gains"], tr["t"]
        n = tr["crash_step"] + 1 if tr["crashed"] else len(t)
        n = min(n, g.shape[0], len(t))
        fig, axes = plt.subplots(6, 3, sharex=True, figsize=(10, 11))
        for i, ax in enumerate(axes.flat):
            ax.plot(t[:n].numpy(), g[:n, i].numpy(), lw=1.2)
            ax.set_title(GAIN_NAMES[i], fontsize=8)
            ax.tick_params(labelsize=7)
            ax.grid(alpha=0.3)
        for ax in axes[-1]:
            ax.set_xlabel("t [s]", fontsize=8)
        status = "" if tr.get("status", "ok") == "ok" else f" ({tr['status']})"
        fig.suptitle(f"{KIND_TITLES.get(kind, kind)}: gains of {res.labels.get(method, method)}{status}, "
                     f"{speed:g} m/s, wind level {level}, seed {res.spec.seeds[0]}, backend {res.backend}", fontsize=9)
        fig.tight_layout()
        path = os.path.join(out_dir, f"gains_{kind}.png")
        fig.savefig(path, dpi=90)
        plt.close(fig)
        paths.append(path)
    return paths


def _num(v):
    return None if isinstance(v, float) and not math.isfinite(v) else v


def final_line(backend: str, head: dict) -> str:
    fmt = lambda v: "nan" if isinstance(v, float) and not math.isfinite(v) else (f"{v:.4f}" if isinstance(v, float) else str(v))  # noqa: E731
    rel = " ".join(f"rmse_{s:g}ms_rel_change={fmt(head.get(f'rmse_{s:g}ms_rel_change', float('nan')))}"
                   for s in HEADLINE_SPEEDS)
    return (f"eval: backend={backend} mean_rmse_baseline={fmt(head['mean_rmse_baseline'])} "
            f"mean_rmse_policy={fmt(head['mean_rmse_policy'])} crashes_baseline={head['crashes_baseline']} "
            f"crashes_policy={head['crashes_policy']} {rel}")


def _status_counts(res: GridResult) -> dict:
    out = {}
    for f in res.flights:
        out.setdefault(f.method, {}).setdefault(f.status, 0)
        out[f.method][f.status] += 1
    return out


def write_report(res: GridResult, out_dir: str, plots: bool = True, extra: dict = None) -> dict:
    """Write every file of the module docstring; returns the summary (also in summary.json)."""
    os.makedirs(out_dir, exist_ok=True)
    cells = aggregate(res.flights)
    table = markdown_table(res, cells)
    with open(os.path.join(out_dir, "table2.md"), "w") as f:
        f.write(table)
    write_csvs(res, cells, out_dir)
    pngs = (plot_errors(res, out_dir) + plot_gains(res, out_dir)) if plots else []
    head = headline(res.flights)
    summary = {
        "backend": res.backend, "labels": res.labels, "grid": asdict(res.spec),
        "wind_levels": {str(k): asdict(WIND_LEVELS[k]) for k in res.spec.wind_levels},
        "headline": {k: _num(v) for k, v in head.items()},
        "cells": [{k: _num(v) for k, v in asdict(st).items()} for st in cells.values()],
        "flights": [asdict(fl) for fl in res.flights],
        "status_counts": _status_counts(res), "halted": res.halted,
        "files": ["table2.md", "table2.csv", "flights.csv", "summary.json"] + [os.path.basename(p) for p in pngs],
        "final_line": final_line(res.backend, head), "table_markdown": table,
    }
    if extra:
        summary.update(extra)
    with open(os.path.join(out_dir, "summary.json"), "w") as f:
        json.dump(summary, f, indent=2, default=str)
    return summary

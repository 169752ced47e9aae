"""Replay a logged PX4 flight on the training model: does the model fly like PX4 did?

Input: one flight's per-tick log as ``px4_bridge.flightlog.save_flight`` writes it
(``benchmarks/px4_vs_stock.py --logs DIR``, ``python -m px4_bridge.hil --logs``): a ``.npz`` of
plain arrays, read with ``numpy.load(allow_pickle=False)`` and validated (:func:`load_flight_log`).
Per task ``b`` of the flight (one evaluation-grid cell, labelled ``"<kind> <speed>"``), at each
control tick ``k`` (period ``t[1] − t[0]``): the reference ``pos_ref`` (m, world NED), the
position flown ``pos`` (SIH's ground truth where PX4 sent it, else PX4's estimate) and
``pos_est``, the gains flown ``gains`` (B, N, 18), the companion's command ``u`` and its ESO
state ``xh`` (after the tick's update, from which ``u`` was computed).

The replay (:func:`replay`) rebuilds each task's full reference from its cell label
(``grid.cell_tasks``, the references ``px4_vs_stock`` flew; checked against the logged
``pos_ref``), starts the training model from the logged first tick (plant at the logged
position with the ESO's velocity, attitude, rate and wrench, its delay line at rest; the ESO
at the logged ``xh``, so the model's first command is the logged one) and flies the logged
gains as a per-tick schedule, with or without PX4's rate loop in the plant
(``px4_rate_loop``). It reports, against the same reference, the RMS position error of the
model's flight and of the logged one and their ratio model / PX4, as ``test_eval_plant.py``
does for the evaluation plant: a ratio near 1 says the model tracks as well or as badly as
the vehicle did.

What the log does not hold is taken from the model's defaults: the controller's limits and the
ESO settings (``ClosedLoop.default``: the flown artefact's ``loop`` settings are not in the
log), the vehicle's nominal plant (SIH quad-X), the task's sensor noise and, with the rate
loop, the estimate delays and gyro noise drawn from the ``PX4RateLoop`` (seeded); SIH has no
wind, so none is applied unless the log holds ``dist``. PX4's rate gain is set from the first
tick's ``k_Ω`` (the bridge's for fixed gains; for a policy the bridge sets it from its output at
the flight's first estimate).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Optional, Union

import numpy as np
import torch

from .. import layout as L
from ..closed_loop import ClosedLoop, Rollout
from ..dynamics import fill_delay_line, plant_parameters
from ..px4_rate_loop import PX4RateLoop, px4_tasks
from ..rollout import rollout
from ..tasks import FLYABLE, SensorNoise
from ..vehicles import SIH_QUADX, VehicleParams
from .grid import GRID_REACH, cell_tasks

REQUIRED = ("t", "pos", "pos_ref", "gains", "xh", "cells")


def load_flight_log(path: str) -> dict:
    """The arrays of one flight log (``.npz``, no pickles), checked: the required ones present,
    shapes consistent, at least 2 ticks. ValueError naming the file and the field."""
    try:
        with np.load(path, allow_pickle=False) as z:
            log = {k: z[k] for k in z.files}
    except (OSError, ValueError) as e:
        raise ValueError(f"{path}: not a readable flight log (.npz without pickles): {e}") from None
    missing = [k for k in REQUIRED if k not in log]
    if missing:
        raise ValueError(f"{path}: flight log lacks {missing} (written by px4_bridge.flightlog.save_flight)")
    t, pos = log["t"], log["pos"]
    if t.ndim != 1 or t.shape[0] < 2 or pos.ndim != 3 or pos.shape[1:] != (t.shape[0], 3):
        raise ValueError(f"{path}: t must be (N,) with N >= 2 and pos (B, N, 3), got {t.shape} and {pos.shape}")
    B, N = pos.shape[:2]
    for name, width in (("pos_ref", 3), ("pos_est", 3), ("gains", L.GAIN_DIM), ("xh", L.XH_DIM), ("u", L.U_DIM),
                        ("dist", L.DIST_DIM)):
        if name in log and log[name].shape != (B, N, width):
            raise ValueError(f"{path}: {name} must have shape ({B}, {N}, {width}), got {log[name].shape}")
    if log["cells"].shape != (B,):
        raise ValueError(f"{path}: cells must hold one label per task ({B}), got shape {log['cells'].shape}")
    dt = float(t[1] - t[0])
    if not (math.isfinite(dt) and dt > 0 and np.allclose(np.diff(t), dt, rtol=0, atol=1e-9)):
        raise ValueError(f"{path}: t must be evenly spaced (the control period), got steps {np.unique(np.diff(t))}")
    return log


def _cell(label: str) -> tuple:
    """``"circle_2d 3"`` / ``"circle_2d 4 wind2"`` -> ``(speed m/s, wind level, kind)``."""
    parts = str(label).split()
    try:
        kind, speed = parts[0], float(parts[1])
        level = int(parts[2][4:]) if len(parts) > 2 and parts[2].startswith("wind") else 0
        if len(parts) > 3 or (len(parts) == 3 and not parts[2].startswith("wind")):
            raise ValueError
    except (IndexError, ValueError):
        raise ValueError(f"flight log cell label must be '<kind> <speed>[ wind<level>]', got {label!r}") from None
    return speed, level, kind


@dataclass
class ReplayResult:
    """One flight replayed: per task (B,) RMS position error against the reference, m, of the
    model (``rmse_model``) and of the logged flight (``rmse_px4``: ``pos``, truth where logged;
    ``rmse_px4_est``: PX4's estimate), ``ratio = rmse_model / rmse_px4``; the model's rollout,
    its first command's gap to the logged one (``u0_gap``, max |Δu|) and the tasks replayed
    (``index``: their rows in the log, ``cells``: their labels)."""

    index: tuple
    cells: tuple
    rmse_model: torch.Tensor
    rmse_px4: torch.Tensor
    rmse_px4_est: torch.Tensor
    ratio: torch.Tensor
    u0_gap: float
    rollout: Rollout
    ticks: int


def replay(log: Union[str, dict], px4: Optional[PX4RateLoop] = None, vehicle: VehicleParams = SIH_QUADX,
           noise: SensorNoise = SensorNoise(), seed: int = 0, tasks_ok: Optional[list] = None) -> ReplayResult:
    """Fly the logged flight ``log`` (a path or :func:`load_flight_log`'s dict) on the training
    model (``px4``: with PX4's rate loop; None: the torque acts directly) and compare (module
    docstring). Only tasks flown to their end (finite log) are replayed; ``tasks_ok`` picks
    a subset by index."""
    if isinstance(log, str):
        log = load_flight_log(log)
    t = log["t"]
    dt, N = float(t[1] - t[0]), int(t.shape[0])
    f64 = lambda a: torch.as_tensor(np.asarray(a, dtype=np.float64))  # noqa: E731
    pos, pos_ref, gains, xh = f64(log["pos"]), f64(log["pos_ref"]), f64(log["gains"]), f64(log["xh"])
    pos_est = f64(log["pos_est"]) if "pos_est" in log else pos
    flown = [b for b in range(pos.shape[0]) if bool(torch.isfinite(pos[b]).all() & torch.isfinite(gains[b]).all()
                                                    & torch.isfinite(xh[b]).all())]
    if tasks_ok is not None:
        flown = [b for b in flown if b in set(tasks_ok)]
    if not flown:
        raise ValueError("flight log: no task was flown to its end (every one has non-finite ticks)")
    idx = torch.tensor(flown)
    pos, pos_ref, gains, xh, pos_est = pos[idx], pos_ref[idx], gains[idx], xh[idx], pos_est[idx]
    cells = tuple(str(log["cells"][b]) for b in flown)
    # the grid's size rule, or for a log flown before the wind reserve (2026-12-20) the calm one:
    # whichever rebuilds the logged reference
    for reach in (GRID_REACH, FLYABLE):
        tasks = cell_tasks([_cell(c) for c in cells], [seed], N, dt, noise=noise, vehicle=vehicle, reach=reach)
        gap = (tasks.ref[..., L.R_P] - pos_ref).abs().max().item()
        if gap <= 1e-6:
            break
    else:
        raise ValueError(f"flight log: the reference of cells {list(cells)} rebuilt here is {gap:.3g} m off the "
                         "logged pos_ref (not a px4_vs_stock grid flight, or another trajectory definition)")
    B = len(flown)
    # the plant where the vehicle was: logged position, the ESO's velocity, attitude, rate, wrench
    xh0 = xh[:, 0]
    par = plant_parameters(vehicle, dt, B, delay_steps=1, dtype=torch.float64)
    x0 = torch.cat((pos[:, 0], xh0[:, L.XH_V], xh0[:, L.XH_R], xh0[:, L.XH_W], xh0[:, L.XH_U],
                    xh0.new_zeros(B, L.X_BUF.stop - L.X_BUF.start), par), dim=-1)
    tasks = replace(tasks, x0=fill_delay_line(x0), xh0=xh0.clone())
    if "dist" in log:
        tasks = replace(tasks, dist=f64(log["dist"])[idx])
    if px4 is not None:
        tasks = px4_tasks(tasks, px4, seed=seed)
    loop = ClosedLoop.default(vehicle, dt, px4_rate_loop=px4)
    ro = rollout(loop, gains, *tasks.inputs())
    u0_gap = float((ro.u[:, 0] - f64(log["u"])[idx][:, 0]).abs().max()) if "u" in log else float("nan")
    err = lambda p: (p - pos_ref).pow(2).sum(-1).mean(-1).sqrt()  # noqa: E731
    model = ro.position_rmse(tasks.ref)
    flown_rmse = err(pos)
    return ReplayResult(index=tuple(flown), cells=cells, rmse_model=model, rmse_px4=flown_rmse,
                        rmse_px4_est=err(pos_est),
                        ratio=model / flown_rmse, u0_gap=u0_gap, rollout=ro, ticks=N)


def plot_replay(res: ReplayResult, log: dict, path: str, title: str = "") -> str:
    """One PNG: per replayed task, the position error norm (m) vs time of the flight PX4 flew
    (against its truth, and its estimate) and of the model's replay, each with its RMSE."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = np.asarray(log["t"], dtype=np.float64)
    ref = np.asarray(log["pos_ref"], dtype=np.float64)[list(res.index)]
    pos = np.asarray(log["pos"], dtype=np.float64)[list(res.index)]
    est = np.asarray(log.get("pos_est", log["pos"]), dtype=np.float64)[list(res.index)]
    model = res.rollout.x[:, :-1, L.X_P].detach().numpy()
    n = len(res.index)
    fig, axes = plt.subplots(n, 1, sharex=True, figsize=(7, 1.9 * n + 0.6), squeeze=False)
    for b, ax in enumerate(axes[:, 0]):
        for p, style, name, r in ((pos, "-", "PX4 (truth)", res.rmse_px4[b]),
                                  (est, ":", "PX4 (its estimate)", res.rmse_px4_est[b]),
                                  (model, "--", "model replay", res.rmse_model[b])):
            ax.plot(t, np.linalg.norm(p[b] - ref[b], axis=-1), style, lw=1.1, label=f"{name}, RMSE {float(r):.3f} m")
        ax.set_ylabel("|e| [m]")
        ax.set_title(f"{res.cells[b]}: model / PX4 = {float(res.ratio[b]):.2f}", fontsize=8)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="upper right")
    axes[-1, 0].set_xlabel("t [s]")
    if title:
        fig.suptitle(title, fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def main(argv=None) -> int:
    """``python -m metatune_torch.evaluation.replay LOG.npz [...]``: one line per log,
    ``replay: log=<file> tasks=<n> rmse_model=<m> rmse_px4=<m> ratio=<x>`` (means over its tasks),
    with PX4's rate loop in the model (default) or not (``--no-rate-loop``)."""
    import argparse
    import logging
    import sys

    logging.basicConfig(level=logging.INFO, format="%(message)s")
    ap = argparse.ArgumentParser(prog="python -m metatune_torch.evaluation.replay",
                                 description="replay logged PX4 flights on the training model")
    ap.add_argument("logs", nargs="+", help="flight logs (.npz) from benchmarks/px4_vs_stock.py --logs")
    ap.add_argument("--no-rate-loop", action="store_true", help="the model without PX4's rate loop")
    ap.add_argument("--seed", type=int, default=0, help="sensor noise and PX4 delay/gyro-noise draws")
    ap.add_argument("--plot", metavar="DIR", help="write <DIR>/replay_<log name>.png per log: error vs time of "
                    "PX4's flight and of the model's replay, per task")
    args = ap.parse_args(argv)
    px4 = None if args.no_rate_loop else PX4RateLoop()
    for path in args.logs:
        try:
            res = replay(path, px4, seed=args.seed)
        except ValueError as e:
            print(f"replay: {e}", file=sys.stderr)
            return 2
        logging.getLogger(__name__).info(
            "replay: log=%s tasks=%d rate_loop=%s rmse_model=%.4f rmse_px4=%.4f ratio=%.3f", path, len(res.cells),
            "off" if px4 is None else "on", float(res.rmse_model.mean()), float(res.rmse_px4.mean()),
            float(res.ratio.mean()))
        for b, c in enumerate(res.cells):
            logging.getLogger(__name__).info("replay:   %s rmse_model=%.4f rmse_px4=%.4f rmse_px4_est=%.4f ratio=%.3f",
                                             c, float(res.rmse_model[b]), float(res.rmse_px4[b]),
                                             float(res.rmse_px4_est[b]), float(res.ratio[b]))
        if args.plot:
            import os
            os.makedirs(args.plot, exist_ok=True)
            name = os.path.splitext(os.path.basename(path))[0]
            out = plot_replay(res, load_flight_log(path), os.path.join(args.plot, f"replay_{name}.png"),
                              f"{path}: the training model ({'with' if px4 else 'without'} PX4's rate loop) "
                              "replaying a logged PX4 flight")
            logging.getLogger(__name__).info("replay: figure %s", out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

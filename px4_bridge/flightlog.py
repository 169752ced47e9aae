"""One PX4 flight's per-tick log as a plain ``.npz`` file (data only: ``numpy.load`` without pickles).

Written by ``benchmarks/px4_vs_stock.py --logs`` and ``python -m px4_bridge.hil --logs``; read by
the training model's replay (``metatune_torch.evaluation.replay``) and by anyone diagnosing a
flight. Arrays: ``t`` (N,) s; ``pos``, ``pos_est``, ``pos_ref`` (B, N, 3) m world NED (``pos``
the truth where the vehicle sends it); ``gains`` (B, N, 18) where the loop records them; the
companion's ``u`` (B, N, 4) N, N·m, ESO state ``xh`` (B, N, 28), ``att_est`` (B, N, 9) and
``t_sample`` (B, N, 3): the estimate's vehicle time, its arrival and the tick's start, s; ``sp``
(B, N, 4) the rate setpoint sent (rates mode: Ω_sp rad/s body FRD, thrust 0..1; NaN on ticks that
sent none), to match against PX4's own ``vehicle_rates_setpoint``, and ``t_tick`` (B, N) the tick's
instant on the vehicle's clock, s (what the estimate is extrapolated to); ``dist``
(B, N, 6) the task's wind wrench (d_f N world NED, d_τ N·m body FRD) where given; ``cells``
one label per task, plus whatever scalars the caller adds (``meta``).
"""
from __future__ import annotations

import os
from typing import Optional

import numpy as np


def save_flight(path: str, fl, cells: list, dist: Optional[np.ndarray] = None, **meta) -> str:
    """Write ``fl`` (a ``FlightLog``) to ``path`` atomically (a temporary name, then renamed,
    so a killed run leaves no half file); returns the path."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    arrays = {"t": fl.t.numpy(), "pos": fl.pos.numpy(), "pos_ref": fl.pos_ref.numpy(),
              "cells": np.asarray([str(c) for c in cells])}
    for name in ("pos_est", "gains"):
        if getattr(fl, name) is not None:
            arrays[name] = getattr(fl, name).numpy()
    for name, a in ((fl.info or {}).get("trace") or {}).items():  # the companion's u, ESO state, attitude
        arrays[name] = a
    if dist is not None:
        arrays["dist"] = np.asarray(dist)
    for k, v in meta.items():
        arrays[k] = np.asarray(v)
    tmp = path + ".part.npz"
    np.savez_compressed(tmp, **arrays)
    os.replace(tmp, path)
    return path

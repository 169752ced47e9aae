"""Replay of logged PX4 flights on the training model (``evaluation/replay.py``).

Takes every flight log in ``tests/data/px4_sitl/`` (``*.npz`` as ``px4_bridge.flightlog`` writes
them: ``benchmarks/px4_vs_stock.py --logs``, ``python -m px4_bridge.hil --logs``):
``sitl_default_gains_circle_mocap_wind.npz`` and ``sitl_px4_baseline_3_4ms_mocap.npz`` were flown on a
real PX4 v1.16.0 SITL (``SITL_FLIGHTS.md``), ``peer_circle_2d_3ms.npz`` on the IN-REPO PEER (``python -m
px4_bridge.peer``, not PX4: ``README.md`` there). Any log dropped beside them is replayed too.
"""
from __future__ import annotations

import glob
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from metatune_torch import layout as L
from metatune_torch.evaluation.replay import load_flight_log, replay
from metatune_torch.px4_rate_loop import PX4RateLoop
from metatune_torch.vehicles import SIH_QUADX

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
LOGS = sorted(glob.glob(os.path.join(ROOT, "tests", "data", "px4_sitl", "*.npz")))


def test_there_is_a_log_to_replay():
    assert LOGS, "tests/data/px4_sitl/ holds no flight log (*.npz)"


@pytest.mark.parametrize("path", LOGS, ids=[os.path.basename(p) for p in LOGS])
def test_replay_starts_where_the_flight_started_and_tracks_like_it(path):
    log = load_flight_log(path)
    on = replay(log, PX4RateLoop())
    off = replay(log, None)
    for res in (on, off):
        assert not bool(res.rollout.crashed.any())
        # the model's first command is the logged one: same reference, gains and estimate
        assert res.u0_gap < 1e-6
        assert bool(torch.isfinite(res.ratio).all())
        # the model flies the logged reference about as well as the vehicle did (the logged
        # flight's own error is not the model's: a factor, not an equality)
        assert bool(((res.ratio > 0.2) & (res.ratio < 5.0)).all()), res.ratio.tolist()
    # over a flight, with PX4's rate loop in it, the model's error is the vehicle's within 30 %
    # (measured: 0.84 / 0.96 on the SITL logs, 0.89 on the peer's)
    assert 0.7 < float(on.ratio.mean()) < 1.3, on.ratio.tolist()
    # the rate loop is in the model: PX4's rate gain was set from the first tick's k_Ω ...
    k_W = torch.as_tensor(log["gains"][list(on.index), 0, L.G_KW])
    lo, hi = (torch.tensor(b, dtype=k_W.dtype) for b in PX4RateLoop().rate_gain_bounds(SIH_QUADX))
    torch.testing.assert_close(on.rollout.x[:, -1, L.X_RATE_GAIN], k_W.clamp(lo, hi), rtol=0, atol=0)
    # ... and it changes the flight
    assert (on.rollout.x[:, -1, :3] - off.rollout.x[:, -1, :3]).abs().max() > 1e-4


def test_cli_prints_the_ratio_and_refuses_a_bad_log(tmp_path):
    env = {**os.environ, "PYTHONPATH": ROOT}
    run = lambda *a: subprocess.run([sys.executable, "-m", "metatune_torch.evaluation.replay", *a],  # noqa: E731
                                    cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    out = run(LOGS[0])
    assert out.returncode == 0, out.stderr
    line = [s for s in (out.stdout + out.stderr).splitlines() if s.startswith("replay: log=")]
    assert line and "rate_loop=on" in line[0] and "ratio=" in line[0]
    ratio = float(line[0].split("ratio=")[1].split()[0])
    assert 0.2 < ratio < 5.0
    bad = tmp_path / "bad.npz"
    with np.load(LOGS[0], allow_pickle=False) as z:
        np.savez(bad, **{k: z[k] for k in z.files if k != "gains"})
    out = run(str(bad))
    assert out.returncode == 2 and "lacks ['gains']" in out.stderr and "Traceback" not in out.stderr

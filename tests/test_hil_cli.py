"""``python -m px4_bridge.hil``, the one command for Table II on PX4, driven as a user types it:
refusals up front, and the whole pipeline (three methods, flights.csv, table2.md, the final
line, parameters back) against the in-repo PX4 peer in its own process (``--url``)."""
from __future__ import annotations

import csv
import glob
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from metatune_torch import layout as L
from metatune_torch.artefact import Artefact
from metatune_torch.gains import DEFAULT_GAINS
from metatune_torch.vehicles import SIH_QUADX
from px4_bridge.testing import ROOT, calibrated_time_scale, peer_process, stop_process


def _hil(*args, timeout=600):
    return subprocess.run([sys.executable, "-m", "px4_bridge.hil", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout)


@pytest.fixture(scope="module")
def artefacts(tmp_path_factory):
    d = tmp_path_factory.mktemp("hil_arts")
    paths = []
    for name, scale in (("baseline", 1.0), ("policy", 1.1)):
        g = torch.tensor(DEFAULT_GAINS, dtype=torch.float64)
        g[:3] *= scale
        p = str(d / f"{name}.pt")
        Artefact(mode="adj_fixed", vehicle=SIH_QUADX, dt=0.005, gains=g).save(p)
        paths.append(p)
    return paths


def test_hil_refuses_bad_input_in_one_line(tmp_path, artefacts):
    r = _hil("--url", "udpin:127.0.0.1:9", "--baseline", str(tmp_path / "nope.pt"), "--policy", artefacts[1])
    assert r.returncode == 2 and r.stderr.strip().splitlines()[-1].startswith("hil: --baseline:")
    assert "no such file" in r.stderr and "Traceback" not in r.stderr
    r = _hil("--url", "udpin:127.0.0.1:9", "--baseline", artefacts[0], "--policy", artefacts[1], "--speeds", "100")
    assert r.returncode == 2 and "--speeds must lie in (0, 10] m/s" in r.stderr
    r = _hil("--baseline", artefacts[0], "--policy", artefacts[1])
    assert r.returncode == 2 and "one of the arguments --px4 --url --report is required" in r.stderr
    r = _hil("--url", "udpin:127.0.0.1:9", "--policy", artefacts[1])
    assert r.returncode == 2 and "--baseline is required to fly (only --report flies nothing)" in r.stderr
    r = _hil("--report", str(tmp_path / "none.csv"))
    assert r.returncode == 2 and r.stderr.startswith("hil: --report:") and "Traceback" not in r.stderr
    r = _hil("--url", "udpin:127.0.0.1:9", "--baseline", artefacts[0], "--policy", artefacts[1],
             "--offboard", "settle_s=-1")
    assert r.returncode == 2 and "--offboard: offboard.settle_s must be finite and >= 0, got -1" in r.stderr


def test_hil_flies_baseline_policy_and_stock_on_the_peer_and_writes_table2(tmp_path, artefacts):
    """One cell (2D circle, 2 m/s, wind level 1), one seed, the three methods. The flight's
    deadlines are in vehicle time; a try the bridge reports as not kept up (late ticks, telemetry
    starved) is the machine's doing and is flown again at half the time scale."""
    scale = calibrated_time_scale()
    for attempt in range(3):
        out = tmp_path / f"hil{attempt}"
        port, proc = peer_process("--rate", "125", "--time-scale", str(scale), "--boot-delay", "0.3",
                                  "--duration", "300")
        try:
            r = _hil("--url", f"udpin:127.0.0.1:{port}", "--baseline", artefacts[0], "--policy", artefacts[1],
                     "--kinds", "circle_2d", "--speeds", "2", "--wind-levels", "1", "--seeds", "0", "--duration", "2",
                     "--cells-per-flight", "1", "--state-source", "gps", "--speed-factor", f"{scale:.4f}",
                     "--offboard", "settle_s=0.2", "--offboard", "prestream_s=0.2", "--out", str(out),
                     "--logs", str(out / "logs"))
        finally:
            stop_process(proc)
        with open(out / "flights.csv") as f:
            rows = list(csv.DictReader(f))
        statuses = [row["status"] for row in rows]
        if all(s == "ok" for s in statuses):
            break
        assert all(s == "ok" or s.startswith("aborted:") for s in statuses), (statuses, r.stderr[-3000:])
        scale /= 2
    else:
        pytest.fail(f"the machine did not keep the flights' schedule at any time scale: {statuses}")
    assert r.returncode == 0, r.stderr[-3000:]
    assert sorted(row["method"] for row in rows) == ["baseline", "policy", "stock"]
    for row in rows:
        assert (row["kind"], float(row["speed"]), int(row["wind"]), int(row["seed"])) == ("circle_2d", 2.0, 1, 0)
        assert float(row["rmse_truth"]) < 1.0 and float(row["rmse_est"]) < 1.0
        # the peer is not the package's patched SIH: the wind is said not to be applied
        assert row["wind_applied"] == "False" and row["state_source"] == "gps"
        assert float(row["host_load"]) >= 0   # the load each take-off flew under, to tell a busy grid
    line = r.stdout.strip().splitlines()[-1]
    assert line.startswith("hil: policy_over_baseline_2ms=") and "crashes=0 aborts=0" in line
    table = (out / "table2.md").read_text()
    assert "| circle_2d | 2 m/s | 1 |" in table and "policy/baseline" in table and "stock/policy" in table
    assert "Host load (1-min average at each take-off's end): min " in table
    for name in ("table2.csv", "summary.json"):
        assert os.path.getsize(out / name) > 0
    assert not (out / "px4_params_original.json").exists()   # every parameter given back
    # each companion flight's log holds the rate setpoint it sent: Ω̂ + τ/(S∘P_rate), thrust 0..1
    for method in ("baseline", "policy"):
        (path,) = glob.glob(str(out / "logs" / f"flight*_{method}.npz"))
        with np.load(path, allow_pickle=False) as z:
            sp, u, W, t_tick = z["sp"][0], z["u"][0], z["xh"][0][:, L.XH_W], z["t_tick"][0]
        sent = np.isfinite(sp).all(-1)
        assert sent.sum() > 0.9 * np.isfinite(u).all(-1).sum()
        assert (np.diff(t_tick[sent]) > 0).all()   # the ticks' instants, on the vehicle's clock
        assert ((sp[sent, 3] > 0) & (sp[sent, 3] < 1)).all()
        dw, tau = sp[sent, :3] - W[sent], u[sent, 1:4]
        big = np.abs(tau) > 1e-3   # the rate gain is positive: the offset points as the torque does
        assert big.any() and (np.sign(dw[big]) == np.sign(tau[big])).all()

"""``benchmarks/px4_loop_delay.py``: the bridge's sent setpoints paired with PX4's receipts.

The ulog side needs pyulog and a SITL; here the pairing itself is checked on a synthetic flight
whose receipts are known, and the CLI's refusals are driven as a user meets them."""
from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
import px4_loop_delay as pld  # noqa: E402


def _flight(tmp_path, n=50, send_every=1):
    rng = np.random.default_rng(0)
    t_tick = 10.0 + 0.005 * np.arange(n)
    t_est = t_tick - rng.uniform(0.0, 0.008, n)           # the bridge extrapolates over this
    sp = np.full((1, n, 4), np.nan)
    sent = np.arange(n) % send_every == 0
    sp[0, sent, :3] = rng.normal(0.0, 1.0, (sent.sum(), 3))
    sp[0, sent, 3] = rng.uniform(0.2, 0.8, sent.sum())
    ts = np.stack([t_est, t_est + 0.001, t_tick + 123.0], -1)[None]   # [2]: the bridge's own clock, unused
    path = tmp_path / "flight1_policy.npz"
    np.savez(path, sp=sp, t_sample=ts, t_tick=t_tick[None])
    down = rng.uniform(0.001, 0.004, n)
    table = {}
    for k in np.flatnonzero(sent)[:-3]:                      # PX4's log misses the last three
        table.setdefault(sp[0, k].astype(np.float32).tobytes(), []).append(t_tick[k] + down[k])
    return str(path), table, t_tick - t_est, down, sent


def test_each_sent_setpoint_is_paired_with_its_receipt(tmp_path):
    path, table, up, down, sent = _flight(tmp_path, send_every=2)
    u, d, tot, n = pld.delays(path, table)
    idx = np.flatnonzero(sent)[:-3]
    assert n == sent.sum() and len(tot) == len(idx)
    np.testing.assert_allclose(u, up[idx], atol=1e-12)
    np.testing.assert_allclose(d, down[idx], atol=1e-12)
    np.testing.assert_allclose(tot, up[idx] + down[idx], atol=1e-12)


def test_a_value_sent_twice_takes_the_receipt_nearest_its_tick(tmp_path):
    path, table, up, down, sent = _flight(tmp_path)
    with np.load(path) as z:
        key = z["sp"][0, 5].astype(np.float32).tobytes()
    table[key] = [table[key][0] + 7.0, table[key][0]]        # the same value again, 7 s later
    _, d, _, _ = pld.delays(path, table)
    np.testing.assert_allclose(d[5], down[5], atol=1e-12)


def test_cli_refuses_what_it_cannot_read(tmp_path):
    run = lambda *a: subprocess.run([sys.executable, os.path.join(ROOT, "benchmarks", "px4_loop_delay.py"), *a],  # noqa: E731
                                    capture_output=True, text=True, timeout=120)
    r = run("--logs", str(tmp_path), "--ulogs", str(tmp_path))
    assert r.returncode == 2 and "no bridge log (.npz) found" in r.stderr and "Traceback" not in r.stderr
    old = tmp_path / "old.npz"
    np.savez(old, t_sample=np.zeros((1, 2, 3)))
    with pytest.raises(ValueError, match="no 'sp' array"):
        pld.delays(str(old), {})

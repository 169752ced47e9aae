"""Onboard mode driven as a user types it: ``evaluate.py backend=px4 backend.mode=onboard``
against the in-repo peer running the onboard module (``python -m px4_bridge.peer --onboard``,
its own process): a fixed-gain baseline and a policy fly the loop inside the "autopilot", the
gains stream is measured as the module saw it, a lossy link (``--loss``) is flown through, and
a peer built for another loop (another digest) is refused in one line, never flown."""
from __future__ import annotations

import csv
import re
import subprocess
import sys

import pytest
import torch

from metatune_torch.artefact import Artefact
from metatune_torch.gains import DEFAULT_GAINS
from metatune_torch.policy import GainPolicy
from metatune_torch.step_codegen import compiler_available
from metatune_torch.vehicles import SIH_QUADX, X500
from px4_bridge.testing import ROOT, peer_process, stop_process

pytestmark = pytest.mark.skipif(not compiler_available(), reason="the onboard module's step needs a C++ compiler")

STATS = re.compile(r"onboard streams as the module saw them: gains ([\d.]+) Hz \((\d+) sent\), latency ([\d.na]+) / "
                   r"([\d.na]+) ms \(p50/p95\), reference (-?\d+) / (-?\d+) ms ahead")


@pytest.fixture(scope="module")
def arts(tmp_path_factory):
    d = tmp_path_factory.mktemp("onboard_arts")
    base = str(d / "baseline.pt")
    Artefact(mode="adj_fixed", vehicle=SIH_QUADX, dt=0.005, gains=torch.tensor(DEFAULT_GAINS)).save(base)
    torch.manual_seed(0)
    pol = str(d / "policy.pt")
    Artefact(mode="metatune", vehicle=SIH_QUADX, dt=0.005, policy=GainPolicy().double()).save(pol)
    other = str(d / "x500.pt")
    Artefact(mode="adj_fixed", vehicle=X500, dt=0.005, gains=torch.tensor(DEFAULT_GAINS)).save(other)
    return {"baseline": base, "policy": pol, "x500": other}


def _evaluate(port, run, arts, *extra):
    return subprocess.run(
        [sys.executable, "evaluate.py", "backend=px4", "backend.mode=onboard", f"px4.url=udpin:127.0.0.1:{port}",
         f"baseline={arts['baseline']}", f"policy={arts['policy']}", "backend.connect_timeout=40",
         "backend.settle_s=0.2", "backend.truth_rate_hz=0", "backend.param_rate_hz=100", "grid.speeds=[2.0]",
         "grid.wind_levels=[0]", "grid.kinds=[circle_2d]", "grid.seeds=[0]", "grid.duration=2.0",
         "grid.cells_per_batch=1", "plots=false", "progress=false", f"hydra.run.dir={run}", *extra],
        cwd=ROOT, capture_output=True, text=True, timeout=900)


def _peer(arts, which="baseline", *extra):
    # time scale 1: the loop runs in the peer on its own (vehicle) clock, so a slow companion
    # only has to stream ahead, never to keep up with the control rate
    return peer_process("--rate", "200", "--boot-delay", "0.3", "--duration", "600", "--onboard", arts[which], *extra)


def _statuses(run):
    with open(run / "flights.csv") as f:
        return {row["method"]: (row["status"], float(row["rmse_m"]) if row["rmse_m"] else float("nan"))
                for row in csv.DictReader(f)}


def test_evaluate_flies_baseline_and_policy_inside_the_peers_autopilot(tmp_path, arts):
    port, proc = _peer(arts)
    run = tmp_path / "run"
    try:
        r = _evaluate(port, run, arts)
    finally:
        stop_process(proc)
    assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr[-4000:]
    st = _statuses(run)
    assert {m: s for m, (s, _) in st.items()} == {"baseline": "ok", "policy": "ok"}, st
    # the default gains fly a 2 m/s circle to a few cm (EvalPlant in the peer, 0.1 m start error)
    assert all(rmse < 0.25 for _, rmse in st.values()), st
    stats = [m.groups() for m in STATS.finditer(r.stderr)]
    assert len(stats) == 2, r.stderr[-3000:]
    (b_hz, b_sent, *_), (p_hz, p_sent, p_lat50, p_lat95, ahead5, ahead50) = stats
    # fixed gains: sent when they change and every 20 ticks again (10 Hz); a policy at its 20 Hz
    assert 9.0 <= float(b_hz) <= 11.0 and 18.0 <= float(p_hz) <= 21.0, stats
    assert 0.0 <= float(p_lat50) <= float(p_lat95) < 100.0, stats
    assert 40 <= int(ahead5) <= int(ahead50) <= 110, stats   # 0.1 s sent ahead, minus the hop
    assert "every changed parameter is back" in r.stderr or "parameters changed" not in r.stderr


def test_a_lossy_link_is_flown_through(tmp_path, arts):
    """20 % of the packets lost each way: each reference sample goes out twice and the gains are
    sent again, so the module flies on; none of its fall-backs fires. (The bridge's own 3 s
    HEARTBEAT watchdog, 1 Hz heartbeats, would trip on 3 losses in a row: 0.8 % a second here;
    it is given 6 s, as a lossy link would be.)"""
    port, proc = _peer(arts, "baseline", "--loss", "0.2", "--seed", "3")
    run = tmp_path / "run"
    try:
        r = _evaluate(port, run, arts, "backend.command_retries=8", "backend.param_retries=12",
                      "backend.onboard_ready_timeout=6", "backend.heartbeat_timeout=6")
    finally:
        stop_process(proc)
    st = _statuses(run)
    assert {m: s for m, (s, _) in st.items()} == {"baseline": "ok", "policy": "ok"}, (st, r.stderr[-3000:])
    stats = [m.groups() for m in STATS.finditer(r.stderr)]
    assert len(stats) == 2
    # 0.8 of the policy's 20 Hz arrive; its 0.25 s timeout needs 5 losses in a row
    assert 12.0 <= float(stats[1][0]) <= 20.5, stats
    assert "aborted:onboard_fallback" not in r.stderr


def test_a_module_built_for_another_loop_is_refused(tmp_path, arts):
    port, proc = _peer(arts, "x500")
    run = tmp_path / "run"
    try:
        r = _evaluate(port, run, arts, "backend.onboard_ready_timeout=2")
    finally:
        stop_process(proc)
    assert r.returncode == 1 and "Traceback" not in r.stderr, r.stderr[-3000:]
    st = _statuses(run)
    assert {m: s for m, (s, _) in st.items()} == {"baseline": "aborted:onboard_refused",
                                                  "policy": "aborted:onboard_refused"}, st
    assert re.search(r"did not report READY in 2 s \(last: REFUSED; digest \d+\)", r.stderr), r.stderr[-3000:]

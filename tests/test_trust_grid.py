"""Issue 14, findings 10 and 11 on the evaluation side: flight statuses (ok | crash |
aborted:<reason>) in flights.csv and summary.json, aborted flights neither averaged nor
counted as crashes, a grid that loses its backend writes the report of what was flown,
a Ctrl-C keeps it too; the headline's 2/3/4 m/s relative changes and the gains plots.
No model is flown here (a fake backend)."""
from __future__ import annotations

import csv
import json

import pytest
import torch

from metatune_torch.artefact import Artefact
from metatune_torch.evaluation.backend import BackendError, FlightLog
from metatune_torch.evaluation.grid import GridSpec, aggregate, headline, run_grid
from metatune_torch.evaluation.report import write_report
from metatune_torch.gains import DEFAULT_GAINS
from metatune_torch.vehicles import SIH_QUADX


def _art(mode):
    return Artefact(mode=mode, vehicle=SIH_QUADX, dt=0.005, gains=torch.tensor(DEFAULT_GAINS, dtype=torch.float64))


class ScriptedBackend:
    """Position error = a per-method offset that grows with speed; ``script`` maps the n-th
    fly() call to what happens: a list of statuses, ("halt", statuses, reason), "interrupt",
    "unreachable"."""

    name = "scripted"

    def __init__(self, script=None):
        self.script, self.calls, self.closed = dict(script or {}), 0, False

    def fly(self, art, tasks):
        n, self.calls = self.calls, self.calls + 1
        what = self.script.get(n)
        if what == "interrupt":
            raise KeyboardInterrupt
        if what == "unreachable":
            raise BackendError("px4: timed out waiting for autopilot HEARTBEAT")
        B, N = tasks.batch, tasks.n_steps
        ref = tasks.ref[..., 0:3]
        off = {"base": 0.2, "pol": 0.1}[art.mode] * tasks.speeds[:, None, None] / 2
        pos = ref + off * torch.tensor([1.0, 0.0, 0.0], dtype=ref.dtype)
        status, halt = None, None
        if isinstance(what, tuple):
            _, status, halt = what
        elif isinstance(what, list):
            status = what
        gains = torch.tensor(DEFAULT_GAINS, dtype=ref.dtype).expand(B, N, 18).clone()
        gains[..., 0] += torch.linspace(0, 1, N, dtype=ref.dtype)  # a gain that moves, for the plot
        if status is not None:
            for i, st in enumerate(status):
                if st != "ok":
                    pos[i, N // 2:] = float("nan")
        crashed = torch.tensor([st == "crash" for st in status] if status else [False] * B)
        return FlightLog(t=torch.arange(N) * tasks.dt, pos=pos, pos_ref=ref, att=torch.zeros(B, N, 9),
                         crashed=crashed, crash_step=torch.full((B,), N), gains=gains, status=status, halt=halt)

    def close(self):
        self.closed = True


SPEC = GridSpec(speeds=(2.0, 3.0, 4.0), wind_levels=(0,), kinds=("circle_2d",), seeds=(0, 1), duration=0.05,
                cells_per_batch=1)
ARTS = {"baseline": _art("base"), "policy": _art("pol")}


def _rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def test_statuses_reach_flights_csv_and_summary_and_aborts_are_not_crashes(tmp_path):
    # call 0: baseline at 2 m/s: seed 0 late ticks, seed 1 ok; call 1: policy at 2 m/s: crash, ok
    be = ScriptedBackend({0: ["aborted:late_ticks", "ok"], 1: ["crash", "ok"]})
    res = run_grid(be, ARTS, SPEC, progress=False)
    summary = write_report(res, str(tmp_path), plots=False)
    rows = _rows(tmp_path / "flights.csv")
    assert [r["status"] for r in rows[:4]] == ["aborted:late_ticks", "ok", "crash", "ok"]
    assert rows[0]["crashed"] == "0" and rows[0]["rmse_m"] == "" and rows[2]["crashed"] == "1"
    flights = json.loads((tmp_path / "summary.json").read_text())["flights"]
    assert [f["status"] for f in flights[:4]] == ["aborted:late_ticks", "ok", "crash", "ok"]
    head = summary["headline"]
    assert head["crashes_baseline"] == 0 and head["aborted_baseline"] == 1      # infrastructure, not controller
    assert head["crashes_policy"] == 1 and head["aborted_policy"] == 0
    cell = aggregate(res.flights)[(2.0, 0, "circle_2d", "baseline")]
    assert (cell.n_crashed, cell.n_aborted, cell.mean) == (0, 1, pytest.approx(0.2))
    assert "1/2 aborted" in (tmp_path / "table2.md").read_text()
    assert summary["status_counts"]["baseline"] == {"aborted:late_ticks": 1, "ok": 5}
    assert summary["halted"] is None


def test_headline_has_the_2_3_4_ms_relative_changes(tmp_path):
    res = run_grid(ScriptedBackend(), ARTS, SPEC, progress=False)
    head = headline(res.flights)
    for s in (2, 3, 4):  # policy offset is half the baseline's at every speed
        assert head[f"rmse_{s}ms_rel_change"] == pytest.approx(-0.5) and head[f"rmse_{s}ms_pairs"] == 2
    line = write_report(res, str(tmp_path), plots=True)["final_line"]
    assert line.endswith("rmse_2ms_rel_change=-0.5000 rmse_3ms_rel_change=-0.5000 rmse_4ms_rel_change=-0.5000")
    png = tmp_path / "gains_circle_2d.png"
    assert png.stat().st_size > 10_000 and (tmp_path / "error_circle_2d.png").is_file()
    two = run_grid(ScriptedBackend(), ARTS, GridSpec(speeds=(2.0,), wind_levels=(0,), kinds=("circle_2d",), seeds=1,
                                                    duration=0.05), progress=False)
    h2 = headline(two.flights)
    assert h2["rmse_3ms_pairs"] == 0 and h2["rmse_3ms_rel_change"] != h2["rmse_3ms_rel_change"]  # nan: no 3 m/s


def test_link_loss_halts_the_grid_and_the_report_covers_what_was_flown(tmp_path):
    # call 0 (baseline 2 m/s) fine; call 1 (policy 2 m/s): seed 0 ok, then the link is lost on seed 1
    be = ScriptedBackend({1: ("halt", ["ok", "aborted:link"], "px4: the link to the vehicle was lost")})
    res = run_grid(be, ARTS, SPEC, progress=False)
    assert be.calls == 2 and res.halted == "px4: the link to the vehicle was lost"
    summary = write_report(res, str(tmp_path), plots=False)
    st = [(r["speed_mps"], r["seed"], r["method"], r["status"]) for r in _rows(tmp_path / "flights.csv")]
    assert st[:4] == [("2.0", "0", "baseline", "ok"), ("2.0", "1", "baseline", "ok"),
                      ("2.0", "0", "policy", "ok"), ("2.0", "1", "policy", "aborted:link")]
    assert all(s[3] == "aborted:not_flown" for s in st[4:]) and len(st) == 12
    assert json.loads((tmp_path / "summary.json").read_text())["halted"] == res.halted
    assert "stopped early" in (tmp_path / "table2.md").read_text()
    assert summary["headline"]["mean_rmse_policy"] == pytest.approx(0.1)


def test_ctrl_c_keeps_the_flights_flown(tmp_path):
    be = ScriptedBackend({2: "interrupt"})  # during baseline's 3 m/s batch
    res = run_grid(be, ARTS, SPEC, progress=False)
    assert "operator" in res.halted and be.calls == 3
    st = [f.status for f in res.flights]
    assert st[:4] == ["ok"] * 4 and st[4:6] == ["aborted:operator"] * 2 and set(st[6:]) == {"aborted:not_flown"}


def test_backend_unreachable_before_any_flight_is_raised_after_it_a_halt():
    with pytest.raises(BackendError, match="HEARTBEAT"):
        run_grid(ScriptedBackend({0: "unreachable"}), ARTS, SPEC, progress=False)
    res = run_grid(ScriptedBackend({2: "unreachable"}), ARTS, SPEC, progress=False)
    assert "HEARTBEAT" in res.halted and [f.status for f in res.flights][:4] == ["ok"] * 4


def test_run_grid_validates_the_artefacts_it_is_given():
    bad = _art("pol")
    bad.gains[0, 4] = float("nan")
    with pytest.raises(ValueError, match=r"^policy: gains\[kv_y\] must be finite"):
        run_grid(ScriptedBackend(), {"baseline": _art("base"), "policy": bad}, SPEC, progress=False)
    odd = _art("pol")
    odd.dt = float("nan")
    with pytest.raises(ValueError, match=r"^policy: dt must be a finite number > 0"):
        run_grid(ScriptedBackend(), {"baseline": _art("base"), "policy": odd}, SPEC, progress=False)


def test_evaluate_closes_the_backend_on_every_exit():
    import importlib.util
    import os

    from metatune_torch.tasks import SensorNoise

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    spec = importlib.util.spec_from_file_location("evaluate_script", os.path.join(root, "evaluate.py"))
    ev = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(ev)
    labels = {"baseline": "b", "policy": "p"}
    be = ScriptedBackend()
    assert len(ev.fly(ev.Prepared(SPEC, SensorNoise(), be, ARTS, labels), progress=False).flights) == 12
    assert be.closed
    be = ScriptedBackend({0: "unreachable"})
    with pytest.raises(BackendError):
        ev.fly(ev.Prepared(SPEC, SensorNoise(), be, ARTS, labels), progress=False)
    assert be.closed

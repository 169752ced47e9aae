"""``px4_bridge.hil``: a crash in a take-off costs only its own cell; the cells it left unflown
(``aborted:not_flown``) go up again in another take-off (issue 22: the full grid, unattended).
A fake backend stands in for PX4; the bookkeeping is the real ``Hil._fly_chunk``."""
from __future__ import annotations

import argparse
import csv

import torch

from metatune_torch.evaluation.backend import FlightLog
from metatune_torch.evaluation.grid import cell_tasks
from px4_bridge.hil import FIELDS, Hil


class FakeBackend:
    """Crashes every task whose (kind, speed) is in ``crash``; later tasks of that take-off are
    ``aborted:not_flown``, as PX4Backend reports them."""

    def __init__(self, crash):
        self.crash, self.flights, self.tasks = set(crash), [], []

    def fly(self, art, tasks):
        B, N = tasks.batch, tasks.n_steps
        self.tasks.append(tasks)
        self.flights.append([(k, float(v)) for k, v in zip(tasks.kinds, tasks.speeds.tolist())])
        status, down = [], False
        for k, v in self.flights[-1]:
            status.append("aborted:not_flown" if down else ("crash" if (k, v) in self.crash else "ok"))
            down = down or status[-1] == "crash"
        ok = torch.tensor([s == "ok" for s in status])
        rmse = [0.1 if s == "ok" else float("nan") for s in status]
        return FlightLog(t=torch.zeros(N), pos=torch.zeros(B, N, 3), pos_ref=torch.zeros(B, N, 3),
                         att=torch.zeros(B, N, 9), crashed=~ok, crash_step=torch.full((B,), N), status=status,
                         info={"ticks": N, "rmse_truth": rmse, "rmse_est": rmse, "est_truth_gap_rmse": rmse,
                               "state_source": "mocap"})


def _hil(tmp_path, backend):
    args = argparse.Namespace(max_restarts=0, logs=None)
    h = Hil(args)
    h.be = h.stock = backend
    h.csv_path = str(tmp_path / "flights.csv")
    with open(h.csv_path, "w", newline="") as f:
        csv.DictWriter(f, FIELDS).writeheader()
    return h


def test_the_cells_after_a_crash_fly_in_another_take_off(tmp_path):
    chunk = [(4.0, 1, "circle_3d"), (4.0, 1, "figure8"), (2.0, 2, "circle_2d"), (2.0, 2, "circle_3d")]
    tasks = cell_tasks(chunk, [0], 20, 0.005)
    be = FakeBackend(crash={("figure8", 4.0)})
    h = _hil(tmp_path, be)
    h._fly_chunk("policy", {"policy": None}, chunk, 0, tasks)
    # take-off 1: ok, crash, (not flown) x 2; take-off 2: the two left, both ok
    assert be.flights == [[("circle_3d", 4.0), ("figure8", 4.0), ("circle_2d", 2.0), ("circle_3d", 2.0)],
                          [("circle_2d", 2.0), ("circle_3d", 2.0)]]
    got = {(r["kind"], r["speed"], r["wind"]): (r["status"], r["flight"]) for r in h.rows}
    assert got == {("circle_3d", 4.0, 1): ("ok", 1), ("figure8", 4.0, 1): ("crash", 1),
                   ("circle_2d", 2.0, 2): ("ok", 2), ("circle_3d", 2.0, 2): ("ok", 2)}
    with open(h.csv_path) as f:
        assert len(list(csv.DictReader(f))) == 4  # one row per cell, none for the unflown attempt
    # the re-flown tasks are the same tasks (reference and wind), not new ones
    for name in ("ref", "dist", "noise", "x0"):
        torch.testing.assert_close(getattr(be.tasks[1], name), getattr(tasks.split([2, 3]), name), rtol=0, atol=0)


def test_a_crash_on_every_first_cell_still_ends(tmp_path):
    chunk = [(4.0, 1, "figure8"), (3.0, 1, "figure8"), (2.0, 1, "figure8")]
    be = FakeBackend(crash={("figure8", 4.0), ("figure8", 3.0), ("figure8", 2.0)})
    h = _hil(tmp_path, be)
    h._fly_chunk("baseline", {"baseline": None}, chunk, 0, cell_tasks(chunk, [0], 20, 0.005))
    assert len(be.flights) == 3 and [r["status"] for r in h.rows] == ["crash"] * 3


def _write_rows(path, rows):
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, FIELDS)
        w.writeheader()
        for r in rows:
            w.writerow({k: r.get(k, "") for k in FIELDS})


def test_report_rebuilds_the_table_from_runs_and_a_reflight(tmp_path):
    """``python -m px4_bridge.hil --report a.csv b.csv``: the later file's row of a cell wins (a
    cell flown again replaces its ``aborted:not_flown``), nothing is flown, exit 0 once every
    cell is ok."""
    import os
    import subprocess
    import sys
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    row = lambda m, k, st, x: {"method": m, "kind": k, "speed": 4.0, "wind": 2, "seed": 0, "status": st,  # noqa: E731
                               "rmse_truth": x, "rmse_est": x, "state_source": "mocap"}
    first = [row("baseline", "circle_2d", "ok", 0.2), row("policy", "circle_2d", "ok", 0.1),
             row("stock", "circle_2d", "ok", 0.9), row("baseline", "figure8", "ok", 0.4),
             row("policy", "figure8", "aborted:not_flown", ""), row("stock", "figure8", "ok", 1.2)]
    _write_rows(tmp_path / "a.csv", first)
    _write_rows(tmp_path / "b.csv", [row("policy", "figure8", "ok", 0.3)])
    run = lambda *csvs: subprocess.run([sys.executable, "-m", "px4_bridge.hil", "--report", *csvs, "--out",  # noqa: E731
                                        str(tmp_path / "out"), "--duration", "5"], cwd=root, capture_output=True,
                                       text=True, timeout=120)
    r = run(str(tmp_path / "a.csv"))
    assert r.returncode == 1, r.stderr[-2000:]
    r = run(str(tmp_path / "a.csv"), str(tmp_path / "b.csv"))
    assert r.returncode == 0, r.stderr[-2000:]
    last = r.stdout.strip().splitlines()[-1]
    # per-cell policy/baseline 0.5 and 0.75 -> mean 0.625; stock/policy min(9, 4) = 4
    assert "policy_over_baseline_4ms=0.625" in last and "stock_over_policy_min=4.000" in last, last
    table = (tmp_path / "out" / "table2.md").read_text()
    assert "| figure8 | 4 m/s | 2 | 0.400 ± 0.000 | 0.300 ± 0.000 | 1.200 ± 0.000 |" in table, table
    assert "not ok" not in table
    assert "Host load: not recorded." in table   # files written before the host_load column still report


class StuckOnce(FakeBackend):
    """Still armed (``VehicleStuck``) at the first take-off it is asked for, then flies."""

    def __init__(self):
        super().__init__(crash=())
        self.stuck = True

    def fly(self, art, tasks):
        if self.stuck:
            self.stuck = False
            from px4_bridge.link import VehicleStuck
            raise VehicleStuck("vehicle still armed in AUTO.LAND: not starting a flight")
        return super().fly(art, tasks)

    def close(self):
        pass


class FakeSitl:
    def __init__(self):
        self.starts = self.stops = 0
        self.running = True

    def stop(self):
        self.stops += 1

    def start(self, timeout):
        self.starts += 1


def test_a_vehicle_stuck_armed_restarts_the_sitl_and_the_grid_goes_on(tmp_path):
    """The 1x grid stopped after its first take-off: PX4, starved by the load, failed safe and
    stayed armed in AUTO.LAND, and the next take-off's refusal ended the run."""
    chunk = [(2.0, 0, "circle_2d"), (2.0, 0, "figure8")]
    be = StuckOnce()
    h = _hil(tmp_path, be)
    h.args.max_restarts, h.args.start_timeout, h.sitl = 1, 1.0, FakeSitl()
    h._backends = lambda: (be, be)  # the restarted SITL's backends: the same fake
    h._fly_chunk("policy", {"policy": None}, chunk, 0, cell_tasks(chunk, [0], 20, 0.005))
    assert (h.sitl.stops, h.sitl.starts, h.restarts) == (1, 1, 1)
    assert [r["status"] for r in h.rows] == ["ok", "ok"] and {r["sitl_restarts"] for r in h.rows} == {1}
    h2 = _hil(tmp_path, StuckOnce())  # no restarts left: one line, the flights flown kept
    h2.sitl = FakeSitl()
    import pytest
    with pytest.raises(RuntimeError, match="restarts used up.*still armed in AUTO.LAND"):
        h2._fly_chunk("policy", {"policy": None}, chunk, 0, cell_tasks(chunk, [0], 20, 0.005))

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

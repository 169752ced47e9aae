"""The evaluation grid's bookkeeping, its report, and a tiny end-to-end evaluate.py run."""
from __future__ import annotations

import json
import math
import os
import re

import pytest
import torch
from hydra import compose, initialize_config_dir

from conftest import load_script

from metatune_torch.artefact import Artefact
from metatune_torch.evaluation.backend import FlightLog
from metatune_torch.evaluation.grid import (WIND_LEVELS, Flight, GridSpec, aggregate, cell_tasks, headline,
                                            run_grid)
from metatune_torch.evaluation.report import markdown_table, write_report
from metatune_torch.gains import DEFAULT_GAINS
from metatune_torch.vehicles import SIH_QUADX

torch.set_num_threads(1)
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FINAL = re.compile(r"^eval: backend=(\w+) mean_rmse_baseline=(\S+) mean_rmse_policy=(\S+) "
                   r"crashes_baseline=(\d+) crashes_policy=(\d+) rmse_2ms_rel_change=(\S+) "
                   r"rmse_3ms_rel_change=(\S+) rmse_4ms_rel_change=(\S+)$")


def _art(gains=DEFAULT_GAINS, mode="test"):
    return Artefact(mode=mode, vehicle=SIH_QUADX, dt=0.005, gains=torch.tensor(gains, dtype=torch.float64))


class FakeBackend:
    """Flies nothing: the position error is a per-method constant offset, and the tasks
    whose (kind, speed) is in ``crash`` crash at tick 3 (for method ``crash_method``)."""

    name = "fake"

    def __init__(self, offsets, crash=(), crash_method="base"):
        self.offsets, self.crash, self.crash_method = offsets, set(crash), crash_method
        self.calls = 0

    def fly(self, artefact, tasks):
        self.calls += 1
        B, N = tasks.batch, tasks.n_steps
        ref = tasks.ref[..., 0:3]
        pos = ref + self.offsets[artefact.mode] * torch.tensor([1.0, 0.0, 0.0], dtype=ref.dtype)
        crashed = torch.tensor([artefact.mode == self.crash_method and (k, float(s)) in self.crash
                                for k, s in zip(tasks.kinds, tasks.speeds.tolist())])
        step = torch.where(crashed, 3, N)
        return FlightLog(t=torch.arange(N) * tasks.dt, pos=pos, pos_ref=ref, att=torch.zeros(B, N, 9),
                         crashed=crashed, crash_step=step)


def test_grid_spec_names_the_bad_field():
    with pytest.raises(ValueError, match="grid.kinds.*'square'"):
        GridSpec(kinds=("circle_2d", "square"))
    with pytest.raises(ValueError, match="grid.speeds"):
        GridSpec(speeds=(2.0, -1.0))
    with pytest.raises(ValueError, match="grid.wind_levels"):
        GridSpec(wind_levels=(0, 3))
    with pytest.raises(ValueError, match="grid.seeds"):
        GridSpec(seeds=0)
    with pytest.raises(ValueError, match="grid.duration"):
        GridSpec(duration=0.0)
    assert GridSpec(seeds=2).seeds == (0, 1)
    assert len(GridSpec().cells) == 27


def test_cell_tasks_share_wind_and_noise_per_level_and_seed():
    cells = [(2.0, 1, "circle_2d"), (4.0, 1, "figure8"), (3.0, 2, "circle_3d")]
    t = cell_tasks(cells, [0, 5], 40, 0.005)
    assert t.batch == 6 and t.kinds == ("circle_2d",) * 2 + ("figure8",) * 2 + ("circle_3d",) * 2
    torch.testing.assert_close(t.dist[0], t.dist[2])          # same level and seed, other kind/speed
    torch.testing.assert_close(t.noise[1], t.noise[3])
    assert not torch.equal(t.dist[0], t.dist[1])              # another seed
    assert float(t.dist[4:].abs().max()) > float(t.dist[:4].abs().max())  # level 2 is stronger
    again = cell_tasks(cells[1:2], [5], 40, 0.005)            # independent of the rest of the grid
    torch.testing.assert_close(again.dist[0], t.dist[3])
    assert t.wind[4] == WIND_LEVELS[2]


def test_grid_bookkeeping_counts_crashes_and_keeps_them_out_of_the_means():
    spec = GridSpec(speeds=(2.0, 4.0), wind_levels=(0, 1), kinds=("circle_2d", "figure8"), seeds=(0, 1, 2),
                    duration=0.05, cells_per_batch=3)
    be = FakeBackend({"base": 0.2, "pol": 0.1}, crash={("figure8", 4.0)})
    res = run_grid(be, {"baseline": _art(mode="base"), "policy": _art(mode="pol")}, spec, progress=False)
    assert be.calls == 2 * math.ceil(8 / 3)
    assert len(res.flights) == 8 * 3 * 2
    cells = aggregate(res.flights)
    assert len(cells) == 8 * 2 and all(c.n_flights == 3 for c in cells.values())
    crashed = cells[(4.0, 1, "figure8", "baseline")]
    assert crashed.n_crashed == 3 and crashed.mean is None
    ok = cells[(4.0, 1, "circle_2d", "baseline")]
    assert ok.n_crashed == 0 and ok.mean == pytest.approx(0.2) and ok.std == pytest.approx(0.0, abs=1e-12)
    head = headline(res.flights)
    assert head["crashes_baseline"] == 2 * 3 and head["crashes_policy"] == 0
    assert head["mean_rmse_baseline"] == pytest.approx(0.2)   # crashed flights are not averaged
    assert head["mean_rmse_policy"] == pytest.approx(0.1)
    # 4 m/s, paired: only the circle flights that neither crashed
    assert head["rmse_4ms_pairs"] == 2 * 3 and head["rmse_4ms_rel_change"] == pytest.approx(-0.5)
    table = markdown_table(res, cells)
    row = next(line for line in table.splitlines() if line.startswith("| 4 m/s | 1 "))
    assert row.count("crash") == 1 and "**0.1000 ± 0.0000**" in row and "| 0.2000 ± 0.0000 |" in row


def test_aggregate_partial_crash_and_std():
    fl = [Flight(2.0, 0, "circle_2d", s, "baseline", s == 2, 5 if s == 2 else 100, None if s == 2 else r)
          for s, r in enumerate((0.1, 0.3, 9.9))]
    st = aggregate(fl)[(2.0, 0, "circle_2d", "baseline")]
    assert (st.n_flights, st.n_crashed) == (3, 1)
    assert st.mean == pytest.approx(0.2) and st.std == pytest.approx(math.sqrt(0.02))
    assert math.isnan(headline(fl)["rmse_4ms_rel_change"])


def test_report_files(tmp_path):
    spec = GridSpec(speeds=(4.0,), wind_levels=(2,), kinds=("circle_2d",), seeds=(0, 1), duration=0.05)
    res = run_grid(FakeBackend({"base": 0.2, "pol": 0.3}), {"baseline": _art(mode="base"), "policy": _art(mode="pol")},
                   spec, progress=False)
    summary = write_report(res, str(tmp_path), plots=False)   # the end-to-end test draws them
    for f in ("table2.md", "table2.csv", "flights.csv", "summary.json"):
        assert (tmp_path / f).stat().st_size > 0
    assert json.loads((tmp_path / "summary.json").read_text())["headline"]["rmse_4ms_rel_change"] == pytest.approx(0.5)
    assert FINAL.match(summary["final_line"])


def _compose(overrides):
    with initialize_config_dir(config_dir=os.path.join(ROOT, "conf"), version_base="1.3"):
        return compose(config_name="evaluate", overrides=overrides)


def test_evaluate_end_to_end(tmp_path, capsys):
    base, pol = tmp_path / "base.pt", tmp_path / "pol.pt"
    _art(mode="adj_fixed").save(str(base))
    g = list(DEFAULT_GAINS)
    g[15:18] = (30.0, 300.0, 1000.0)
    _art(g, mode="adj_fixed").save(str(pol))   # a file's mode is one of train.py's (artefact.MODES)
    cfg = _compose([f"baseline={base}", f"policy_artefact={pol}", "grid.kinds=[circle_2d,figure8]", "grid.speeds=[4]",
                    "grid.wind_levels=[1]", "grid.seeds=1", "grid.duration=1.0", "progress=false"])
    ev = load_script('evaluate.py')
    out = tmp_path / "run"
    summary = ev.run(cfg, str(out))
    for f in ("table2.md", "table2.csv", "flights.csv", "summary.json", "error_circle_2d.png", "error_figure8.png",
              "gains_circle_2d.png", "gains_figure8.png"):
        assert (out / f).is_file(), f
    m = FINAL.match(summary["final_line"])
    assert m and m.group(1) == "sim"
    assert int(m.group(4)) + int(m.group(5)) <= 4
    float(m.group(2)), float(m.group(3)), float(m.group(8))
    assert len(summary["flights"]) == 2 * 2
    assert "adj_fixed (gains J=1, pol.pt)" in (out / "table2.md").read_text()


def test_evaluate_bad_values_name_the_field(tmp_path):
    ev = load_script('evaluate.py')
    assert ev.alias_argv(["policy=a.pt", "baseline=b.pt", "grid.seeds=2"]) == [
        "policy_artefact=a.pt", "baseline=b.pt", "grid.seeds=2"]
    with pytest.raises(ValueError, match="baseline: no such artefact file"):
        ev.run(_compose([f"baseline={tmp_path / 'missing.pt'}", "grid.duration=0.01"]), str(tmp_path))
    with pytest.raises(ValueError, match="grid.kinds"):
        ev.run(_compose(["grid.kinds=[circle_2d,square]"]), str(tmp_path))
    with pytest.raises(ValueError, match="grid.speeds"):
        ev.run(_compose(["grid.speeds=[-2]"]), str(tmp_path))
    cfg = _compose(["grid.kinds=[circle_2d]", "grid.speeds=[2]", "grid.wind_levels=[0]", "grid.seeds=1",
                    "grid.duration=0.05", "progress=false", "plots=false"])
    summary = ev.run(cfg, str(tmp_path / "defaults"))        # both omitted: default gains, labelled
    assert summary["labels"] == {"baseline": ev.DEFAULT_LABEL, "policy": ev.DEFAULT_LABEL}

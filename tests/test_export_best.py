"""``trainer.export``: the artefact holds the best validation's parameters (the default) or the
last step's, from the command line as a user types it, through a resume, and the checkpoint's
``best`` field is validated like the rest of the file.

A high learning rate on the smallest run (2 tasks × 20 steps, eager) makes the validation RMSE
rise after its first step, so the best step is not the last and the two exports differ.
"""
from __future__ import annotations

import re
import shutil

import pytest
import torch

from metatune_torch.artefact import load_artefact
from metatune_torch.training.checkpoint import load_checkpoint, save_checkpoint
from test_trust_train_cli import FAST, final_line, one_line, train_py

STEPS = 6
ARGS = [*FAST, "logger=none", "trainer.val_every=1", "optimizer.lr=0.2"]
EXPORTING = re.compile(r"trainer\.export=best: exporting step (\d+) \(validation RMSE ([\d.]+) m, (\d+) crashed\)")


def gains(run):
    return load_artefact(str(run / "artefact.pt")).gains


def best_of(history):
    """The step the rule picks: fewest crashed tasks, then the lowest RMSE, the earliest on a tie."""
    return min(history, key=lambda h: (h["val_crashed"], h["val_rmse"], h["step"]))


@pytest.fixture(scope="module")
def best_run(tmp_path_factory):
    run = tmp_path_factory.mktemp("best") / "run"
    r = train_py(*ARGS, f"trainer.steps={STEPS}", f"hydra.run.dir={run}")
    assert r.returncode == 0, r.stderr[-3000:]
    return run, r


def test_the_default_exports_the_best_validation_and_says_which(best_run):
    run, r = best_run
    ck = load_checkpoint(str(run))
    want = best_of(ck["history"])
    assert want["step"] < STEPS, f"the probe's best is its last step: no test ({ck['history']})"
    m = EXPORTING.search(r.stdout + r.stderr)
    assert m, (r.stdout + r.stderr)[-3000:]
    assert int(m.group(1)) == want["step"] == ck["best"]["step"]
    assert float(m.group(2)) == pytest.approx(want["val_rmse"], abs=1e-4)
    # the final line reports what was exported, not the last step's validation
    assert f"rmse_val={want['val_rmse']:.4f}" in final_line(r)
    assert ck["step"] == STEPS  # the checkpoint still holds the last step: a resume continues from there


def test_the_best_export_equals_a_run_stopped_at_that_step(tmp_path, best_run):
    """Training is deterministic, so the parameters at the best step are those of a run of that
    many steps; ``trainer.export=last`` of the full run gives the last step's, which differ."""
    run, _ = best_run
    b = load_checkpoint(str(run))["best"]["step"]
    short, last = tmp_path / "short", tmp_path / "last"
    for d, steps in ((short, b), (last, STEPS)):
        r = train_py(*ARGS, f"trainer.steps={steps}", "trainer.export=last", f"hydra.run.dir={d}")
        assert r.returncode == 0, r.stderr[-3000:]
        assert "trainer.export=best" not in r.stdout + r.stderr
    assert torch.equal(gains(run), gains(short))
    assert not torch.equal(gains(run), gains(last))


def test_a_resumed_run_exports_what_an_uninterrupted_one_does(tmp_path, best_run):
    """The best so far travels in the checkpoint: stopped after 3 steps, resumed to 6."""
    run, _ = best_run
    d = tmp_path / "run"
    r = train_py(*ARGS, f"trainer.steps={STEPS}", "trainer.stop_after=3", f"hydra.run.dir={d}")
    assert r.returncode == 0, r.stderr[-3000:]
    assert load_checkpoint(str(d))["best"] is not None
    r = train_py(f"trainer.resume={d}")
    assert r.returncode == 0, r.stderr[-3000:]
    assert torch.equal(gains(run), gains(d))


def test_a_bad_export_setting_is_one_line(tmp_path):
    r = train_py(*FAST, "logger=none", "trainer.export=first", f"hydra.run.dir={tmp_path / 'run'}")
    assert r.returncode == 2, r.stderr[-3000:]
    assert one_line(r) == "bad configuration: trainer.export must be one of ['best', 'last'], got 'first'"


@pytest.mark.parametrize("field,value,message", [
    ("rmse", float("nan"), "best.rmse must be a finite number >= 0 (m), got nan"),
    ("step", -1, "best.step must be an integer >= 0, got -1"),
    ("tunable", {}, "best.tunable must hold the same parameters, of the same shapes, as tunable"),
])
def test_a_crafted_best_field_is_refused_naming_it(tmp_path, best_run, field, value, message):
    run, _ = best_run
    d = tmp_path / "run"
    shutil.copytree(run, d)
    ck = load_checkpoint(str(d))
    best = {**ck["best"], field: value}

    class _State:
        def __init__(self, s):
            self.s = s

        def state_dict(self):
            return self.s

    save_checkpoint(str(d), ck["step"], _State(ck["tunable"]), _State(ck["optimizer"]), ck["history"], ck["config"],
                    ck["facts"], best=best)
    with pytest.raises(ValueError, match=re.escape(message)):
        load_checkpoint(str(d))


def test_in_process_the_trainer_keeps_the_last_steps_parameters(tmp_path):
    """Only the artefact holds the best: the trainer's own parameters stay the last step's, as the
    checkpoint and every other rank of a distributed run hold them."""
    from test_training import compose_cfg
    from metatune_torch.training.build import build_trainer

    cfg = compose_cfg("mode=adj_fixed", f"trainer.steps={STEPS}", "trainer.val_every=1", "optimizer.lr=0.2",
                      "task.duration=0.1")
    trainer = build_trainer(cfg, str(tmp_path))
    res = trainer.fit()
    assert res["finished"] and res["export_step"] < STEPS, res
    ck = load_checkpoint(str(tmp_path))
    assert all(torch.equal(t, ck["tunable"][k]) for k, t in trainer.tunable.state_dict().items())
    assert not torch.equal(load_artefact(res["artefact"]).gains, trainer.tunable.gains().detach().double())
    assert res["rmse_val"] == ck["best"]["rmse"] and res["rmse_val_last"] == ck["history"][-1]["val_rmse"]

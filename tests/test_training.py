"""Training jobs composed from the Hydra configs into tmp_path: every mode runs, a killed
run resumes to the same parameters, bad config fails naming the field."""
from __future__ import annotations

import os

import pytest
import torch
from hydra import compose, initialize_config_dir

from metatune_torch.artefact import load_artefact
from metatune_torch.training.build import build_trainer

CONF = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "conf")
TINY = ["task.duration=0.25", "task.kinds=[circle_2d,figure8]", "trainer.batch=2", "trainer.val_batch=2",
        "trainer.val_every=2", "trainer.checkpoint_every=2", "trainer.progress=false", "logger=none"]


def compose_cfg(*overrides):
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        return compose(config_name="train", overrides=list(TINY) + list(overrides))


def params_of(trainer):
    return [p.detach().clone() for p in trainer.tunable.parameters()]


@pytest.mark.parametrize("mode", ["metatune", "adj_fixed", "adj_adaptive"])
def test_each_mode_runs_and_exports(tmp_path, mode):
    cfg = compose_cfg(f"mode={mode}", "trainer.steps=2")
    trainer = build_trainer(cfg, str(tmp_path))
    before = params_of(trainer)
    res = trainer.fit()
    assert res["finished"] and res["steps"] == 2
    assert any((a - b).abs().max() > 0 for a, b in zip(before, params_of(trainer))), "parameters did not move"
    assert os.path.isfile(tmp_path / "checkpoint.pt")
    art = load_artefact(res["artefact"])
    assert art.mode == mode and art.is_policy == (mode == "metatune")
    if mode == "adj_adaptive":
        assert art.gains.shape == (5, 18)  # 0.25 s / (10 × 5 ms)


def test_kill_and_resume_gives_the_same_parameters(tmp_path):
    common = ["mode=metatune", "trainer.steps=4", "seed=3"]
    straight = build_trainer(compose_cfg(*common), str(tmp_path / "straight"))
    straight.fit()
    killed = build_trainer(compose_cfg(*common, "trainer.stop_after=2"), str(tmp_path / "killed"))
    res = killed.fit()
    assert not res["finished"] and res["steps"] == 2 and "artefact" not in res
    resumed = build_trainer(compose_cfg(*common, f"trainer.resume={tmp_path / 'killed'}"), str(tmp_path / "other"))
    assert resumed.step == 2
    res = resumed.fit()
    assert res["finished"] and res["out_dir"] == str(tmp_path / "killed")
    for a, b in zip(params_of(straight), params_of(resumed)):
        assert torch.equal(a, b)


def test_unknown_key_and_bad_values_fail_clearly(tmp_path):
    from hydra.errors import ConfigCompositionException
    with pytest.raises(ConfigCompositionException):
        compose_cfg("trainer.stepz=3")
    with pytest.raises(ValueError, match=r"mode must be one of"):
        build_trainer(compose_cfg("mode=sgd"), str(tmp_path))
    with pytest.raises(ValueError, match=r"vehicle\.mass must be a finite number > 0"):
        build_trainer(compose_cfg("vehicle.mass=-1"), str(tmp_path))
    with pytest.raises(ValueError, match=r"trainer\.batch must be an integer >= 1"):
        build_trainer(compose_cfg("trainer.batch=0"), str(tmp_path))
    with pytest.raises(ValueError, match=r"task\.speed must be \[lo, hi\]"):
        build_trainer(compose_cfg("task.speed=[4.0,2.0]"), str(tmp_path))

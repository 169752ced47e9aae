"""Training for flights on PX4: the ``inner_loop`` config group and the px4 presets build the
loop with PX4's rate loop, bound k_Ω to PX4's MC_*RATE_P ranges and record the option in the
artefact; bad settings fail naming the field (``train.py`` exits 2)."""
from __future__ import annotations

import os
import subprocess
import sys

import pytest
import torch
from hydra import compose, initialize_config_dir

from metatune_torch import layout as L
from metatune_torch.artefact import load_artefact
from metatune_torch.px4_rate_loop import PX4RateLoop, PX4RatePlant, PX4Tasks
from metatune_torch.training.build import build_trainer
from metatune_torch.vehicles import SIH_QUADX

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CONF = os.path.join(ROOT, "conf")
TINY = ["task.duration=0.25", "task.kinds=[circle_2d]", "trainer.batch=2", "trainer.val_batch=2",
        "trainer.val_every=2", "trainer.checkpoint_every=2", "trainer.progress=false", "logger=none",
        "trainer.path=eager"]


def compose_cfg(*overrides):
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        return compose(config_name="train", overrides=list(overrides) + list(TINY))


@pytest.mark.parametrize("preset", ["px4_fixed", "px4"])
def test_presets_train_with_px4s_rate_loop_and_record_it(tmp_path, preset):
    cfg = compose_cfg(f"experiment={preset}", "trainer.steps=2")
    trainer = build_trainer(cfg, str(tmp_path))
    assert isinstance(trainer.loop.dynamics, PX4RatePlant) and isinstance(trainer.tasks, PX4Tasks)
    lo, hi = PX4RateLoop().rate_gain_bounds(SIH_QUADX)
    b = trainer.tunable.bounds if hasattr(trainer.tunable, "bounds") else trainer.tunable.policy.bounds
    assert b.hi[L.G_KW] == pytest.approx(hi) and b.lo[L.G_KW][:2] == pytest.approx(lo[:2])
    res = trainer.fit()
    assert res["finished"]
    art = load_artefact(res["artefact"])
    assert art.loop["px4_rate_loop"] == PX4RateLoop().to_dict()
    if art.gains is not None:
        kW = art.gains[:, L.G_KW]
    else:  # the policy's gains lie in its bounds, PX4's k_Ω range among them
        assert art.policy.bounds.hi[L.G_KW] == pytest.approx(hi)
        kW = art.policy(torch.zeros(1, art.policy.net[0].in_features, dtype=torch.float64))[:, L.G_KW]
    assert bool((kW <= torch.tensor(hi, dtype=kW.dtype) + 1e-9).all())


def test_default_inner_loop_is_none(tmp_path):
    trainer = build_trainer(compose_cfg("mode=adj_fixed", "trainer.steps=1"), str(tmp_path))
    assert not isinstance(trainer.loop.dynamics, PX4RatePlant)


def train_py(*args):
    return subprocess.run([sys.executable, "train.py", *args, *TINY], cwd=ROOT, capture_output=True, text=True,
                          timeout=300)


@pytest.mark.parametrize("args,match", [
    (["inner_loop=px4", "mode=dt_fixed"], "inner_loop=px4 works with the adjoint modes"),
    (["inner_loop=px4", "inner_loop.rate_hz=300"], "inner_loop.rate_hz"),
    (["inner_loop=px4", "inner_loop.latency_ms=[4,30]"], "inner_loop.latency_ms must lie within"),
    (["experiment=px4_fixed", "task.noise_force=-1"], "task.noise_force must be a finite number >= 0"),
    (["experiment=px4_fixed", "task.coupled_wind=maybe"], "task.coupled_wind must be true or false"),
])
def test_bad_px4_settings_exit_2_naming_the_field(tmp_path, args, match):
    r = train_py(*args, f"hydra.run.dir={tmp_path / 'run'}")
    out = r.stdout + r.stderr
    assert r.returncode == 2, out
    assert match in out and "Traceback" not in out

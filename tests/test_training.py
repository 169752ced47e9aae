"""Training jobs composed from the Hydra configs into tmp_path: every mode runs, a killed
run resumes to the same parameters, bad config fails naming the field."""
from __future__ import annotations

import os

import pytest
import torch
from hydra import compose, initialize_config_dir

from metatune_torch.artefact import load_artefact
from metatune_torch.disturbances import WindProfile
from metatune_torch.gains import DEFAULT_GAINS, GAIN_NAMES, GainBounds, default_gains
from metatune_torch.tasks import SensorNoise, make_tasks
from metatune_torch.training.build import build_trainer
from metatune_torch.training.gauss_newton import attenuation_hook, gauss_newton_matrix

CONF = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "conf")
TINY = ["task.duration=0.25", "task.kinds=[circle_2d,figure8]", "trainer.batch=2", "trainer.val_batch=2",
        "trainer.val_every=2", "trainer.checkpoint_every=2", "trainer.progress=false", "logger=none"]


def compose_cfg(*overrides):
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        return compose(config_name="train", overrides=list(TINY) + list(overrides))


def params_of(trainer):
    return [p.detach().clone() for p in trainer.tunable.parameters()]


@pytest.mark.parametrize("mode,gn", [("metatune", False), ("adj_fixed", False), ("adj_adaptive", False),
                                     ("dt_base", False), ("dt_fixed", False), ("dt_adaptive_history", False),
                                     ("dt_adaptive_ctg", False), ("metatune", True), ("adj_fixed", True)])
def test_each_mode_runs_and_exports(tmp_path, mode, gn):
    cfg = compose_cfg(f"mode={mode}", "trainer.steps=2", f"trainer.gauss_newton={str(gn).lower()}")
    trainer = build_trainer(cfg, str(tmp_path))
    before = params_of(trainer)
    res = trainer.fit()
    assert res["finished"] and res["steps"] == 2
    assert any((a - b).abs().max() > 0 for a, b in zip(before, params_of(trainer))), "parameters did not move"
    assert os.path.isfile(tmp_path / "checkpoint.pt")
    art = load_artefact(res["artefact"])
    assert art.mode == mode and art.is_policy == (mode == "metatune")
    if mode in ("adj_adaptive", "dt_adaptive_history", "dt_adaptive_ctg"):
        assert art.gains.shape == (5, 18)  # 0.25 s / (10 × 5 ms)
    if mode == "dt_base":  # DiffTune's baseline tunes the controller only
        torch.testing.assert_close(art.gains[0, 12:], torch.tensor(DEFAULT_GAINS[12:], dtype=art.gains.dtype),
                                   rtol=1e-5, atol=0)


def test_gauss_newton_attenuation_shrinks_an_update_the_loss_cannot_see(loop):
    """On a level circle at constant heading with no torque disturbance and no noise the yaw
    channel barely moves (only through the tilt's coupling), so the rollout hardly sees k_R,z:
    H is ~1e-5 of its largest entry there. A gradient with a component along the rollout's
    least-seen direction loses (almost all of) that component and keeps the well-excited one
    (with the latency, lag and drag of the training plant, k_R,z couples to other gains,
    so the least-seen direction is a mix rather than k_R,z alone)."""
    tasks = make_tasks(["circle_2d"] * 2, [2.0, 3.0], [WindProfile(force=1.0, force_dir=(1.0, 0.0, 0.0))] * 2, 120,
                       noise=SensorNoise(0, 0, 0))
    gains = default_gains(2, 1)
    H = gauss_newton_matrix(loop, gains, tasks)
    assert H.shape == (2, 1, 18, 18)
    kRz = GAIN_NAMES.index("kR_z")
    assert float(H[..., kRz, kRz].abs().max()) < 1e-4 * float(H.diagonal(dim1=-2, dim2=-1).max())
    hook = attenuation_hook(gains, H, GainBounds.default(), rel_eps=1e-3)
    lo, hi = GainBounds.default().tensors(gains)
    D = (gains - lo) * (hi - gains) / (hi - lo)
    lam, V = torch.linalg.eigh(D.unsqueeze(-1) * H * D.unsqueeze(-2))
    top, low = V[..., -1], V[..., 0]  # best- and least-excited directions, in the optimizer's coordinates
    assert float(lam[..., 0].max()) < 1e-4 * float(lam[..., -1].min())
    g = top / D + low / D  # its gradient in gain space: one visible, one invisible component
    out = D * hook(g)   # back in the optimizer's coordinates
    assert float((out * low).sum(-1).abs().max()) < 0.05
    assert float((out * top).sum(-1).min()) > 0.99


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

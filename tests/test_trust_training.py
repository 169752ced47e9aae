"""Issue 14, findings 1-6 (training side): checkpoints are plain data and validated (a crafted
one never runs, a truncated one is one line naming it), a run dir that holds a run is never
overwritten silently, a resume with settings that would change the result is refused with
the keys listed, temp files of an interrupted write are removed, a run whose result is not
finite (or all crashed) exports nothing, and bad values fail before anything is built.

The tests through ``train.py`` stop before the model is built (preflight) except
``test_all_crashed_run_exports_nothing_and_exits_1`` and the ``build_trainer`` ones, which
train a tiny model."""
from __future__ import annotations

import os
import subprocess
import sys

import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from conftest import load_script
from metatune_torch.gains import GainBounds
from metatune_torch.training.checkpoint import (FORMAT, NAME, RESUME_MAY_CHANGE, clean_temp_files, config_diff,
                                                load_checkpoint, protect_run_dir, save_checkpoint)
from metatune_torch.training.trainer import check_config
from metatune_torch.training.tunables import BoundedGains

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CONF = os.path.join(ROOT, "conf")
TINY = ["task.duration=0.25", "task.kinds=[circle_2d,figure8]", "trainer.batch=2", "trainer.val_batch=2",
        "trainer.val_every=2", "trainer.checkpoint_every=2", "trainer.progress=false", "logger=none"]


def compose_cfg(*overrides):
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        return compose(config_name="train", overrides=list(TINY) + list(overrides))


def train_py(*args, timeout=120):
    return subprocess.run([sys.executable, "train.py", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout)


def errors_of(r):
    out = r.stdout + r.stderr
    return [line for line in out.splitlines() if "ERROR" in line], out


def fake_checkpoint(folder, *overrides, step=2):
    """A valid checkpoint as a run of ``overrides`` would have written it (no model needed)."""
    cfg = OmegaConf.to_container(compose_cfg(*overrides), resolve=True)
    tunable = BoundedGains(1, GainBounds.default())
    opt = torch.optim.Adam(tunable.parameters(), lr=cfg["optimizer"]["lr"])
    tunable.z.grad = torch.ones_like(tunable.z)
    opt.step()
    save_checkpoint(str(folder), step, tunable, opt, [{"step": 0, "val_rmse": 0.3}], cfg)
    return cfg


def test_crafted_checkpoint_is_refused_before_its_payload_can_run(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    marker = tmp_path / "PAYLOAD_RAN"

    class Payload:
        def __reduce__(self):
            return (exec, (f"open({str(marker)!r}, 'w').write('ran')",))

    torch.save({"format": FORMAT, "step": 1, "tunable": {}, "optimizer": Payload()}, str(run / NAME))
    with pytest.raises(ValueError, match=r"trainer\.resume: .*checkpoint\.pt.* holds objects other than plain data"):
        load_checkpoint(str(run))
    assert not marker.exists()
    r = train_py(f"trainer.resume={run}", f"hydra.run.dir={tmp_path / 'h'}", "logger=none")
    errs, out = errors_of(r)
    assert r.returncode == 2 and "Traceback" not in out and len(errs) == 1 and str(run / NAME) in errs[0], out[-2000:]
    assert not marker.exists()


@pytest.mark.parametrize("content", [b"", b"\x00" * 100, b"not a checkpoint at all", "half"])
def test_truncated_or_garbage_checkpoint_is_one_line_naming_the_file(tmp_path, content):
    run = tmp_path / "run"
    run.mkdir()
    if content == "half":
        fake_checkpoint(run)
        data = (run / NAME).read_bytes()
        content = data[: len(data) // 2]
    (run / NAME).write_bytes(content)
    with pytest.raises(ValueError) as e:
        load_checkpoint(str(run))
    assert str(run / NAME) in str(e.value) and "\n" not in str(e.value)
    if len(content) > 200:  # the truncated real one, through train.py: exit 2, one line, no traceback
        r = train_py(f"trainer.resume={run}", f"hydra.run.dir={tmp_path / 'h'}", "logger=none")
        errs, out = errors_of(r)
        assert r.returncode == 2 and "Traceback" not in out and len(errs) == 1, out[-2000:]
        assert str(run / NAME) in errs[0] and "truncated or corrupt" in errs[0]


def test_a_run_dir_holding_a_run_is_refused_and_left_untouched(tmp_path):
    run = tmp_path / "run"
    (run / "tb").mkdir(parents=True)
    fake_checkpoint(run, step=30)
    (run / "artefact.pt").write_bytes(b"the 30-step run's artefact")
    (run / "tb" / "events.out.tfevents.1").write_bytes(b"old events")
    before = {p: p.read_bytes() for p in run.rglob("*") if p.is_file()}
    r = train_py(f"hydra.run.dir={run}", "trainer.steps=2", "logger=none")
    errs, out = errors_of(r)
    assert r.returncode == 2 and len(errs) == 1 and "already holds a run" in errs[0], out[-2000:]
    assert "checkpoint.pt" in errs[0] and "trainer.resume=" in errs[0] and "trainer.overwrite=true" in errs[0]
    after = {p: p.read_bytes() for p in run.rglob("*") if p.is_file() and ".hydra" not in p.parts
             and p.name != "train.log"}
    assert after == before
    with pytest.raises(ValueError, match="exclude each other"):
        protect_run_dir(str(run), str(run), True)
    protect_run_dir(str(run), None, overwrite=True)  # explicit: the old run's files go first
    assert not (run / "checkpoint.pt").exists() and not (run / "artefact.pt").exists() and not (run / "tb").exists()
    protect_run_dir(str(run), None, overwrite=False)  # now empty of runs: accepted


def test_resume_with_settings_that_change_the_result_is_refused_listing_them(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    saved = fake_checkpoint(run, "optimizer.lr=0.001", "seed=0")
    changed = OmegaConf.to_container(compose_cfg("optimizer.lr=0.002", "trainer.batch=4", "seed=5"), resolve=True)
    diff = config_diff(saved, changed)
    keys = sorted(d.split(":")[0] for d in diff)
    assert keys == ["optimizer.lr", "seed", "trainer.batch"], diff
    allowed = OmegaConf.to_container(compose_cfg("trainer.steps=50", f"trainer.resume={run}", "trainer.stop_after=3",
                                                 "trainer.val_every=5"), resolve=True)
    assert config_diff(saved, allowed) == []  # RESUME_MAY_CHANGE: how long, when to validate, ...
    assert "trainer.steps" in RESUME_MAY_CHANGE
    r = train_py(*TINY, f"trainer.resume={run}", "optimizer.lr=0.002", "trainer.batch=4", "seed=5",
                 f"hydra.run.dir={tmp_path / 'h'}")
    errs, out = errors_of(r)
    assert r.returncode == 2 and len(errs) == 1 and "Traceback" not in out, out[-2000:]
    assert "optimizer.lr: 0.001 -> 0.002" in errs[0] and "trainer.batch: 2 -> 4" in errs[0] and "seed: 0 -> 5" in errs[0]
    assert load_checkpoint(str(run))["step"] == 2  # the run is untouched


def test_temp_files_of_an_interrupted_write_are_removed_on_the_next_start(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    for i in range(6):  # six kills mid-write
        (run / f".tmp-{i}abc.pt").write_bytes(b"partial")
    (run / "keep.pt").write_bytes(b"not ours")
    assert len(clean_temp_files(str(run))) == 6
    assert sorted(p.name for p in run.iterdir()) == ["keep.pt"]
    (run / ".tmp-late.pt").write_bytes(b"partial")
    load_script('train.py').preflight(compose_cfg(), str(run))  # what train.py runs first
    assert not (run / ".tmp-late.pt").exists() and (run / "keep.pt").exists()


@pytest.mark.parametrize("override,field", [
    ("optimizer.lr=inf", "optimizer.lr must be finite"), ("optimizer.lr=0", "optimizer.lr must be a finite number > 0"),
    ("optimizer.lr=nan", "optimizer.lr must be finite"), ("policy.hidden=0", "policy.hidden must be an integer >= 1"),
    ("policy.period_steps=0", "policy.period_steps must be an integer >= 1"),
    ("trainer.path=fast", "trainer.path must be one of"), ("trainer.grad_clip=-1", "trainer.grad_clip"),
    ("dt=0", "dt must be a finite number > 0"), ("seed=-3", "seed must be an integer >= 0"),
    ("eso.alpha1=2", "eso.alpha1"), ("trainer.overwrite=maybe", "trainer.overwrite must be true or false"),
])
def test_bad_values_fail_before_anything_is_built(tmp_path, override, field):
    with pytest.raises(ValueError, match=field.replace(".", r"\.").replace("(", r"\(")):
        check_config(OmegaConf.to_container(compose_cfg(override), resolve=True))


def test_bad_values_through_train_py_are_one_line_and_nothing_is_written(tmp_path):
    run = tmp_path / "run"
    r = train_py("optimizer.lr=inf", f"hydra.run.dir={run}", "logger=tensorboard")
    errs, out = errors_of(r)
    assert r.returncode == 2 and len(errs) == 1 and "Traceback" not in out, out[-1500:]
    assert "optimizer.lr must be finite" in errs[0]
    assert not (run / "tb").exists() and not (run / "checkpoint.pt").exists()  # before the writer and the loop
    preflight = load_script('train.py').preflight
    for override in ("policy.hidden=0", "trainer.path=fast", "policy.period_steps=0"):
        with pytest.raises(ValueError, match=override.split("=")[0].replace(".", r"\.")):
            preflight(compose_cfg(override), str(tmp_path / "x"))


def test_all_crashed_run_exports_nothing_and_exits_1(tmp_path):
    """Trains a tiny model (fails while the model is being rebuilt; passes when it lands)."""
    run = tmp_path / "run"
    r = train_py("mode=adj_fixed", "task.speed=[100,100]", "task.kinds=[circle_2d]", "trainer.steps=2",
                 f"hydra.run.dir={run}", *TINY, timeout=300)
    errs, out = errors_of(r)
    assert r.returncode == 1, out[-2000:]
    assert len(errs) == 1 and "no artefact exported" in errs[0] and "every validation task crashed" in errs[0]
    assert "artefact=none" in r.stdout and not (run / "artefact.pt").exists()


def test_non_finite_parameters_stop_the_run_and_export_nothing(tmp_path, monkeypatch):
    """Trains a tiny model (see above)."""
    from metatune_torch.training.build import build_trainer

    trainer = build_trainer(compose_cfg("mode=adj_fixed", "trainer.steps=4", "trainer.checkpoint_every=1"),
                            str(tmp_path))
    real = trainer.train_step

    def poisoned(step):  # what optimizer.lr=inf did: the update turns the parameters into NaN
        m = real(step)
        if step == 2:
            with torch.no_grad():
                next(trainer.tunable.parameters()).fill_(float("nan"))
        return m

    monkeypatch.setattr(trainer, "train_step", poisoned)
    res = trainer.fit()
    assert not res["finished"] and "non-finite" in res["refused"] and "artefact" not in res
    assert not (tmp_path / "artefact.pt").exists()
    ck = load_checkpoint(str(tmp_path))
    assert ck["step"] == 2 and all(bool(torch.isfinite(v).all()) for v in ck["tunable"].values())


def test_trainer_itself_refuses_an_occupied_run_dir_and_a_changed_resume(tmp_path):
    """Builds tiny trainers (see above)."""
    from metatune_torch.training.build import build_trainer

    killed = build_trainer(compose_cfg("mode=adj_fixed", "trainer.steps=4", "trainer.stop_after=2"), str(tmp_path))
    killed.fit()
    with pytest.raises(ValueError, match="already holds a run"):
        build_trainer(compose_cfg("mode=adj_fixed", "trainer.steps=4"), str(tmp_path))
    with pytest.raises(ValueError, match=r"optimizer\.lr: 0\.001 -> 0\.01"):
        build_trainer(compose_cfg("mode=adj_fixed", "trainer.steps=4", "optimizer.lr=0.01",
                                  f"trainer.resume={tmp_path}"), str(tmp_path / "other"))
    resumed = build_trainer(compose_cfg("mode=adj_fixed", "trainer.steps=6", f"trainer.resume={tmp_path}"),
                            str(tmp_path / "other"))
    assert resumed.step == 2

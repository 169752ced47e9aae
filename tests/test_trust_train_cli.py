"""Issue 24 ("Trust II"), items 1-5 and 12: training driven from a shell, as a user types it.

Every test runs ``train.py`` in a subprocess and asserts on its exit code and the exact line it
prints. The runs are tiny (2 tasks of 20 steps, eager path: a cold compile would cost more
than the whole run); waits for a running training are for files it writes, bounded in time.

1. resume from the command line (finished, ``kill -9``, Ctrl-C), bit-identical to a run never
   interrupted; 2. ``trainer.overwrite=true`` checks the new run before removing the old one;
3. one training per run dir (a lock), a refused run leaves the other's ``.hydra/`` alone;
4. unknown keys are refused; 5. bad values, a run too big for memory, an unwritable run dir
and a full disk are one line, never a traceback; 12. ``policy.init_from`` is named as such.
"""
from __future__ import annotations

import fcntl
import json
import os
import re
import resource
import shutil
import signal
import subprocess
import sys
import time

import pytest
import torch

from metatune_torch.artefact import load_artefact
from metatune_torch.training.checkpoint import NAME, load_checkpoint
from metatune_torch.training.preflight import accepted_keys, config_structure
from metatune_torch.training.run_dir import LOCK_NAME

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# the smallest run that trains, validates, checkpoints and exports: 2 tasks × 20 steps (0.1 s)
FAST = ["experiment=quick_fixed", "trainer.path=eager", "task.duration=0.1", "trainer.batch=2", "trainer.val_batch=2",
        "trainer.val_every=2", "trainer.checkpoint_every=1", "trainer.progress=false"]
STEPS = 6  # the reference run; a killed run is resumed to this many steps
LINE = re.compile(r"^\[[^\]]+\]\[[^\]]+\]\[(ERROR|WARNING)\] - (.*)$")
WAIT_S = 600  # bound on waiting for a training to write its first checkpoint (a loaded machine is slow)


def train_py(*args, timeout=900, **kw):
    return subprocess.run([sys.executable, "train.py", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout, **kw)


def start(run, *args, **kw):
    """A training in the background, its output in files beside ``run``."""
    out = open(f"{run}.out", "w")
    err = open(f"{run}.err", "w")
    try:
        return subprocess.Popen([sys.executable, "train.py", *FAST, "logger=none", f"hydra.run.dir={run}", *args],
                                cwd=ROOT, stdout=out, stderr=err, text=True, **kw)
    finally:
        out.close()
        err.close()


def wait_for_checkpoint(proc, run):
    """Until ``run/checkpoint.pt`` exists (the training is past its first step); bounded."""
    deadline = time.monotonic() + WAIT_S
    while not os.path.exists(os.path.join(run, NAME)):
        assert proc.poll() is None, f"the training ended early ({proc.returncode}): {open(f'{run}.err').read()[-2000:]}"
        assert time.monotonic() < deadline, f"no checkpoint after {WAIT_S} s"
        time.sleep(0.05)


def one_line(r, level="ERROR"):
    """The one message on stderr (the only line there), without its log prefix."""
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert "Traceback" not in r.stdout + r.stderr, r.stdout[-2000:] + r.stderr[-3000:]
    assert len(lines) == 1, r.stderr[-3000:]
    m = LINE.match(lines[0])
    assert m and m.group(1) == level, lines[0]
    return m.group(2)


def final_line(r):
    lines = [ln for ln in r.stdout.splitlines() if ln.startswith("final: ")]
    assert len(lines) == 1, r.stdout[-2000:] + r.stderr[-2000:]
    return lines[0]


def state_of(run):
    """The trained tensors: the checkpoint's parameters and optimizer moments, the artefact's gains."""
    ck = load_checkpoint(str(run))
    opt = [t for s in ck["optimizer"]["state"].values() for t in s.values() if isinstance(t, torch.Tensor)]
    return ck["step"], list(ck["tunable"].values()) + opt + [load_artefact(os.path.join(run, "artefact.pt")).gains]


def assert_same_state(run, reference):
    step, got = state_of(run)
    ref_step, want = state_of(reference)
    assert step == ref_step == STEPS
    assert len(got) == len(want) and all(torch.equal(a, b) for a, b in zip(got, want))


def files_of(run, skip=("train.log", LOCK_NAME)):
    return {str(p.relative_to(run)): p.read_bytes() for p in run.rglob("*") if p.is_file() and p.name not in skip}


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """A run of STEPS steps never interrupted."""
    run = tmp_path_factory.mktemp("reference") / "run"
    r = train_py(*FAST, "logger=none", f"trainer.steps={STEPS}", f"hydra.run.dir={run}")
    assert r.returncode == 0, r.stderr[-3000:]
    assert final_line(r).endswith(f"steps={STEPS} artefact={run}/artefact.pt")
    return run


def test_resume_as_the_readme_writes_it_continues_a_finished_run(tmp_path, reference):
    """Item 1: ``python train.py trainer.resume=<run dir>``, nothing else: the run's own settings
    come from its checkpoint (the command line's defaults are another mode, another batch...)."""
    run = tmp_path / "run"
    shutil.copytree(reference, run)
    hydra_before = files_of(run / ".hydra")
    r = train_py(f"trainer.resume={run}")
    assert r.returncode == 0, r.stderr[-3000:]
    assert final_line(r).endswith(f"steps={STEPS} artefact={run}/artefact.pt")
    assert r.stderr.strip() == ""
    assert_same_state(run, reference)
    after = files_of(run / ".hydra")
    assert {k: v for k, v in after.items() if not k.startswith("resume_")} == hydra_before  # the run's own kept
    resumed = [v for k, v in after.items() if k.startswith("resume_") and k.endswith("/overrides.yaml")]
    assert len(resumed) == 1 and f"trainer.resume={run}" in resumed[0].decode()  # and the resume's beside them


def test_kill_9_then_resume_equals_an_uninterrupted_run_and_a_second_training_is_refused(tmp_path, reference):
    """Items 1 and 3: a second training into a run dir in use is refused in one line (exit 2)
    and leaves the first one's ``.hydra/`` as it was; after ``kill -9`` the lock is gone and a
    resume continues to the same tensors, bit for bit, as a run never killed. (The first
    training is stopped, SIGSTOP, once past its first step, so that the refused runs' start-up
    time cannot carry it past the reference's STEPS; the kill may land mid-checkpoint.)"""
    run = tmp_path / "run"
    a = start(run, "trainer.steps=200")
    try:
        wait_for_checkpoint(a, run)
        a.send_signal(signal.SIGSTOP)  # held where it is (lock and all) while the others are refused
        hydra_before = files_of(run / ".hydra")
        assert set(hydra_before) == {"config.yaml", "hydra.yaml", "overrides.yaml"}
        for what, extra in (("hydra.run.dir", ["trainer.overwrite=true", f"hydra.run.dir={run}"]),
                            ("trainer.resume", [f"trainer.resume={run}"])):
            r = train_py(*FAST, "logger=none", *extra)
            assert r.returncode == 2, r.stderr[-3000:]
            msg = one_line(r)
            assert msg.startswith(f"{what}={run}: another training is running in this run dir (pid {a.pid} on "), msg
            assert msg.endswith("); wait for it to end or choose another hydra.run.dir"), msg
            assert files_of(run / ".hydra") == hydra_before
        assert a.poll() is None  # the first training is there, undisturbed
    finally:
        a.kill()
        a.wait(timeout=60)
    assert a.returncode == -signal.SIGKILL
    killed_at = load_checkpoint(str(run))["step"]
    assert 1 <= killed_at < STEPS, f"killed at step {killed_at}: too late to test a resume (machine too slow?)"
    r = train_py(f"trainer.resume={run}", f"trainer.steps={STEPS}")
    assert r.returncode == 0, r.stderr[-3000:]
    assert final_line(r).endswith(f"steps={STEPS} artefact={run}/artefact.pt")
    assert_same_state(run, reference)
    assert files_of(run / ".hydra").items() >= hydra_before.items()  # the run's own .hydra/ kept


def test_ctrl_c_checkpoints_the_step_it_stopped_on_and_exits_130(tmp_path, reference):
    """Item 1: SIGINT during training: exit 130, one line on stderr naming the checkpoint's step
    (no traceback), and the resume ends bit-identical to a run never interrupted."""
    run = tmp_path / "run"
    a = start(run, "trainer.steps=200", preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        wait_for_checkpoint(a, run)
        a.send_signal(signal.SIGINT)
        a.wait(timeout=WAIT_S)
    finally:
        if a.poll() is None:
            a.kill()
            a.wait()
    r = subprocess.CompletedProcess(a.args, a.returncode, open(f"{run}.out").read(), open(f"{run}.err").read())
    assert r.returncode == 130, r.stderr[-3000:]
    step = load_checkpoint(str(run))["step"]
    assert one_line(r, "WARNING") == (f"interrupted (Ctrl-C) at step {step} of 200: {run}/{NAME} holds step {step}; "
                                      f"continue with trainer.resume={run}")
    assert 1 <= step < STEPS, f"interrupted at step {step}: too late to test a resume (machine too slow?)"
    assert not any(p.name.startswith(".tmp-") for p in run.iterdir())
    # the form: the whole command line again, plus trainer.resume and hydra.run.dir
    r = train_py(*FAST, "logger=none", f"trainer.steps={STEPS}", f"trainer.resume={run}", f"hydra.run.dir={run}")
    assert r.returncode == 0, r.stderr[-3000:]
    assert_same_state(run, reference)


def test_a_run_dir_another_process_holds_is_refused_before_hydra_writes_there(tmp_path):
    """Item 3: the lock, whoever holds it (here this test: a training that has not written
    anything yet, the case two trainings started 15 s apart both passed): nothing is written."""
    run = tmp_path / "run"
    run.mkdir()
    with open(run / LOCK_NAME, "w+") as f:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        f.write("pid 4242 on elsewhere since 2026-01-01 00:00:00\n")
        f.flush()
        r = train_py(*FAST, "logger=tensorboard", f"hydra.run.dir={run}")
    assert r.returncode == 2, r.stderr[-3000:]
    assert one_line(r) == (f"hydra.run.dir={run}: another training is running in this run dir (pid 4242 on "
                           "elsewhere since 2026-01-01 00:00:00); wait for it to end or choose another hydra.run.dir")
    assert sorted(os.listdir(run)) == [LOCK_NAME]  # no .hydra/, no train.log, no tb/


def test_overwrite_checks_the_new_run_before_it_removes_the_old_one(tmp_path):
    """Item 2: with a bad new config the old run (checkpoint, artefact, tb/, .hydra/) stays as it
    was; a good one replaces it, and tb/ then holds the new run's events only."""
    run = tmp_path / "run"
    r = train_py(*FAST, "trainer.steps=2", "logger=tensorboard", f"hydra.run.dir={run}")
    assert r.returncode == 0, r.stderr[-3000:]
    old = files_of(run)
    old_events = sorted(p.name for p in (run / "tb").iterdir())
    assert {"checkpoint.pt", "artefact.pt", ".hydra/config.yaml"} <= set(old) and len(old_events) == 1
    task_keys = accepted_keys(config_structure(os.path.join(ROOT, "conf"))["tree"]["task"])
    for bad, msg in (("vehicle.mass=0", "vehicle.mass must be a finite number > 0 kg, got 0"),
                     ("+task.foo=1", f"unknown setting: task.foo (task has {', '.join(task_keys)}) (python train.py "
                                     "--help lists the settings)"),
                     ("task.speed=[1e9]", "task.speed must be [lo, hi] with 0 <= lo <= hi <= 100 m/s, got "
                                          "[1000000000.0]"),
                     # refused by the trainer itself, after build_trainer has opened its TensorBoard writer
                     ("+optimizer.betas=[1.5,0.999]", "optimizer: Invalid beta parameter at index 0: 1.5")):
        r = train_py(*FAST, "trainer.steps=2", "logger=tensorboard", "trainer.overwrite=true", f"hydra.run.dir={run}",
                     bad)
        assert r.returncode == 2, r.stderr[-3000:]
        assert one_line(r) == f"bad configuration: {msg}"
        assert files_of(run) == old, bad
    r = train_py(*FAST, "trainer.steps=3", "logger=tensorboard", "trainer.overwrite=true", f"hydra.run.dir={run}")
    assert r.returncode == 0, r.stderr[-3000:]
    assert one_line(r, "WARNING") == (f"trainer.overwrite=true: removed the previous run's checkpoint.pt, "
                                      f"artefact.pt, tb/ from {run}")
    events = sorted(p.name for p in (run / "tb").iterdir())
    assert len(events) == 1 and events != old_events
    assert load_checkpoint(str(run))["step"] == 3 and files_of(run)["artefact.pt"] != old["artefact.pt"]


@pytest.mark.parametrize("override", ["+foo=1", "+policy.foo=1", "+logger.foo=1"])
def test_unknown_keys_are_refused_naming_them(tmp_path, override):
    """Item 4: a key neither conf/ nor the constructor of its group knows."""
    run = tmp_path / "run"
    r = train_py(*FAST, "logger=none", f"hydra.run.dir={run}", override)
    assert r.returncode == 2, r.stderr[-3000:]
    key = override[1:].split("=")[0]
    tree = config_structure(os.path.join(ROOT, "conf"))["tree"]
    where, level = (key.split(".")[0], tree[key.split(".")[0]]) if "." in key else ("the top level", tree)
    accepted = accepted_keys(level)
    assert one_line(r) == (f"bad configuration: unknown setting: {key} ({where} has {', '.join(accepted)}) "
                           "(python train.py --help lists the settings)")
    assert not (run / NAME).exists() and not (run / ".hydra").exists()


@pytest.mark.parametrize("override,message", [
    ("optimizer.lr=1e300", "optimizer.lr must be a finite number > 0 and <= 10 (Adam moves each parameter by about lr "
                           "per step), got 1e+300"),
    ("task.speed=[1e9,1e9]", "task.speed must be [lo, hi] with 0 <= lo <= hi <= 100 m/s, got [1000000000.0, "
                             "1000000000.0]"),
    ("task.speed=[1e9]", "task.speed must be [lo, hi] with 0 <= lo <= hi <= 100 m/s, got [1000000000.0]"),
    ("task.duration=1e9", re.compile(
        r"the run's tasks and trajectories need about [\d.]+ PB of memory \(task\.duration=1000000000\.0 s at dt=0\.005 s \(N = 200000000000 "
        r"steps\), trainer\.batch=2, trainer\.val_batch=2, dtype=float32\) but [\d.]+ [KMGT]?B are available \(.+\): "
        r"shorten task\.duration or lower trainer\.batch / trainer\.val_batch")),
    ("trainer.batch=100000000", re.compile(
        r"the run's tasks and trajectories need about [\d.]+ [TP]B of memory \(task\.duration=0\.1 s at dt=0\.005 s \(N = 20 steps\), "
        r"trainer\.batch=100000000, trainer\.val_batch=2, dtype=float32\) but [\d.]+ [KMGT]?B are available \(.+\): "
        r"shorten task\.duration or lower trainer\.batch / trainer\.val_batch")),
    ("policy.init_from=MISSING", "policy.init_from: no such file 'MISSING'"),
])
def test_bad_values_are_one_line_naming_the_field(tmp_path, override, message):
    """Items 5 and 12: each used to end in a traceback (or tried to allocate 1.6 TB); now one
    line, exit 2, before anything is built or written."""
    run = tmp_path / "run"
    override = override.replace("MISSING", str(tmp_path / "missing.pt"))
    extra = ["mode=metatune"] if override.startswith("policy.") else []
    r = train_py(*FAST, "logger=none", f"hydra.run.dir={run}", override, *extra)
    assert r.returncode == 2, r.stderr[-3000:]
    msg = one_line(r)
    if isinstance(message, str):
        assert msg == "bad configuration: " + message.replace("MISSING", str(tmp_path / "missing.pt"))
    else:
        assert message.fullmatch(msg[len("bad configuration: "):]) and msg.startswith("bad configuration: "), msg
    assert not (run / NAME).exists() and not (run / ".hydra").exists()


def test_a_read_only_run_dir_is_one_line(tmp_path):
    """Item 5: a run dir that cannot be written. As root (who may write anywhere else) the
    folder is bind-mounted read-only in a mount namespace of the training's own."""
    run = tmp_path / "ro"
    run.mkdir()
    cmd = [sys.executable, "train.py", *FAST, "logger=none", f"hydra.run.dir={run}"]
    if os.geteuid() == 0:
        if not (shutil.which("unshare") and shutil.which("mount")):
            pytest.skip("root without unshare/mount: cannot make a folder read-only for root")
        probe = subprocess.run(["unshare", "-m", "true"], capture_output=True)
        if probe.returncode:
            pytest.skip("no mount namespaces here (unshare -m failed)")
        cmd = ["unshare", "-m", "sh", "-c", 'mount --bind "$0" "$0" && mount -o remount,bind,ro "$0" && exec "$@"',
               str(run), *cmd]
        reason = "Read-only file system"
    else:
        run.chmod(0o555)
        reason = "Permission denied"
    try:
        r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=900)
    finally:
        run.chmod(0o755)
    assert r.returncode == 2, r.stderr[-3000:]
    assert one_line(r) == f"hydra.run.dir={run}: cannot write there ({reason})"
    assert os.listdir(run) == []


def _file_size_limit(limit):
    def set_limit():  # Python ignores SIGXFSZ: a write past the limit fails with EFBIG, as a full disk with ENOSPC
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
    return set_limit


def test_a_full_disk_at_start_and_mid_run_is_one_line(tmp_path, reference):
    """Item 5: writes that fail (a file size limit, RLIMIT_FSIZE, in the training's process:
    the same failing write(2) a full disk gives, EFBIG instead of ENOSPC). At the start: the
    run dir is refused. Mid-run: the first checkpoint cannot be written; the run stops, exit
    1, saying what is kept, no temporary file left behind."""
    run = tmp_path / "full0"
    r = train_py(*FAST, "logger=none", f"hydra.run.dir={run}", preexec_fn=_file_size_limit(0))
    assert r.returncode == 2, r.stderr[-3000:]
    assert one_line(r) == f"hydra.run.dir={run}: cannot write there (File too large)"

    sizes = {k: len(v) for k, v in files_of(reference).items()}
    startup = max(v for k, v in sizes.items() if k.startswith(".hydra/"))
    limit = (startup + sizes[NAME]) // 2  # room for .hydra/ and the log, not for a checkpoint
    assert startup < limit < sizes[NAME], sizes
    run = tmp_path / "full"
    r = train_py(*FAST, "logger=none", f"hydra.run.dir={run}", preexec_fn=_file_size_limit(limit))
    assert r.returncode == 1, r.stderr[-3000:]
    assert one_line(r) == (f"the run stopped at step 1: a write failed ({run}/{NAME}: File too large); no checkpoint "
                           "was written")
    assert not (run / NAME).exists() and not any(p.name.startswith(".tmp-") for p in run.iterdir())


# -- the same rules in-process (no training): what must pass, and how a resume is composed --------
def compose_plain(*overrides):
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf
    with initialize_config_dir(config_dir=os.path.join(ROOT, "conf"), version_base="1.3"):
        return OmegaConf.to_container(compose(config_name="train", overrides=list(overrides)), resolve=True)


def test_keys_that_conf_or_their_constructor_know_are_accepted():
    """Item 4, the other side: a parameter of the group's constructor that conf/ does not list
    (Adam's weight_decay), a node conf/ leaves null (gain_bounds), an experiment's keys."""
    from metatune_torch.training.preflight import check_unknown_keys
    st = config_structure(os.path.join(ROOT, "conf"))
    for ov in (["+optimizer.weight_decay=0.01"], ["experiment=quick", "logger=none"],
               ["gain_bounds={lo:[0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0],hi:[1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1]}"]):
        check_unknown_keys(compose_plain(*ov), st)
    with pytest.raises(ValueError, match=r"^unknown settings: task\.noise\.bar \(task\.noise has att, pos, rate\); "
                                         r"optimizer\.foo \(optimizer has amsgrad, betas, [a-z_, ]*weight_decay\) "):
        check_unknown_keys(compose_plain("+optimizer.foo=1", "+task.noise.bar=2"), st)


def test_a_resume_runs_with_its_checkpoints_settings_and_those_given():
    """Item 1: the command line's defaults are not the run's; what is given is applied on top of
    the checkpoint's config (and refused if it would change the result); under torchrun each
    rank keeps its own GPU."""
    from metatune_torch.training.preflight import resume_config
    from metatune_torch.training.trainer import resume_diff
    st = config_structure(os.path.join(ROOT, "conf"))
    saved = compose_plain(*FAST, "trainer.steps=200", "device=cuda:0")
    given = ["trainer.resume=/runs/a", "trainer.steps=9"]
    eff = resume_config(saved, compose_plain(*given), given, st, local_rank=1)
    want = {**saved, "device": "cuda:1", "trainer": {**saved["trainer"], "resume": "/runs/a", "steps": 9}}
    assert eff == want and eff["mode"] == "adj_fixed" and eff["task"]["duration"] == 0.1
    assert resume_diff({"config": saved}, eff, None) == []  # cuda:1 is rank 1's cuda:0
    given = ["trainer.resume=/runs/a", "optimizer.lr=0.5", "task=default"]
    eff = resume_config(saved, compose_plain(*given), given, st)
    assert [d.split(":")[0] for d in resume_diff({"config": saved}, eff, None)] == [
        "optimizer.lr", "task.duration", "task.kinds"] and eff["optimizer"]["lr"] == 0.5
    given = ["experiment=quick_fixed", "trainer.resume=/runs/a"]  # a group at the root: the whole command line
    assert resume_config(saved, compose_plain(*given), given, st) == compose_plain(*given)


def test_the_memory_check_refuses_what_does_not_fit_and_passes_what_does():
    """Item 5: the estimate grows with B·N (here: N), and the refusal names what drives it."""
    from metatune_torch.training.preflight import check_memory, memory_estimate
    cfg = compose_plain(*FAST)
    est = memory_estimate(cfg)["total"]
    assert memory_estimate(compose_plain(*FAST, "task.duration=10"))["total"] == pytest.approx(100 * est, rel=1e-6)
    check_memory(cfg, available=est)  # fits exactly
    with pytest.raises(ValueError, match=r"need about .* \(task\.duration=0\.1 s at dt=0\.005 s \(N = 20 steps\), "
                                         r"trainer\.batch=2, trainer\.val_batch=2, dtype=float32\) but .* are available"):
        check_memory(cfg, available=est - 1)


def test_multirun_runs_every_job_and_reports_the_failed(tmp_path):
    """11 (for train.py): a bad job in a Hydra multirun is reported and the next job still runs."""
    sweep = tmp_path / "sweep"
    r = train_py("-m", *FAST, "logger=none", "trainer.steps=2", f"hydra.sweep.dir={sweep}", "vehicle.mass=0,1.0")
    assert r.returncode == 2, r.stdout[-2000:] + r.stderr[-3000:]
    assert "Traceback" not in r.stdout + r.stderr, r.stderr[-3000:]
    assert re.search(r"multirun: 2 job\(s\) run, 1 failed: #0 exit 2 \([^)]*vehicle\.mass=0\): bad configuration: "
                     r"vehicle\.mass", r.stdout + r.stderr), r.stdout[-3000:]
    assert len([ln for ln in r.stdout.splitlines() if ln.startswith("final: ")]) == 1, r.stdout[-2000:]
    jobs = json.load(open(sweep / "multirun_summary.json"))["jobs"]
    assert [j["exit"] for j in jobs] == [2, 0], jobs
    assert os.path.exists(os.path.join(jobs[1]["dir"], "artefact.pt"))


def test_a_run_started_with_overwrite_resumes_with_the_readmes_command(tmp_path):
    """``make train`` / ``make paper`` / ``make hil`` start their runs with trainer.overwrite=true;
    ``python train.py trainer.resume=<run dir>`` used to take that setting from the checkpoint
    and refuse itself ("trainer.overwrite=true and trainer.resume exclude each other")."""
    run = tmp_path / "run"
    r = train_py(*FAST, "logger=none", "trainer.steps=2", "trainer.overwrite=true", f"hydra.run.dir={run}")
    assert r.returncode == 0, r.stderr[-3000:]
    r = train_py(f"trainer.resume={run}", "trainer.steps=4")
    assert r.returncode == 0, r.stderr[-3000:]
    assert final_line(r).endswith(f"steps=4 artefact={run}/artefact.pt")
    assert load_checkpoint(str(run))["step"] == 4
    r = train_py(f"trainer.resume={run}", "trainer.overwrite=true")  # given on the resume itself: still refused
    assert r.returncode == 2 and "exclude each other" in one_line(r), r.stderr[-3000:]

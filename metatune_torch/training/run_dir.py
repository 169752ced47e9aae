"""A training's run dir: one training at a time, writable, not holding another run.

``train.py`` applies :func:`guard_run_dir` before Hydra writes anything into the run dir (the
Hydra callback :class:`RunDirGuard`, ``hydra.callbacks`` in ``conf/train.yaml``; Hydra's
own ``.hydra/`` output is off there and ``train.py`` writes it once the run can start), and
again in the job (multirun jobs, and calls of ``train.preflight`` without the Hydra app).

The lock is ``flock`` on ``<run dir>/.train.lock``, held for the process's lifetime: the
kernel drops it however the process ends (``kill -9`` included), so a stale lock never
blocks a resume. The file names the holder (pid, host, start time) for the refusal.
"""
from __future__ import annotations

import errno
import fcntl
import logging
import os
import socket
import sys
import tempfile
import time

from omegaconf import OmegaConf

from .checkpoint import RunDirError, protect_run_dir

log = logging.getLogger("train")

LOCK_NAME = ".train.lock"
_held: dict = {}  # realpath of a locked run dir -> the lock file's descriptor (kept open: the lock)

# hydra.run.dir's default is the resumed run's folder when trainer.resume is given
OmegaConf.register_new_resolver("resume_or", lambda resume, default: resume if resume else default, replace=True)


def _holder(fd: int) -> str:
    try:
        text = os.pread(fd, 300, 0).decode("utf-8", "replace").strip()
    except OSError:
        text = ""
    return text or "holder unknown"


def lock_run_dir(folder: str, what: str):
    """Create ``folder`` if needed and take its lock without waiting (kept until the process
    ends). Raises :class:`RunDirError` naming ``what``, the setting that chose the folder, if
    another process holds it or the folder cannot be written."""
    real = os.path.realpath(folder)
    if real in _held:
        return
    try:
        os.makedirs(folder, exist_ok=True)
        fd = os.open(os.path.join(folder, LOCK_NAME), os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
    except OSError as e:
        raise RunDirError(f"{what}={folder}: cannot write there ({e.strerror})") from None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as e:
        holder = _holder(fd)
        os.close(fd)
        if e.errno in (errno.EWOULDBLOCK, errno.EACCES):
            raise RunDirError(f"{what}={folder}: another training is running in this run dir ({holder}); wait "
                              "for it to end or choose another hydra.run.dir") from None
        raise RunDirError(f"{what}={folder}: cannot lock the run dir ({e.strerror})") from None
    try:  # also the write probe: a folder we cannot write a line into fails here, not mid-run
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"pid {os.getpid()} on {socket.gethostname()} since {time.strftime('%Y-%m-%d %H:%M:%S')}\n"
                  .encode(), 0)
        probe_fd, probe = tempfile.mkstemp(dir=folder, prefix=".tmp-probe-", suffix=".pt")  # what a checkpoint does
        os.close(probe_fd)
        os.unlink(probe)
    except OSError as e:
        os.close(fd)
        raise RunDirError(f"{what}={folder}: cannot write there ({e.strerror})") from None
    _held[real] = fd


def guard_run_dir(run_dir: str, resume, overwrite: bool) -> list:
    """Everything about the run dir that can be checked before the config is: the folder the
    training writes (``resume`` or ``run_dir``) must exist (a resume) or be creatable, be
    writable, not be in use by another training, and not hold another run unless resumed or
    ``overwrite``. Takes the lock. Returns what an ``overwrite`` will replace (nothing is
    removed here)."""
    if resume:
        if not os.path.isdir(resume):
            raise RunDirError(f"trainer.resume: no such run folder {resume!r}")
        folder, what = resume, "trainer.resume"
    else:
        folder, what = run_dir, "hydra.run.dir"
    found = protect_run_dir(folder, resume, overwrite, include_tb=True, remove=False)
    lock_run_dir(folder, what)
    # again under the lock: another training may have written its first files meanwhile
    return protect_run_dir(folder, resume, overwrite, include_tb=True, remove=False) or found


def report_early(message: str):
    """One ERROR line on stderr, formatted like the job's log, for a refusal before Hydra has
    set up the job's logging."""
    h = logging.StreamHandler(sys.stderr)
    h.setFormatter(logging.Formatter("[%(asctime)s][%(name)s][%(levelname)s] - %(message)s"))
    log.addHandler(h)
    log.propagate = False
    try:
        log.error("%s", message)
    finally:
        log.removeHandler(h)
        log.propagate = True


try:
    from hydra.experimental.callback import Callback
except ImportError:  # pragma: no cover - hydra < 1.1 has no callbacks; the job still guards
    Callback = object


class RunDirGuard(Callback):
    """Hydra callback: :func:`guard_run_dir` at the start of a single run, before Hydra
    creates the run dir, opens its log or writes anything there; a refusal is one line on
    stderr and exit 2. (Multirun jobs get their fresh folders; the job guards them.)"""

    def on_run_start(self, config, **kwargs):
        if int(os.environ.get("RANK", "0")) != 0:  # under torchrun rank 0 claims the run dir for all
            return
        try:
            t = config.get("trainer") or {}
            resume, overwrite = t.get("resume"), t.get("overwrite") is True
            run_dir = str(OmegaConf.select(config, "hydra.run.dir"))
        except Exception:  # noqa: BLE001 - a config this cannot read is the job's to report
            return
        try:
            guard_run_dir(run_dir, resume, overwrite)
        except ValueError as e:
            report_early(str(e))
            sys.exit(2)

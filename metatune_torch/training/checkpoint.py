"""Atomic, resumable checkpoints of a training run, and the run folder's protection.

``checkpoint.pt`` in the run folder holds the step counter, the tunable's and the
optimizer's state, the history of logged metrics, the config and the run's facts (mode,
seed, batch, dtype, optimizer hyper-parameters); it is plain data only (format
``metatune-checkpoint/2``), read with ``torch.load(weights_only=True)`` and validated, so a
crafted checkpoint cannot run code and a truncated one gives one line naming the file. It
is replaced atomically (write to a temporary file, fsync, rename), so a run killed at any
moment leaves the previous checkpoint intact; the temporary ``.tmp-*.pt`` a kill leaves
behind is removed on the next start (:func:`clean_temp_files`). Task batches are drawn from
``seed + step``, so the state above is all a resumed run needs to continue exactly where it
stopped. An optional ``best`` holds the best validation's step, RMSE, crash count and
parameters (``trainer.export=best``).

A run folder that already holds a run (``checkpoint.pt``, ``artefact.pt`` or TensorBoard
events in ``tb/``) is refused unless ``trainer.resume`` continues it or
``trainer.overwrite=true`` replaces it (:func:`protect_run_dir`; the old run's files are
removed by :func:`remove_run` only once the new run has been built and can start). A
resumed run must have the config it was started with except for :data:`RESUME_MAY_CHANGE`
(:func:`config_diff`).
"""
from __future__ import annotations

import fnmatch
import glob
import logging
import math
import os
import shutil

import torch

from ..artefact import TMP_PREFIX, TMP_SUFFIX, atomic_save, check_plain, safe_load

log = logging.getLogger(__name__)

NAME = "checkpoint.pt"
FORMAT = "metatune-checkpoint/2"
KEYS = ("format", "step", "tunable", "optimizer", "history", "config", "facts")
RUN_MARKERS = ("checkpoint.pt", "artefact.pt", "tb")

# config keys a resumed run may change: they do not change the trained parameters
# (how long to train, when to stop/validate/checkpoint/plot, which validation to export,
# logging, threads, and the step engine: eager and compiled give the same numbers, to 1e-14)
RESUME_MAY_CHANGE = ("trainer.steps", "trainer.stop_after", "trainer.resume", "trainer.overwrite",
                     "trainer.export", "trainer.progress", "trainer.val_every", "trainer.checkpoint_every",
                     "trainer.figures_every", "trainer.path", "logger.*", "threads")


class RunDirError(ValueError):
    """A run folder that cannot be used as asked (holds another run, is in use by another
    training, cannot be written): one line naming the folder and the setting that chose it."""


def save_checkpoint(folder: str, step: int, tunable, optimizer, history: list, config: dict, facts: dict = None,
                    best: dict = None):
    """Write ``folder/checkpoint.pt`` atomically (``artefact.atomic_save``: a write that fails,
    disk full, is an ``OSError`` naming the file; the previous checkpoint is left as it was).
    ``best`` (optional): the best validation so far, ``{"step", "rmse", "crashed", "tunable"}``,
    so a resumed run exports what an uninterrupted one would."""
    d = {"format": FORMAT, "step": int(step), "tunable": tunable.state_dict(), "optimizer": optimizer.state_dict(),
         "history": history, "config": config or {}, "facts": facts or {}}
    if best is not None:
        d["best"] = best
    atomic_save(d, os.path.join(folder, NAME))


def load_checkpoint(folder: str, what: str = "trainer.resume") -> dict:
    """Read and check ``folder/checkpoint.pt``; every problem is a one-line ``ValueError``
    naming ``what`` and the file."""
    path = os.path.join(folder, NAME)
    if not os.path.isdir(folder):
        raise ValueError(f"{what}: no such run folder {folder!r}")
    if not os.path.isfile(path):
        raise ValueError(f"{what}: no {NAME} in {folder!r}")
    d = safe_load(path, what)
    try:
        _check(d)
    except ValueError as e:
        raise ValueError(f"{what}: {path!r}: {e}") from None
    return d


def _check(d):
    if not isinstance(d, dict):
        raise ValueError(f"not a {FORMAT} file (top level is {type(d).__name__})")
    if d.get("format") != FORMAT:
        raise ValueError(f"not a {FORMAT} file (format={d.get('format')!r})")
    missing = [k for k in KEYS if k not in d]
    if missing:
        raise ValueError(f"missing field(s) {missing}")
    _check_count(d["step"], "step")
    _check_state(d["tunable"], "tunable")
    if d.get("best") is not None:
        _check_best(d["best"], d["tunable"])
    o = d["optimizer"]
    if not isinstance(o, dict) or "state" not in o or "param_groups" not in o:
        raise ValueError("optimizer must be an optimizer state_dict (state, param_groups)")
    if not isinstance(d["history"], list) or not all(isinstance(h, dict) for h in d["history"]):
        raise ValueError("history must be a list of dicts")
    check_plain(d["history"], "history", finite=False)
    for k in ("config", "facts"):
        if not isinstance(d[k], dict):
            raise ValueError(f"{k} must be a dict")
        check_plain(d[k], k, finite=False)


def _check_count(v, what: str):
    if isinstance(v, bool) or not isinstance(v, int) or v < 0:
        raise ValueError(f"{what} must be an integer >= 0, got {v!r}")


def _check_state(t, what: str):
    if not isinstance(t, dict) or not all(isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in t.items()):
        raise ValueError(f"{what} must map parameter names to tensors")
    for k, v in t.items():
        if v.is_floating_point() and not bool(torch.isfinite(v).all()):
            raise ValueError(f"{what}[{k!r}] holds non-finite values")


def _check_best(b, tunable: dict):
    if not isinstance(b, dict) or set(b) != {"step", "rmse", "crashed", "tunable"}:
        raise ValueError("best must be a dict of step, rmse, crashed, tunable")
    for k in ("step", "crashed"):
        _check_count(b[k], f"best.{k}")
    if isinstance(b["rmse"], bool) or not isinstance(b["rmse"], float) or not (math.isfinite(b["rmse"])
                                                                             and b["rmse"] >= 0):
        raise ValueError(f"best.rmse must be a finite number >= 0 (m), got {b['rmse']!r}")
    _check_state(b["tunable"], "best.tunable")
    if {k: tuple(v.shape) for k, v in b["tunable"].items()} != {k: tuple(v.shape) for k, v in tunable.items()}:
        raise ValueError("best.tunable must hold the same parameters, of the same shapes, as tunable")


def clean_temp_files(folder: str) -> list:
    """Remove the temporary files (``.tmp-*.pt``) an interrupted atomic write left in ``folder``."""
    removed = []
    for p in sorted(glob.glob(os.path.join(glob.escape(folder), TMP_PREFIX + "*" + TMP_SUFFIX))):
        try:
            os.unlink(p)
            removed.append(p)
        except FileNotFoundError:
            pass
    if removed:
        log.info("removed %d temporary file(s) of an interrupted write in %s: %s", len(removed), folder,
                 ", ".join(os.path.basename(p) for p in removed))
    return removed


def run_markers(folder: str, include_tb: bool = True) -> list:
    """What in ``folder`` shows that it already holds a run."""
    out = []
    for m in RUN_MARKERS:
        p = os.path.join(folder, m)
        if m == "tb":
            if include_tb and os.path.isdir(p) and any(files for _, _, files in os.walk(p)):
                out.append("tb/")
        elif os.path.exists(p):
            out.append(m)
    return out


def protect_run_dir(folder: str, resume, overwrite: bool, include_tb: bool = True, remove: bool = True) -> list:
    """Refuse a run folder that already holds a run unless it is resumed or ``overwrite``
    (:class:`RunDirError`); returns what an ``overwrite`` will replace. With ``remove`` that
    is deleted at once (logged); callers that still have to validate the new run pass
    ``remove=False`` and call :func:`remove_run` once it can start."""
    if resume and overwrite:
        raise ValueError("trainer.overwrite=true and trainer.resume exclude each other: resume continues the run "
                         "in its folder, overwrite replaces it")
    if resume:
        return []
    found = run_markers(folder, include_tb)
    if not found:
        return []
    if not overwrite:
        raise RunDirError(f"run dir {folder!r} already holds a run ({', '.join(found)}): continue it with "
                          f"trainer.resume={folder}, replace it with trainer.overwrite=true, or choose another "
                          "hydra.run.dir")
    if remove:
        remove_run(folder, found)
    return found


def remove_run(folder: str, found) -> list:
    """Delete the run markers ``found`` (names from :func:`run_markers`) from ``folder``,
    logged; returns what was removed."""
    removed = []
    for m in found:
        p = os.path.join(folder, m.rstrip("/"))
        if os.path.isdir(p) and not os.path.islink(p):
            shutil.rmtree(p)
        elif os.path.lexists(p):
            os.unlink(p)
        else:
            continue
        removed.append(m)
    if removed:
        log.warning("trainer.overwrite=true: removed the previous run's %s from %s", ", ".join(removed), folder)
    return removed


def flatten(d, prefix: str = "") -> dict:
    out = {}
    if isinstance(d, dict):
        for k, v in d.items():
            out.update(flatten(v, f"{prefix}{k}."))
        if not d and prefix:
            out[prefix[:-1]] = {}
        return out
    out[prefix[:-1]] = d
    return out


def _same(a, b) -> bool:
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    return a == b


def config_diff(old: dict, new: dict, allow=RESUME_MAY_CHANGE) -> list:
    """``["key: old -> new", ...]`` for every flattened key that differs, except ``allow``
    (fnmatch patterns)."""
    fo, fn = flatten(old or {}), flatten(new or {})
    out = []
    for k in sorted(set(fo) | set(fn)):
        if any(fnmatch.fnmatchcase(k, pat) for pat in allow):
            continue
        a, b = fo.get(k, "<absent>"), fn.get(k, "<absent>")
        if not _same(a, b):
            out.append(f"{k}: {a!r} -> {b!r}")
    return out

"""Evaluate a fixed-gain baseline and a policy on the paper's Table II grid (DESIGN.md §7).

    python evaluate.py baseline=outputs/.../baseline.pt policy=outputs/.../policy.pt
    python evaluate.py backend=sim grid.speeds=[2,4] grid.wind_levels=[0,2] grid.seeds=5
    python evaluate.py backend=px4 ...        # once conf/backend/px4.yaml exists

``baseline`` / ``policy`` are artefact files (``metatune_torch.artefact``); an omitted one is
flown with the default gains of ``gains.py`` and labelled so. ``conf/policy`` is also
train.py's config group, and Hydra reads ``policy=<x>`` as a choice in that group, so the
config key is ``policy_artefact`` and this script rewrites a command-line ``policy=<file>``
to it (both spellings work; with Hydra's compose API use ``policy_artefact=``). The backend is the config
group ``backend`` (``conf/backend/<name>.yaml``), built by ``hydra.utils.instantiate`` from
its ``_target_`` and used only through ``evaluation.backend.Backend.fly``. Outputs
(``table2.md``, ``table2.csv``, ``flights.csv``, ``error_<kind>.png``, ``gains_<kind>.png``,
``summary.json``, see ``evaluation.report``) go to Hydra's run dir. Status goes to the log
(stderr); stdout gets one line::

    eval: backend=<b> mean_rmse_baseline=<m> mean_rmse_policy=<m> crashes_baseline=<n>
          crashes_policy=<n> rmse_2ms_rel_change=<x> rmse_3ms_rel_change=<x> rmse_4ms_rel_change=<x>

(``<x>`` = policy / baseline − 1 of the paired mean RMSE at that speed, ``grid.headline``).

Exit codes: 0 done; 2 a user error found before anything flew (a bad value, a missing,
unreadable, foreign or invalid artefact file: artefacts are read as plain data only, so a
crafted one cannot run code; a grid speed the vehicle cannot fly, a grid too large for memory;
or no vehicle to fly), one log line naming the field or file; 1 the grid stopped early (the
backend lost its vehicle), or some method flew no flight ``ok`` (every flight of it crashed or
was aborted: there is nothing to compare), or a PX4 parameter the bridge changed is not
confirmed back (named, with the file that keeps its original), 130 Ctrl-C: these three after writing the report of
the flights flown (``flights.csv`` status column says which ended how) and with one log line
saying why. Any other error is a bug and keeps its traceback. The backend's ``close()`` runs on
every exit (the PX4 bridge restores the parameters it changed).

A Hydra multirun (``-m``) runs every job whatever an earlier one ended with (a failed job logs its
one line, as above; a bug its traceback), then logs one summary line, ``multirun: <n> job(s) run,
<k> failed: #<job> exit <code> (<overrides>): <why>; ...``, and exits with the failed jobs' code
when they agree, 1 when they differ, 0 when none failed; ``<sweep dir>/multirun_summary.json``
lists every job (overrides, run dir, exit code, why). Ctrl-C stops the multirun (exit 130).
(``metatune_torch.multirun``.)
"""
from __future__ import annotations

import logging
import math
import os
import sys
from dataclasses import asdict, is_dataclass

import hydra
import torch
from hydra.errors import InstantiationException
from hydra.utils import instantiate, to_absolute_path
from omegaconf import DictConfig, OmegaConf

from metatune_torch.artefact import Artefact, load_artefact
from metatune_torch.evaluation.backend import BackendError
from metatune_torch.evaluation.grid import METHODS, GridSpec, check_grid, run_grid
from metatune_torch.evaluation.report import write_report
from metatune_torch.gains import DEFAULT_GAINS
from metatune_torch.multirun import Jobs
from metatune_torch.tasks import SensorNoise
from metatune_torch.vehicles import VehicleParams

log = logging.getLogger("evaluate")

DEFAULT_LABEL = "default gains (gains.py)"
CONFIG_KEYS = {"baseline": "baseline", "policy": "policy_artefact"}   # method -> config key
ARGV_ALIASES = {"policy": "policy_artefact"}                          # see the module docstring


def load_method(path, field: str, vehicle: VehicleParams, dt: float):
    """``(Artefact, label)`` for the ``baseline``/``policy`` argument ``path`` (None: default gains).
    The file is read as plain data and validated (``artefact.load_artefact``); every problem
    is a ``ValueError`` naming ``field``, the file and the bad value."""
    if path is None or str(path).strip() == "":
        return Artefact(mode="default_gains", vehicle=vehicle, dt=dt, gains=torch.tensor(DEFAULT_GAINS)), DEFAULT_LABEL
    full = to_absolute_path(str(path))
    if not os.path.isfile(full):
        raise ValueError(f"{field}: no such artefact file {str(path)!r} (resolved to {full!r})")
    art = load_artefact(full, label=field)
    kind = "policy" if art.is_policy else f"gains J={art.gains.shape[0]}"
    return art, f"{art.mode} ({kind}, {os.path.basename(full)})"


def grid_spec(cfg: DictConfig) -> GridSpec:
    g = OmegaConf.to_container(cfg.grid, resolve=True)
    unknown = set(g) - {"speeds", "wind_levels", "kinds", "seeds", "duration", "cells_per_batch"}
    if unknown:
        raise ValueError(f"grid: unknown field(s) {sorted(unknown)}")
    return GridSpec(**g)


def _instantiate(node, field: str):
    """``hydra.utils.instantiate`` whose validation errors come out as ``ValueError`` naming ``field``."""
    try:
        return instantiate(node)
    except InstantiationException as e:
        cause = e.__cause__
        if isinstance(cause, (ValueError, TypeError)):
            msg = str(cause)
            raise ValueError(msg if msg.startswith(field) else f"{field}: {msg}") from None
        raise


class Prepared:
    """Everything a grid needs, checked: see :func:`prepare`. (A plain class: tests load this
    script by path, where a dataclass cannot resolve its annotations.) ``vehicle``: the airframe
    flown, that the references are built for (None: ``tasks.make_tasks``' default)."""

    def __init__(self, spec: GridSpec, noise: SensorNoise, backend, artefacts: dict, labels: dict,
                 vehicle: VehicleParams = None):
        self.spec, self.noise, self.backend, self.artefacts, self.labels = spec, noise, backend, artefacts, labels
        self.vehicle = vehicle


def prepare(cfg: DictConfig, output_dir: str) -> Prepared:
    """Check the config and read the artefacts, before anything flies. Every user error
    (a bad grid/noise/dt/threads value, a missing, unreadable, foreign or invalid artefact,
    a grid speed the vehicle cannot fly, a grid too large for memory, a bad backend setting)
    is a ``ValueError`` naming the field."""
    threads = cfg.get("threads", 1)
    if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
        raise ValueError(f"threads must be an integer >= 1, got {threads!r}")
    torch.set_num_threads(threads)
    spec = grid_spec(cfg)
    try:
        noise = SensorNoise(**OmegaConf.to_container(cfg.noise, resolve=True))
    except TypeError as e:
        raise ValueError(f"noise: {e}") from None
    for k, v in (asdict(noise) if is_dataclass(noise) else {}).items():
        if isinstance(v, (int, float)) and not isinstance(v, bool) and not (math.isfinite(v) and v >= 0):
            raise ValueError(f"noise.{k} must be a finite number >= 0, got {v}")
    dt = cfg.get("dt")
    if isinstance(dt, bool) or not isinstance(dt, (int, float)) or not math.isfinite(dt) or dt <= 0:
        raise ValueError(f"dt must be a finite number > 0 s, got {dt!r}")
    vehicle = _instantiate(cfg.vehicle, "vehicle")
    artefacts, labels = {}, {}
    for m in METHODS:
        artefacts[m], labels[m] = load_method(cfg.get(CONFIG_KEYS[m]), m, vehicle, float(dt))
        log.info("%s: %s", m, labels[m])
    check_grid(artefacts, spec, vehicle)
    if "_target_" not in cfg.backend:
        raise ValueError("backend: the backend config (conf/backend/<name>.yaml) must set _target_")
    backend = _instantiate(cfg.backend, "backend")
    if hasattr(backend, "set_run_dir"):
        backend.set_run_dir(output_dir)
    return Prepared(spec, noise, backend, artefacts, labels, vehicle)


def fly(prep: Prepared, progress: bool = True):
    """Fly the grid (``run_grid``); the backend is closed on every exit (``close()``, where it
    has one: the PX4 bridge gives back any parameter it still holds changed)."""
    try:
        return run_grid(prep.backend, prep.artefacts, prep.spec, prep.noise, prep.labels, progress=progress,
                        vehicle=prep.vehicle)
    finally:
        close = getattr(prep.backend, "close", None)
        if close is not None:
            close()


def report(cfg: DictConfig, prep: Prepared, output_dir: str) -> dict:
    """Fly the prepared grid and write the report into ``output_dir``; returns the summary."""
    log.info("grid: %d cells × %d seeds, %g s flights, backend %s -> %s", len(prep.spec.cells),
             len(prep.spec.seeds), prep.spec.duration, prep.backend.name, output_dir)
    res = fly(prep, progress=bool(cfg.get("progress", True)))
    summary = write_report(res, output_dir, plots=bool(cfg.get("plots", True)),
                           extra={"config": OmegaConf.to_container(cfg, resolve=True)})
    log.info("\n%s", summary["table_markdown"])
    log.info("wrote %s", ", ".join(summary["files"]))
    return summary


def run(cfg: DictConfig, output_dir: str) -> dict:
    """:func:`prepare` then :func:`report`: fly the grid of ``cfg`` and write the report into
    ``output_dir``; returns the summary (``summary["halted"]``: why the grid stopped early, or None)."""
    return report(cfg, prepare(cfg, output_dir), output_dir)


def no_ok_flights(summary: dict) -> str:
    """One line naming each method that flew no flight ``ok`` (with its statuses), or ''."""
    counts = summary.get("status_counts", {})
    bad = [m for m in METHODS if m in counts and not counts[m].get("ok")]
    if not bad:
        return ""
    says = "; ".join(f"no flight of {m} flew ok (" + ", ".join(f"{n} of {sum(counts[m].values())} {st}"
                                                             for st, n in sorted(counts[m].items())) + ")"
                     for m in bad)
    return f"{says}: nothing to compare; the report covers every flight (status column of flights.csv)"


def evaluate(cfg: DictConfig, out: str) -> tuple:
    """One job: check, fly, report. Returns ``(exit code, why)`` (module docstring; ``why`` is
    the one line for the log, '' for exit 0); the final line goes to stdout."""
    try:
        prep = prepare(cfg, out)
    except ValueError as e:  # a user error, before anything flew
        return 2, str(e)
    try:  # errors from here on are bugs (tracebacks), except these two
        summary = report(cfg, prep, out)
    except BackendError as e:  # nothing could be flown (e.g. no autopilot at the URL)
        return 2, str(e)
    print(summary["final_line"], flush=True)
    left = getattr(prep.backend, "params_left_changed", dict)()
    if left:   # the vehicle did not confirm some originals back: say which, and where they are kept
        return 1, (f"parameters not back on the vehicle: {', '.join(f'{k} (original {v:g})' for k, v in sorted(left.items()))}; "
                   f"the originals are kept in {prep.backend.originals.path}: python -m px4_bridge.restore "
                   f"{prep.backend.originals.path}")
    if summary.get("halted"):
        n = sum(1 for f in summary["flights"] if f["status"] != "aborted:not_flown")
        return (130 if "operator" in summary["halted"] else 1,
                f"grid incomplete: {summary['halted']}; the report covers the {n} flight(s) flown "
                "(status column of flights.csv)")
    why = no_ok_flights(summary)
    return (1, why) if why else (0, "")


JOBS = Jobs(log)   # the jobs this process runs (one, or a multirun's): metatune_torch.multirun


@hydra.main(config_path="conf", config_name="evaluate", version_base="1.3")
def main(cfg: DictConfig):
    """The Hydra task: :func:`evaluate`, recorded in ``JOBS``. It never raises ``SystemExit``
    (that would end a multirun at its first failed job): the process exits after the last job
    (``Jobs.exit``)."""
    return JOBS.run(evaluate, cfg)


def alias_argv(argv):
    """Rewrite ``policy=<file>`` (also ``policy=a.pt,b.pt`` for multirun) to ``policy_artefact=``."""
    out = []
    for a in argv:
        key, eq, val = a.partition("=")
        out.append(f"{ARGV_ALIASES[key]}={val}" if eq and key in ARGV_ALIASES else a)
    return out


if __name__ == "__main__":
    sys.argv = sys.argv[:1] + alias_argv(sys.argv[1:])
    JOBS.exit(main)

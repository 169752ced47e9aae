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
(``table2.md``, ``table2.csv``, ``flights.csv``, ``error_<kind>.png``, ``summary.json``, see
``evaluation.report``) go to Hydra's run dir. Status goes to the log (stderr); stdout gets
one line::

    eval: backend=<b> mean_rmse_baseline=<m> mean_rmse_policy=<m> crashes_baseline=<n>
          crashes_policy=<n> rmse_4ms_rel_change=<(policy-baseline)/baseline at 4 m/s>
"""
from __future__ import annotations

import logging
import os
import sys

import hydra
import torch
from hydra.utils import instantiate, to_absolute_path
from omegaconf import DictConfig, OmegaConf

from metatune_torch.artefact import Artefact, load_artefact
from metatune_torch.evaluation.grid import METHODS, GridSpec, run_grid
from metatune_torch.evaluation.report import write_report
from metatune_torch.gains import DEFAULT_GAINS
from metatune_torch.tasks import SensorNoise
from metatune_torch.vehicles import VehicleParams

log = logging.getLogger("evaluate")

DEFAULT_LABEL = "default gains (gains.py)"
CONFIG_KEYS = {"baseline": "baseline", "policy": "policy_artefact"}   # method -> config key
ARGV_ALIASES = {"policy": "policy_artefact"}                          # see the module docstring


def load_method(path, field: str, vehicle: VehicleParams, dt: float):
    """``(Artefact, label)`` for the ``baseline``/``policy`` argument ``path`` (None: default gains)."""
    if path is None or str(path).strip() == "":
        return Artefact(mode="default_gains", vehicle=vehicle, dt=dt, gains=torch.tensor(DEFAULT_GAINS)), DEFAULT_LABEL
    full = to_absolute_path(str(path))
    if not os.path.isfile(full):
        raise ValueError(f"{field}: no such artefact file {str(path)!r} (resolved to {full!r})")
    try:
        art = load_artefact(full)
    except ValueError as e:
        raise ValueError(f"{field}: {e}") from None
    kind = "policy" if art.is_policy else f"gains J={art.gains.shape[0]}"
    return art, f"{art.mode} ({kind}, {os.path.basename(full)})"


def grid_spec(cfg: DictConfig) -> GridSpec:
    g = OmegaConf.to_container(cfg.grid, resolve=True)
    unknown = set(g) - {"speeds", "wind_levels", "kinds", "seeds", "duration", "cells_per_batch"}
    if unknown:
        raise ValueError(f"grid: unknown field(s) {sorted(unknown)}")
    return GridSpec(**g)


def run(cfg: DictConfig, output_dir: str) -> dict:
    """Fly the grid of ``cfg`` and write the report into ``output_dir``; returns the summary."""
    torch.set_num_threads(int(cfg.get("threads", 1)))
    spec = grid_spec(cfg)
    noise = SensorNoise(**OmegaConf.to_container(cfg.noise, resolve=True))
    vehicle = instantiate(cfg.vehicle)
    if "_target_" not in cfg.backend:
        raise ValueError("backend: the backend config (conf/backend/<name>.yaml) must set _target_")
    backend = instantiate(cfg.backend)
    dt = float(cfg.dt)
    artefacts, labels = {}, {}
    for m in METHODS:
        artefacts[m], labels[m] = load_method(cfg.get(CONFIG_KEYS[m]), m, vehicle, dt)
        log.info("%s: %s", m, labels[m])
    log.info("grid: %d cells × %d seeds, %g s flights, backend %s -> %s", len(spec.cells), len(spec.seeds),
             spec.duration, backend.name, output_dir)
    res = run_grid(backend, artefacts, spec, noise, labels, progress=bool(cfg.get("progress", True)))
    summary = write_report(res, output_dir, plots=bool(cfg.get("plots", True)),
                           extra={"config": OmegaConf.to_container(cfg, resolve=True)})
    log.info("\n%s", summary["table_markdown"])
    log.info("wrote %s", ", ".join(summary["files"]))
    return summary


@hydra.main(config_path="conf", config_name="evaluate", version_base="1.3")
def main(cfg: DictConfig):
    from hydra.core.hydra_config import HydraConfig

    summary = run(cfg, HydraConfig.get().runtime.output_dir)
    print(summary["final_line"], flush=True)


def alias_argv(argv):
    """Rewrite ``policy=<file>`` (also ``policy=a.pt,b.pt`` for multirun) to ``policy_artefact=``."""
    out = []
    for a in argv:
        key, eq, val = a.partition("=")
        out.append(f"{ARGV_ALIASES[key]}={val}" if eq and key in ARGV_ALIASES else a)
    return out


if __name__ == "__main__":
    sys.argv = sys.argv[:1] + alias_argv(sys.argv[1:])
    main()

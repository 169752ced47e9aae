"""Build a Trainer from a composed Hydra/OmegaConf config (``conf/train.yaml``).

Kept apart from ``train.py`` so tests can compose configs with Hydra's compose API and
run a job without the Hydra app wrapper.
"""
from __future__ import annotations

import torch
from hydra.errors import InstantiationException
from hydra.utils import instantiate as _hydra_instantiate
from omegaconf import DictConfig, OmegaConf

from ..closed_loop import ClosedLoop
from ..controller import ControllerLimits
from ..gains import GainBounds
from ..observer import ESOShape
from ..tasks import SensorNoise
from .tb import TBLogger
from .trainer import MODES, Trainer
from .tunables import BoundedGains, PolicyTunable

DTYPES = {"float32": torch.float32, "float64": torch.float64}


def instantiate(node, **kw):
    """``hydra.utils.instantiate`` that surfaces our own validation errors as ValueError
    (Hydra wraps them; the user should see which field was wrong, not a traceback)."""
    try:
        return _hydra_instantiate(node, **kw)
    except InstantiationException as e:
        cause = e.__cause__
        if isinstance(cause, (ValueError, TypeError)):
            raise ValueError(str(cause)) from cause
        raise


def _dtype(name: str):
    if name not in DTYPES:
        raise ValueError(f"dtype must be one of {list(DTYPES)}, got {name!r}")
    return DTYPES[name]


def _device(name: str) -> torch.device:
    try:
        dev = torch.device(name)
    except RuntimeError as e:
        raise ValueError(f"device must be cpu, cuda or cuda:N, got {name!r}") from e
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device={name!r} but CUDA is not available on this machine")
    return dev


def _init_gains(path, bounds: GainBounds):
    """Where the policy starts: the fixed gains of an artefact (e.g. the adj_fixed baseline
    trained on the same tasks, so that meta-training starts from the tuned baseline and
    only has to learn what adapting adds), or the default gains."""
    from ..gains import DEFAULT_GAINS
    if path is None:
        return DEFAULT_GAINS
    from ..artefact import load_artefact
    art = load_artefact(str(path))
    if art.gains is None or art.gains.shape[0] != 1:
        raise ValueError(f"policy.init_from: {path!r} must hold fixed gains (an adj_fixed artefact), "
                         f"got mode={art.mode!r}")
    g = art.gains[0]
    lo, hi = torch.tensor(bounds.lo, dtype=g.dtype), torch.tensor(bounds.hi, dtype=g.dtype)
    # a sigmoid-bounded gain cannot start exactly on its bound: keep it a hair inside
    eps = 1e-4 * (hi - lo)
    return tuple(torch.minimum(torch.maximum(g, lo + eps), hi - eps).tolist())


def build_trainer(cfg: DictConfig, out_dir: str) -> Trainer:
    if cfg.mode not in MODES:
        raise ValueError(f"mode must be one of {list(MODES)}, got {cfg.mode!r}")
    vehicle = instantiate(cfg.vehicle)
    weights = instantiate(cfg.loss)
    if cfg.mode == "dt_base":
        weights = weights.without_observer_terms()
    limits = None if cfg.controller is None else ControllerLimits(**OmegaConf.to_container(cfg.controller))
    loop = ClosedLoop.default(vehicle, float(cfg.dt), weights, ESOShape(**cfg.eso), limits=limits)
    task_cfg = OmegaConf.to_container(cfg.task, resolve=True)
    task_cfg["noise"] = SensorNoise(**task_cfg["noise"])
    task_cfg["kinds"] = tuple(task_cfg["kinds"])
    task_cfg["speed"] = tuple(task_cfg["speed"])
    tasks = instantiate(task_cfg, _convert_="all")
    bounds = GainBounds.default() if cfg.gain_bounds is None else GainBounds(tuple(cfg.gain_bounds.lo),
                                                                            tuple(cfg.gain_bounds.hi))
    period = int(cfg.policy.period_steps)
    n_steps = tasks.n_steps
    torch.manual_seed(int(cfg.seed))  # the policy's initial weights
    if cfg.mode == "metatune":
        tunable = PolicyTunable(bounds, hidden=int(cfg.policy.hidden), period_steps=period,
                                init_scale=float(cfg.policy.init_scale), rate_limit=float(cfg.policy.rate_limit),
                                init_gains=_init_gains(cfg.policy.get("init_from"), bounds))
    elif cfg.mode in ("adj_adaptive", "dt_adaptive_history", "dt_adaptive_ctg"):
        if n_steps % period:
            raise ValueError(f"task.duration must be a whole number of policy periods for mode={cfg.mode} "
                             f"({n_steps} steps is not a multiple of policy.period_steps={period})")
        tunable = BoundedGains(n_steps // period, bounds, period_steps=period)
    else:
        tunable = BoundedGains(1, bounds, period_steps=period)
    gradient_fn = None
    if cfg.mode.startswith("dt_"):
        from .sensitivity_modes import sensitivity_gradient_fn
        gradient_fn = sensitivity_gradient_fn(cfg.mode)
    tcfg = instantiate(cfg.trainer)
    tb = TBLogger(f"{tcfg.resume or out_dir}/tb", enabled=bool(cfg.logger.tensorboard))
    if cfg.threads is not None:
        torch.set_num_threads(int(cfg.threads))
    return Trainer(cfg.mode, loop, tasks, tunable, instantiate(cfg.optimizer), tcfg, out_dir, seed=int(cfg.seed),
                   dtype=_dtype(cfg.dtype), device=_device(cfg.device), tb=tb,
                   config=OmegaConf.to_container(cfg, resolve=True), gradient_fn=gradient_fn)

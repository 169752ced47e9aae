"""Build a Trainer from a composed Hydra/OmegaConf config (``conf/train.yaml``).

Kept apart from ``train.py`` so tests can compose configs with Hydra's compose API and
run a job without the Hydra app wrapper.
"""
from __future__ import annotations

import torch
from hydra.errors import InstantiationException
from hydra.utils import instantiate as _hydra_instantiate
from omegaconf import DictConfig, OmegaConf

from .. import layout as L
from ..closed_loop import ClosedLoop
from ..controller import ControllerLimits
from ..gains import DEFAULT_GAINS, GainBounds
from ..observer import ESOShape
from ..px4_rate_loop import PX4RateLoop, PX4Tasks, px4_gain_bounds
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


def _init_gains(path, bounds: GainBounds, default=DEFAULT_GAINS):
    """Where the policy starts: the fixed gains of an artefact (e.g. the adj_fixed baseline
    trained on the same tasks, so that meta-training starts from the tuned baseline and
    only has to learn what adapting adds), or ``default``."""
    if path is None:
        return default
    from ..artefact import load_artefact
    art = load_artefact(str(path))
    if art.gains is None or art.gains.shape[0] != 1:
        raise ValueError(f"policy.init_from: {path!r} must hold fixed gains (an adj_fixed artefact), "
                         f"got mode={art.mode!r}")
    return _inside(art.gains[0], bounds)


INNER_LOOPS = ("none", "px4")


def inner_loop(cfg: DictConfig):
    """The ``inner_loop`` group (``conf/inner_loop/``): None (``type: none``, the companion's
    torque acts on the rigid body) or a :class:`~metatune_torch.px4_rate_loop.PX4RateLoop`
    (``type: px4``: flown on PX4 in rates mode, PX4's rate loop in the plant)."""
    node = cfg.get("inner_loop")
    d = {} if node is None else OmegaConf.to_container(node, resolve=True)
    kind = d.pop("type", "none")
    if kind not in INNER_LOOPS:
        raise ValueError(f"inner_loop.type must be one of {list(INNER_LOOPS)}, got {kind!r}")
    if kind == "none":
        if d:
            raise ValueError(f"inner_loop=none takes no settings, got {sorted(d)}")
        return None
    px4 = PX4RateLoop.from_dict(d)
    px4.substeps(float(cfg.dt))
    max_ms = L.MAX_DELAY * float(cfg.dt) * 1e3
    if px4.latency_ms[1] > max_ms + 1e-9:
        raise ValueError(f"inner_loop.latency_ms must lie within [0, {max_ms:g}] ms (layout.MAX_DELAY = "
                         f"{L.MAX_DELAY} control steps of dt = {cfg.dt} s), got {list(px4.latency_ms)}")
    if cfg.mode.startswith("dt_") or cfg.trainer.get("gauss_newton", False):
        raise ValueError(f"inner_loop=px4 works with the adjoint modes (metatune, adj_fixed, adj_adaptive) without "
                         f"trainer.gauss_newton: the forward sensitivities (mode={cfg.mode}, gauss_newton="
                         f"{cfg.trainer.get('gauss_newton', False)}) do not read PX4's link inputs")
    return px4


def _inside(gains, bounds: GainBounds):
    """``gains`` (18) put a hair inside ``bounds`` (a sigmoid-bounded gain cannot start on or
    beyond its bound; e.g. the default k_Ω,z = 0.5 above PX4's 0.24 N·m·s/rad)."""
    g = torch.as_tensor(gains, dtype=torch.float64)
    lo, hi = torch.tensor(bounds.lo, dtype=g.dtype), torch.tensor(bounds.hi, dtype=g.dtype)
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
    px4 = inner_loop(cfg)
    loop = ClosedLoop.default(vehicle, float(cfg.dt), weights, ESOShape(**cfg.eso), limits=limits,
                              px4_rate_loop=px4)
    task_cfg = OmegaConf.to_container(cfg.task, resolve=True)
    task_cfg["noise"] = SensorNoise(**task_cfg["noise"])
    task_cfg["kinds"] = tuple(task_cfg["kinds"])
    task_cfg["speed"] = tuple(task_cfg["speed"])
    tasks = instantiate(task_cfg, _convert_="all")
    if px4 is not None:  # each batch with PX4's estimate delays and gyro noise
        tasks = PX4Tasks(tasks, px4)
    if cfg.gain_bounds is not None:
        bounds = GainBounds(tuple(cfg.gain_bounds.lo), tuple(cfg.gain_bounds.hi))
    elif px4 is not None:  # k_Ω within what PX4's MC_*RATE_P can hold
        bounds = px4_gain_bounds(GainBounds.default(), vehicle, px4)
    else:
        bounds = GainBounds.default()
    init = _inside(DEFAULT_GAINS, bounds) if px4 is not None else DEFAULT_GAINS
    period = int(cfg.policy.period_steps)
    n_steps = tasks.n_steps
    torch.manual_seed(int(cfg.seed))  # the policy's initial weights
    if cfg.mode == "metatune":
        tunable = PolicyTunable(bounds, hidden=int(cfg.policy.hidden), period_steps=period,
                                init_scale=float(cfg.policy.init_scale), rate_limit=float(cfg.policy.rate_limit),
                                init_gains=_init_gains(cfg.policy.get("init_from"), bounds, init))
    elif cfg.mode in ("adj_adaptive", "dt_adaptive_history", "dt_adaptive_ctg"):
        if n_steps % period:
            raise ValueError(f"task.duration must be a whole number of policy periods for mode={cfg.mode} "
                             f"({n_steps} steps is not a multiple of policy.period_steps={period})")
        tunable = BoundedGains(n_steps // period, bounds, init_gains=init, period_steps=period)
    else:
        tunable = BoundedGains(1, bounds, init_gains=init, period_steps=period)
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

"""The training loop: sample tasks, one rollout + adjoint backward per step, Adam.

Modes (DESIGN.md §6): ``adj_fixed`` (one gain vector), ``adj_adaptive`` (a gain schedule),
``metatune`` (the policy), and the forward-sensitivity baselines ``dt_base``, ``dt_fixed``,
``dt_adaptive_history``, ``dt_adaptive_ctg`` (gradients from ``sensitivity.py``).

Scale: under ``torch.distributed`` (``torchrun``; gloo on CPU, nccl on GPU) every rank
draws the same batch of ``trainer.batch`` tasks and flies its own shard of it; the loss
is normalised by the number of healthy tasks over all ranks and the gradients are
summed with ``all_reduce``, so each rank takes the update one process would take on the
union of the shards. (The policy is called inside the adjoint Function, not through a
module forward, so the all-reduce is explicit rather than DDP's hooks.) Only rank 0
validates, logs and writes checkpoints and the artefact.

Reliability: a task whose rollout diverges is reported and left out of that step's loss
(its gradient is exactly zero, never NaN); a step whose gradient is still non-finite is
skipped and logged; parameters that become non-finite end the run without a checkpoint of
them. A run whose final validation RMSE is not finite, or whose every validation task
crashed, exports nothing (``result["refused"]`` says why). Task batches are drawn from
``seed + step``, validation tasks once from ``val_seed``, so a resumed run continues exactly
where it stopped; it must have the settings it was started with (``checkpoint.config_diff``:
only ``checkpoint.RESUME_MAY_CHANGE`` may differ). A run folder that already holds a run is
refused unless resumed or ``trainer.overwrite=true`` (``checkpoint.protect_run_dir``); the
old run's files are removed only when :meth:`Trainer.fit` has flown its first validation,
so a run that cannot be built or started leaves them as they were.
:func:`check_config` checks the composed config's values cheaply, before anything is built.

Ctrl-C (SIGINT, one process): a gradient or a validation in flight is abandoned at once
(neither changes the state); anywhere else the step is finished first. The state at that
step boundary is checkpointed and ``fit`` returns with ``result["interrupted"]``, so the
run resumes to the same numbers as one never interrupted.
"""
from __future__ import annotations

import errno
import logging
import math
import os
import signal
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass, fields
from typing import Callable, Optional

import torch
import torch.distributed as dist
from tqdm.auto import tqdm

from ..adjoint import adjoint_loss
from ..artefact import Artefact
from ..closed_loop import ClosedLoop, loop_settings
from ..engines import PATHS
from ..rollout import rollout
from ..tasks import TaskBatch, TaskDistribution
from ..gain_sources import PolicyGains
from .checkpoint import (RESUME_MAY_CHANGE, clean_temp_files, config_diff, load_checkpoint, protect_run_dir,
                         remove_run, save_checkpoint)
from .gauss_newton import attenuation_hook, gauss_newton_matrix
from .tb import TBLogger
from .tunables import PolicyTunable

log = logging.getLogger(__name__)

MODES = ("metatune", "adj_fixed", "adj_adaptive", "dt_base", "dt_fixed", "dt_adaptive_history", "dt_adaptive_ctg")


@dataclass
class TrainerConfig:
    """steps: optimizer steps in all; batch: tasks per step; val_every / val_batch / val_seed:
    held-out validation; grad_clip: max gradient norm (0 = off); checkpoint_every: steps
    between checkpoints; stop_after: end this process after that many steps (a controlled
    "kill", for tests and time-boxed jobs); resume: a run folder to continue; path: step
    engine (eager | compiled); figures_every: steps between TensorBoard figures;
    gauss_newton / gn_rel_eps: Gauss–Newton attenuation of the gain gradient; objective:
    what a step minimises over its healthy tasks, ``rmse`` = mean of √L_b (each task's
    RMS error, what the evaluation reports; the default) or ``mse`` = mean of L_b (a task
    with metre-scale errors, e.g. a figure-8 past the rotors' limits, then outweighs a
    hundred tasks flown to centimetres); export: what ``artefact.pt`` holds at the end,
    ``best`` = the parameters of the validation with the fewest crashed tasks and, among
    those, the lowest RMSE (the default: a noisy last step does not decide what flies) or
    ``last`` = those of the last step."""

    steps: int = 200
    batch: int = 16
    val_every: int = 20
    val_batch: int = 16
    val_seed: int = 10_000
    grad_clip: float = 1.0
    checkpoint_every: int = 20
    stop_after: Optional[int] = None
    resume: Optional[str] = None
    overwrite: bool = False
    path: str = "eager"
    figures_every: int = 50
    gauss_newton: bool = False
    gn_rel_eps: float = 1e-3
    progress: bool = True
    objective: str = "rmse"
    export: str = "best"

    def __post_init__(self):
        for name in ("steps", "batch", "val_every", "val_batch", "checkpoint_every", "figures_every"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 1):
                raise ValueError(f"trainer.{name} must be an integer >= 1, got {v!r}")
        if not (isinstance(self.grad_clip, (int, float)) and self.grad_clip >= 0):
            raise ValueError(f"trainer.grad_clip must be >= 0 (0 = off), got {self.grad_clip!r}")
        if self.stop_after is not None and not (isinstance(self.stop_after, int) and self.stop_after >= 1):
            raise ValueError(f"trainer.stop_after must be null or an integer >= 1, got {self.stop_after!r}")
        if not (isinstance(self.grad_clip, (int, float)) and math.isfinite(self.grad_clip)):
            raise ValueError(f"trainer.grad_clip must be finite, got {self.grad_clip!r}")
        if self.path not in PATHS:
            raise ValueError(f"trainer.path must be one of {list(PATHS)}, got {self.path!r}")
        if self.objective not in OBJECTIVES:
            raise ValueError(f"trainer.objective must be one of {list(OBJECTIVES)}, got {self.objective!r}")
        if self.export not in EXPORTS:
            raise ValueError(f"trainer.export must be one of {list(EXPORTS)}, got {self.export!r}")
        for name in ("overwrite", "gauss_newton", "progress"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"trainer.{name} must be true or false, got {getattr(self, name)!r}")
        if not (isinstance(self.gn_rel_eps, (int, float)) and math.isfinite(self.gn_rel_eps) and self.gn_rel_eps > 0):
            raise ValueError(f"trainer.gn_rel_eps must be a finite number > 0, got {self.gn_rel_eps!r}")
        if self.resume is not None and not (isinstance(self.resume, str) and self.resume.strip()):
            raise ValueError(f"trainer.resume must be null or a run folder, got {self.resume!r}")


OBJECTIVES = ("rmse", "mse")
EXPORTS = ("best", "last")
# optimizer.lr's upper end: Adam moves each parameter by about lr a step, and a gain logit
# moved by 10 has saturated its sigmoid (the gain sits on its bound)
MAX_LR = 10.0


def task_weights(objective: str, loss: torch.Tensor, ok: torch.Tensor, n_ok: float) -> torch.Tensor:
    """``∂(objective)/∂L_b`` (B,) for per-task losses ``loss``: the step's objective is the mean
    over the ``n_ok`` healthy tasks (all ranks) of ``L_b`` (``mse``) or ``√L_b`` (``rmse``);
    crashed tasks weigh 0. Every gradient path scales its per-task gradients by these."""
    w = ok.to(loss.dtype) / max(n_ok, 1.0)
    if objective == "rmse":
        w = w / (2 * torch.where(ok, loss, torch.ones_like(loss)).clamp_min(1e-12).sqrt())
    return w.detach()


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _finite(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def check_config(cfg: dict):
    """Check the values of a composed training config (a plain dict: ``OmegaConf.to_container``)
    that are cheap to check, before anything is built; raises ``ValueError`` naming the field.
    Covers mode, seed, dt, dtype, threads, trainer.*, policy.*, optimizer.* (finite numbers,
    lr > 0), gain_bounds and eso; the task, vehicle and loss groups are checked by their own
    classes when ``build_trainer`` instantiates them (also before any rollout)."""
    from ..gains import GainBounds
    from ..observer import ESOShape

    if cfg.get("mode") not in MODES:
        raise ValueError(f"mode must be one of {list(MODES)}, got {cfg.get('mode')!r}")
    if "seed" in cfg and not (_is_int(cfg["seed"]) and cfg["seed"] >= 0):
        raise ValueError(f"seed must be an integer >= 0, got {cfg['seed']!r}")
    if "dt" in cfg and not (_finite(cfg["dt"]) and cfg["dt"] > 0):
        raise ValueError(f"dt must be a finite number > 0 s, got {cfg['dt']!r}")
    if "dtype" in cfg and cfg["dtype"] not in ("float32", "float64"):
        raise ValueError(f"dtype must be float32 or float64, got {cfg['dtype']!r}")
    if cfg.get("threads") is not None and not (_is_int(cfg["threads"]) and cfg["threads"] >= 1):
        raise ValueError(f"threads must be null or an integer >= 1, got {cfg['threads']!r}")
    if "trainer" in cfg:
        t = {k: v for k, v in dict(cfg["trainer"]).items() if k != "_target_"}
        known = {f.name for f in fields(TrainerConfig)}
        if set(t) - known:
            raise ValueError(f"trainer: unknown field(s) {sorted(set(t) - known)}")
        TrainerConfig(**t)
    pol = cfg.get("policy") or {}
    for name in ("hidden", "period_steps"):
        if name in pol and not (_is_int(pol[name]) and pol[name] >= 1):
            raise ValueError(f"policy.{name} must be an integer >= 1, got {pol[name]!r}")
    if "init_scale" in pol and not (_finite(pol["init_scale"]) and pol["init_scale"] >= 0):
        raise ValueError(f"policy.init_scale must be a finite number >= 0, got {pol['init_scale']!r}")
    opt = cfg.get("optimizer") or {}
    for k, v in opt.items():
        for i, x in enumerate(v if isinstance(v, (list, tuple)) else [v]):
            if isinstance(x, float) and not math.isfinite(x):
                where = f"optimizer.{k}" + (f"[{i}]" if isinstance(v, (list, tuple)) else "")
                raise ValueError(f"{where} must be finite, got {x}")
    if "lr" in opt and not (_finite(opt["lr"]) and 0 < opt["lr"] <= MAX_LR):
        raise ValueError(f"optimizer.lr must be a finite number > 0 and <= {MAX_LR:g} (Adam moves each parameter "
                         f"by about lr per step), got {opt['lr']!r}")
    gb = cfg.get("gain_bounds")
    if gb is not None:
        if not isinstance(gb, dict) or set(gb) != {"lo", "hi"}:
            raise ValueError("gain_bounds must be null or {lo: [18 values], hi: [18 values]}")
        GainBounds(tuple(gb["lo"]), tuple(gb["hi"]))
    if "eso" in cfg:
        e = dict(cfg["eso"])
        for k, v in e.items():
            if not _finite(v):
                raise ValueError(f"eso.{k} must be a finite number, got {v!r}")
        ESOShape(**e)


def _device_type(cfg: dict) -> dict:
    """``cfg`` with ``device`` reduced to its type: under torchrun each rank has its own
    ``cuda:N`` and the checkpoint holds rank 0's, the same device as far as the result goes."""
    if isinstance(cfg, dict) and isinstance(cfg.get("device"), str):
        cfg = {**cfg, "device": cfg["device"].split(":")[0]}
    return cfg


def resume_diff(ck: dict, config: dict, facts: Optional[dict]) -> list:
    """The settings of a checkpointed run that a resume would change (config and facts;
    ``facts=None``: the config only, for a check before the trainer that derives them exists)."""
    diff = (config_diff(_device_type(ck.get("config")), _device_type(config))
            if config and ck.get("config") else [])
    if facts is None:
        return diff
    keys = {d.split(":")[0] for d in diff}
    return diff + [d for d in config_diff(ck.get("facts") or {}, facts) if d.split(":")[0] not in keys]


class _Interrupts:
    """SIGINT while :meth:`Trainer.fit` runs in one process: inside :meth:`section` (a gradient
    or a validation, which change no state) a ``KeyboardInterrupt`` at once; elsewhere only
    ``requested``, which the loop reads at the end of the step, so the parameters, the
    optimizer's state and the step counter always agree when the run stops."""

    def __init__(self):
        self.requested, self._inside, self._old = False, False, None

    def install(self) -> bool:
        if threading.current_thread() is not threading.main_thread():
            return False
        if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:  # e.g. started in the background: keep it so
            return False
        self.requested, self._old = False, signal.signal(signal.SIGINT, self._on_sigint)
        return True

    def restore(self):
        if self._old is not None:
            signal.signal(signal.SIGINT, self._old)
            self._old = None

    def _on_sigint(self, signum, frame):
        self.requested = True
        if self._inside:
            self._inside = False
            raise KeyboardInterrupt

    @contextmanager
    def section(self):
        if self.requested:
            raise KeyboardInterrupt
        self._inside = True
        try:
            yield
        finally:
            self._inside = False


def _distributed() -> bool:
    return dist.is_available() and dist.is_initialized()


class Trainer:
    """Runs one training job; see the module docstring."""

    def __init__(self, mode: str, loop: ClosedLoop, tasks: TaskDistribution, tunable: torch.nn.Module,
                 optimizer: Callable, cfg: TrainerConfig, out_dir: str, seed: int = 0, dtype=torch.float32,
                 device="cpu", tb: Optional[TBLogger] = None, config: Optional[dict] = None,
                 gradient_fn: Optional[Callable] = None):
        if mode not in MODES:
            raise ValueError(f"mode must be one of {list(MODES)}, got {mode!r}")
        self.mode, self.loop, self.tasks, self.cfg = mode, loop, tasks, cfg
        self.rank, self.world = (dist.get_rank(), dist.get_world_size()) if _distributed() else (0, 1)
        if cfg.batch % self.world:
            raise ValueError(f"trainer.batch ({cfg.batch}) must be a multiple of the number of processes ({self.world})")
        self.seed, self.dtype, self.device = int(seed), dtype, torch.device(device)
        self.tunable = tunable.to(dtype=dtype, device=self.device)
        self.bounds = tunable.policy.bounds if isinstance(tunable, PolicyTunable) else tunable.bounds
        try:
            self.optimizer = optimizer(self.tunable.parameters())
        except ValueError as e:  # torch's own checks (betas, eps, weight_decay, ...)
            raise ValueError(f"optimizer: {e}") from None
        self.out_dir = cfg.resume or out_dir
        # what trainer.overwrite replaces, removed when fit starts (_take_over). tb/ is not a
        # marker here: build_trainer has opened this run's writer already; train.py, which
        # looks before that, sets replace to include it
        self.replace = protect_run_dir(self.out_dir, cfg.resume, cfg.overwrite, include_tb=False, remove=False)
        self._interrupts = _Interrupts()
        self.config = config or {}
        self.gradient_fn = gradient_fn
        self.history, self.step = [], 0
        # the best validation so far: {"step", "rmse", "crashed", "tunable": state_dict copy}
        self.best = None
        self.checkpoint_step = None  # the step of the checkpoint.pt in out_dir this run wrote or resumed
        if cfg.resume:  # checked before anything is written or sampled
            ck = load_checkpoint(cfg.resume)
            diff = resume_diff(ck, self.config, self.facts())
            if diff:
                raise ValueError(f"trainer.resume={cfg.resume}: the run was started with other settings, which "
                                 f"would change its result: {'; '.join(diff)} (only {', '.join(RESUME_MAY_CHANGE)} "
                                 "may change on resume)")
        os.makedirs(self.out_dir, exist_ok=True)
        if self.rank == 0:
            clean_temp_files(self.out_dir)
        if tb is None or self.rank != 0:
            tb = TBLogger(os.path.join(self.out_dir, "tb"), enabled=False)
        self.tb = tb
        self.val_tasks = tasks.sample(cfg.val_batch, seed=cfg.val_seed, dtype=dtype, device=self.device,
                                      vehicle=loop.dynamics.vehicle)
        if cfg.resume:
            try:
                self.tunable.load_state_dict(ck["tunable"])
                self.optimizer.load_state_dict(ck["optimizer"])
            except (RuntimeError, ValueError, KeyError) as e:
                raise ValueError(f"trainer.resume: {cfg.resume}/checkpoint.pt does not fit this run: "
                                 f"{str(e).splitlines()[0]}") from None
            self.step, self.history = int(ck["step"]), list(ck["history"])
            self.best = ck.get("best")
            if self.best is None and self.history:
                log.warning("trainer.resume: %s/checkpoint.pt holds no best validation (it predates best-validation "
                            "tracking, or no validation so far was finite): the best is chosen among the "
                            "validations from step %d on", cfg.resume, self.step)
            self.checkpoint_step = self.step
            log.info("resumed %s at step %d", cfg.resume, self.step)

    def facts(self) -> dict:
        """What the result depends on besides the config file: checked again on resume."""
        opt = {f"optimizer.{k}": (list(v) if isinstance(v, tuple) else v)
               for k, v in self.optimizer.param_groups[0].items() if k != "params"}
        return {"mode": self.mode, "seed": self.seed, "dtype": str(self.dtype).replace("torch.", ""),
                "trainer.batch": self.cfg.batch, "trainer.val_batch": self.cfg.val_batch,
                "trainer.val_seed": self.cfg.val_seed, "trainer.grad_clip": self.cfg.grad_clip,
                "trainer.gauss_newton": self.cfg.gauss_newton, "trainer.gn_rel_eps": self.cfg.gn_rel_eps,
                "trainer.objective": getattr(self.cfg, "objective", None),
                "optimizer.type": type(self.optimizer).__name__, "tunable.type": type(self.tunable).__name__,
                **opt}

    # -- one step -------------------------------------------------------------------------
    def train_tasks(self, step: int) -> TaskBatch:
        """This rank's shard of the step's batch (the whole batch in one process)."""
        tasks = self.tasks.sample(self.cfg.batch, seed=self.seed * 1_000_003 + step, dtype=self.dtype,
                                  device=self.device, vehicle=self.loop.dynamics.vehicle)
        if self.world == 1:
            return tasks
        per = self.cfg.batch // self.world
        return tasks.split(slice(self.rank * per, (self.rank + 1) * per))

    def all_sum(self, t: torch.Tensor) -> torch.Tensor:
        if self.world > 1:
            dist.all_reduce(t, op=dist.ReduceOp.SUM)
        return t

    def gradient(self, tasks: TaskBatch):
        """Loss, per-task RMSE and crash mask; leaves the gradient in ``.grad``."""
        src = self.tunable.source(tasks.batch, tasks.n_steps)
        if self.gradient_fn is not None:  # forward-sensitivity baselines
            return self.gradient_fn(self, src, tasks)
        loss, ro = adjoint_loss(self.loop, src, *tasks.inputs(), task_features=tasks.task_features, path=self.cfg.path)
        if self.cfg.gauss_newton:  # filter ∂L/∂Θ before it reaches the tunable's parameters
            hook = attenuation_hook(ro.gains, gauss_newton_matrix(self.loop, ro.gains, tasks), self.bounds,
                                    self.cfg.gn_rel_eps)
            if isinstance(src, PolicyGains):
                src.grad_hook = hook
            else:
                src.register_hook(hook)
        ok = ~ro.crashed
        n_ok = float(self.all_sum(ok.sum().to(loss.dtype)))  # healthy tasks on all ranks
        if n_ok:
            w = task_weights(self.cfg.objective, loss.detach(), ok, n_ok)
            (w * torch.where(ok, loss, torch.zeros_like(loss))).sum().backward()
        return loss.detach(), ro.position_rmse(tasks.ref), ro.crashed, ro

    def train_step(self, step: int) -> dict:
        tasks = self.train_tasks(step)
        self.optimizer.zero_grad(set_to_none=True)
        t0 = time.perf_counter()
        with self._interrupts.section():
            loss, rmse, crashed, ro = self.gradient(tasks)
        grad_time = time.perf_counter() - t0
        n_crash = int(crashed.sum())
        if n_crash:
            log.warning("step %d: %d of %d tasks diverged and were left out of this step", step, n_crash, tasks.batch)
        if self.world > 1:
            for p in self.tunable.parameters():
                if p.grad is None:
                    p.grad = torch.zeros_like(p)
                self.all_sum(p.grad)
        params = [p for p in self.tunable.parameters() if p.grad is not None]
        if not params:
            log.warning("step %d: no gradient (all tasks diverged); step skipped", step)
            return {"loss": float("nan"), "rmse": float("nan"), "grad_time": grad_time, "grad_norm": float("nan"),
                    "crashed": n_crash, "skipped": 1}
        max_norm = self.cfg.grad_clip if self.cfg.grad_clip > 0 else float("inf")
        gnorm = float(torch.nn.utils.clip_grad_norm_(params, max_norm))
        skipped = 0
        if math.isfinite(gnorm):
            self.optimizer.step()
        else:
            skipped = 1
            log.warning("step %d: non-finite gradient norm; step skipped", step)
        ok = ~crashed
        m = {"loss": float(loss[ok].mean()) if bool(ok.any()) else float("nan"),
             "rmse": float(rmse[ok].mean()) if bool(ok.any()) else float("nan"),
             "grad_time": grad_time, "grad_norm": gnorm, "crashed": n_crash, "skipped": skipped}
        self.tb.scalars(step, {f"train/{k}": v for k, v in m.items()})
        self.tb.gains(step, ro.gains)
        return m

    # -- validation -----------------------------------------------------------------------
    @torch.no_grad()
    def validate(self) -> dict:
        vt = self.val_tasks
        ro = rollout(self.loop, self.tunable.source(vt.batch, vt.n_steps), *vt.inputs(),
                     task_features=vt.task_features, path=self.cfg.path)
        rmse = ro.position_rmse(vt.ref)
        ok = ~ro.crashed
        return {"rmse": float(rmse[ok].mean()) if bool(ok.any()) else float("nan"),
                "loss": float(ro.loss[ok].mean()) if bool(ok.any()) else float("nan"),
                "crashed": int(ro.crashed.sum()), "rollout": ro}

    def _log_val(self, step: int, v: dict):
        self.history.append({"step": step, "val_rmse": v["rmse"], "val_loss": v["loss"], "val_crashed": v["crashed"]})
        self.tb.scalars(step, {"val/rmse": v["rmse"], "val/loss": v["loss"], "val/crashed": v["crashed"]})
        if step % self.cfg.figures_every == 0 or step == self.cfg.steps:
            ro, vt = v["rollout"], self.val_tasks
            period = getattr(self.tunable, "period_steps", max(1, vt.n_steps // ro.gains.shape[1]))
            self.tb.figures(step, vt.ref[0, :, :3].cpu(), ro.x[0, :-1, :3].cpu(), ro.gains[0].cpu(), vt.dt, period)
        self._note_best(step, v)

    def _note_best(self, step: int, v: dict):
        """Keep a copy of the parameters if this validation beats the best so far: fewer crashed
        tasks first (an RMSE over fewer tasks is not comparable), then a lower RMSE."""
        if not math.isfinite(v["rmse"]) or v["crashed"] >= self.val_tasks.batch:
            return
        b = self.best
        if b is not None and (v["crashed"], v["rmse"]) >= (b["crashed"], b["rmse"]):
            return
        self.best = {"step": int(step), "rmse": float(v["rmse"]), "crashed": int(v["crashed"]),
                     "tunable": self._state_copy()}

    def _state_copy(self) -> dict:
        return {k: t.detach().clone() for k, t in self.tunable.state_dict().items()}

    # -- the run --------------------------------------------------------------------------
    def _take_over(self):
        """trainer.overwrite: remove the previous run's files now that this run has been built
        and has flown its first validation, and open a fresh TensorBoard writer (the one
        build_trainer opened sat in the old tb/)."""
        found = [m for m in self.replace if os.path.lexists(os.path.join(self.out_dir, m.rstrip("/")))]
        self.replace = []
        if not found:
            return
        tb_enabled = self.tb.writer is not None
        if "tb/" in found:
            self.tb.close()
        remove_run(self.out_dir, found)
        if "tb/" in found:
            self.tb = TBLogger(os.path.join(self.out_dir, "tb"), enabled=tb_enabled)

    def _checkpoint(self):
        save_checkpoint(self.out_dir, self.step, self.tunable, self.optimizer, self.history, self.config,
                        self.facts(), best=self.best)
        self.checkpoint_step = self.step

    def fit(self) -> dict:
        """Train to ``trainer.steps`` (or ``stop_after`` more); see the module docstring. A
        failed write (disk full, ...) raises its ``OSError``, the last checkpoint left intact."""
        # took_over: the run dir holds no other run that a checkpoint of ours would replace
        run = {"v": {"rmse": float("nan")}, "failed": None, "took_over": not self.replace, "interrupted": False}
        graceful = self.world == 1 and self._interrupts.install()
        try:
            try:
                self._steps(run)
            except KeyboardInterrupt:
                run["interrupted"] = True
            if (run["interrupted"] and graceful and self.rank == 0 and run["took_over"]
                    and self.checkpoint_step != self.step):
                self._checkpoint()  # the state at the step boundary it stopped on
            return self._result(run)
        finally:
            self._interrupts.restore()  # until here a Ctrl-C cannot cut a checkpoint or the export short
            try:
                self.tb.close()
            except OSError:  # the writer's last flush on a full disk: what it held is lost either way
                pass

    def _steps(self, run: dict):
        """The initial validation, then the steps; fills ``run`` (last validation, failure, ...)."""
        cfg, lead = self.cfg, self.rank == 0
        with self._interrupts.section():
            v = self.validate() if lead else {"rmse": float("nan")}
        if lead:
            self._take_over()
        run["took_over"] = True
        if self.step == 0 and lead:
            self._log_val(0, v)
        v.pop("rollout", None)  # only its numbers are kept: a rollout is B·N states
        run["v"] = v
        rmse_init = self.history[0]["val_rmse"] if self.history else float("nan")
        log.info("mode=%s: validation RMSE at step %d: %.4f m (initial %.4f m)", self.mode, self.step, v["rmse"],
                 rmse_init)
        end = cfg.steps if cfg.stop_after is None else min(cfg.steps, self.step + cfg.stop_after)
        bar = tqdm(range(self.step, end), initial=self.step, total=cfg.steps, desc=self.mode,
                   disable=not (cfg.progress and lead))
        try:
            for step in bar:
                m = self.train_step(step)
                self.step = step + 1
                bar.set_postfix(rmse=f"{m['rmse']:.4f}", val=f"{run['v']['rmse']:.4f}")
                bad = [n for n, p in self.tunable.named_parameters() if not bool(torch.isfinite(p).all())]
                if bad:  # never checkpoint or export them; the last checkpoint stays the last good state
                    run["failed"] = (f"parameters became non-finite at step {self.step} ({', '.join(bad)}; is "
                                     "optimizer.lr too large?); stopped, nothing exported, the last checkpoint is "
                                     "left as it was")
                    log.error("%s", run["failed"])
                    return
                if lead and (self.step % cfg.val_every == 0 or self.step == cfg.steps):
                    with self._interrupts.section():
                        v = self.validate()
                    self._log_val(self.step, v)
                    v.pop("rollout", None)
                    run["v"] = v
                    log.info("step %d: train RMSE %.4f m, validation RMSE %.4f m (%d crashed), grad %.2f s",
                             self.step, m["rmse"], v["rmse"], v["crashed"], m["grad_time"])
                if lead and (self.step % cfg.checkpoint_every == 0 or self.step == end):
                    self._checkpoint()
                if self._interrupts.requested:
                    raise KeyboardInterrupt
        finally:
            bar.close()

    def _result(self, run: dict) -> dict:
        """What :meth:`fit` returns; exports the artefact of a finished run that may be."""
        v = run["v"]
        result = {"mode": self.mode, "rmse_init": self.history[0]["val_rmse"] if self.history else float("nan"),
                  "rmse_val": v["rmse"], "steps": self.step, "out_dir": self.out_dir,
                  "finished": run["failed"] is None and not run["interrupted"] and self.step >= self.cfg.steps}
        if run["interrupted"]:
            result["interrupted"] = {"checkpoint_step": self.checkpoint_step, "took_over": run["took_over"]}
        if run["failed"] is not None:
            result["refused"] = run["failed"]
        elif result["finished"] and self.rank == 0:
            b = self.best if self.cfg.export == "best" else None
            last = None
            if b is not None and b["step"] != self.step:
                log.info("trainer.export=best: exporting step %d (validation RMSE %.4f m, %d crashed); the last "
                         "step, %d, read %.4f m (%d crashed)", b["step"], b["rmse"], b["crashed"], self.step,
                         v["rmse"], v["crashed"])
                # exported from the best parameters; the trainer keeps the last step's (as the
                # checkpoint and every other rank hold them)
                last = self._state_copy()
                self.tunable.load_state_dict(b["tunable"])
                result.update(rmse_val=b["rmse"], rmse_val_last=v["rmse"])
                v = {**v, "rmse": b["rmse"], "crashed": b["crashed"]}
            result["export_step"] = b["step"] if b is not None else self.step
            try:
                why = self.export_refusal(v)
                if why:
                    result["refused"] = why
                    log.error("no artefact exported: %s", why)
                else:
                    result["artefact"] = self.export()
            finally:
                if last is not None:
                    self.tunable.load_state_dict(last)
        return result

    def export_refusal(self, v: dict) -> Optional[str]:
        """Why the run's result must not be exported (None: it may)."""
        bad = [n for n, p in self.tunable.named_parameters() if not bool(torch.isfinite(p).all())]
        if bad:
            return f"parameters are not finite ({', '.join(bad)})"
        if v["crashed"] >= self.val_tasks.batch:
            return f"every validation task crashed ({v['crashed']} of {self.val_tasks.batch})"
        if not math.isfinite(v["rmse"]):
            return f"the validation RMSE is not finite ({v['rmse']})"
        return None

    def export(self) -> str:
        """Write ``artefact.pt`` (gains or policy, vehicle, loop settings, config) to the run folder."""
        path = os.path.join(self.out_dir, "artefact.pt")
        t = self.tunable
        common = dict(mode=self.mode, vehicle=self.loop.dynamics.vehicle, dt=self.loop.dt,
                      eso=self.loop.observer.shape, config=self.config, bounds=self.bounds,
                      loop=loop_settings(self.loop, self.tunable))
        if isinstance(t, PolicyTunable):
            art = Artefact(policy=t.policy, period_steps=t.period_steps, feature_scales=t.scales, **common)
        else:
            art = Artefact(gains=t.gains().detach().double().cpu(), period_steps=getattr(t, "period_steps", 10), **common)
        try:
            art.save(path)
        except RuntimeError as e:  # torch.save streaming into a file that cannot take it (disk full)
            if not any(w in str(e) for w in ("inline_container", "PytorchStreamWriter", "file write failed")):
                raise
            raise OSError(errno.EIO, f"torch.save could not write it ({str(e).strip().splitlines()[0][:120]})",
                          path) from None
        return path

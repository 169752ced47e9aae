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
skipped and logged. Task batches are drawn from ``seed + step``, validation tasks once
from ``val_seed``, so a resumed run continues exactly where it stopped.
"""
from __future__ import annotations

import logging
import math
import os
import time
from dataclasses import dataclass
from typing import Callable, Optional

import torch
import torch.distributed as dist
from tqdm.auto import tqdm

from ..adjoint import adjoint_loss
from ..artefact import Artefact
from ..closed_loop import ClosedLoop
from ..rollout import rollout
from ..tasks import TaskBatch, TaskDistribution
from ..gain_sources import PolicyGains
from .checkpoint import load_checkpoint, save_checkpoint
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
    gauss_newton / gn_rel_eps: Gauss–Newton attenuation of the gain gradient."""

    steps: int = 200
    batch: int = 16
    val_every: int = 20
    val_batch: int = 16
    val_seed: int = 10_000
    grad_clip: float = 1.0
    checkpoint_every: int = 20
    stop_after: Optional[int] = None
    resume: Optional[str] = None
    path: str = "eager"
    figures_every: int = 50
    gauss_newton: bool = False
    gn_rel_eps: float = 1e-3
    progress: bool = True

    def __post_init__(self):
        for name in ("steps", "batch", "val_every", "val_batch", "checkpoint_every", "figures_every"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 1):
                raise ValueError(f"trainer.{name} must be an integer >= 1, got {v!r}")
        if not (isinstance(self.grad_clip, (int, float)) and self.grad_clip >= 0):
            raise ValueError(f"trainer.grad_clip must be >= 0 (0 = off), got {self.grad_clip!r}")
        if self.stop_after is not None and not (isinstance(self.stop_after, int) and self.stop_after >= 1):
            raise ValueError(f"trainer.stop_after must be null or an integer >= 1, got {self.stop_after!r}")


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
        self.optimizer = optimizer(self.tunable.parameters())
        self.out_dir = cfg.resume or out_dir
        os.makedirs(self.out_dir, exist_ok=True)
        if tb is None or self.rank != 0:
            tb = TBLogger(os.path.join(self.out_dir, "tb"), enabled=False)
        self.tb = tb
        self.config = config or {}
        self.gradient_fn = gradient_fn
        self.history, self.step = [], 0
        self.val_tasks = tasks.sample(cfg.val_batch, seed=cfg.val_seed, dtype=dtype, device=self.device,
                                      vehicle=loop.dynamics.vehicle)
        if cfg.resume:
            ck = load_checkpoint(cfg.resume)
            self.tunable.load_state_dict(ck["tunable"])
            self.optimizer.load_state_dict(ck["optimizer"])
            self.step, self.history = int(ck["step"]), list(ck["history"])
            log.info("resumed %s at step %d", cfg.resume, self.step)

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
            obj = torch.where(ok, loss, torch.zeros_like(loss)).sum() / n_ok
            obj.backward()
        return loss.detach(), ro.position_rmse(tasks.ref), ro.crashed, ro

    def train_step(self, step: int) -> dict:
        tasks = self.train_tasks(step)
        self.optimizer.zero_grad(set_to_none=True)
        t0 = time.perf_counter()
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

    # -- the run --------------------------------------------------------------------------
    def fit(self) -> dict:
        cfg = self.cfg
        lead = self.rank == 0
        v0 = self.validate() if lead else {"rmse": float("nan")}
        if self.step == 0 and lead:
            self._log_val(0, v0)
        rmse_init = self.history[0]["val_rmse"] if self.history else float("nan")
        log.info("mode=%s: validation RMSE at step %d: %.4f m (initial %.4f m)", self.mode, self.step, v0["rmse"], rmse_init)
        end = cfg.steps if cfg.stop_after is None else min(cfg.steps, self.step + cfg.stop_after)
        bar = tqdm(range(self.step, end), initial=self.step, total=cfg.steps, desc=self.mode,
                   disable=not (cfg.progress and lead))
        v = v0
        for step in bar:
            m = self.train_step(step)
            self.step = step + 1
            bar.set_postfix(rmse=f"{m['rmse']:.4f}", val=f"{v['rmse']:.4f}")
            if lead and (self.step % cfg.val_every == 0 or self.step == cfg.steps):
                v = self.validate()
                self._log_val(self.step, v)
                log.info("step %d: train RMSE %.4f m, validation RMSE %.4f m (%d crashed), grad %.2f s",
                         self.step, m["rmse"], v["rmse"], v["crashed"], m["grad_time"])
            if lead and (self.step % cfg.checkpoint_every == 0 or self.step == end):
                save_checkpoint(self.out_dir, self.step, self.tunable, self.optimizer, self.history, self.config)
        bar.close()
        result = {"mode": self.mode, "rmse_init": rmse_init, "rmse_val": v["rmse"], "steps": self.step,
                  "finished": self.step >= cfg.steps, "out_dir": self.out_dir}
        if result["finished"] and lead:
            result["artefact"] = self.export()
        self.tb.close()
        return result

    def export(self) -> str:
        """Write ``artefact.pt`` (gains or policy, vehicle, loop settings, config) to the run folder."""
        path = os.path.join(self.out_dir, "artefact.pt")
        t = self.tunable
        common = dict(mode=self.mode, vehicle=self.loop.dynamics.vehicle, dt=self.loop.dt,
                      eso=self.loop.observer.shape, config=self.config)
        if isinstance(t, PolicyTunable):
            art = Artefact(policy=t.policy, period_steps=t.period_steps, feature_scales=t.scales, **common)
        else:
            art = Artefact(gains=t.gains().detach().double().cpu(), period_steps=getattr(t, "period_steps", 10), **common)
        art.save(path)
        return path

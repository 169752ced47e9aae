"""The forward-sensitivity (DiffTune) training modes: gradients from ``sensitivity.py``
instead of the adjoint, fed to the same optimizer through the tunable's gain schedule."""
from __future__ import annotations

import torch

from ..sensitivity import forward_sensitivity
from .gauss_newton import attenuation_hook
from .trainer import task_weights


def sensitivity_gradient_fn(mode: str):
    """``fn(trainer, source, tasks) -> (loss, rmse, crashed, rollout)`` for ``dt_*`` modes;
    leaves the gradient of the step's objective (``trainer.objective``) over the healthy
    tasks in the tunable's ``.grad``."""

    def fn(trainer, src: torch.Tensor, tasks):
        res = forward_sensitivity(trainer.loop, src.detach(), *tasks.inputs(), variant=mode,
                                  gauss_newton=trainer.cfg.gauss_newton)
        ok = ~res.rollout.crashed
        n_ok = float(trainer.all_sum(ok.sum().to(res.loss.dtype)))
        grad = res.grad * task_weights(trainer.cfg.objective, res.loss, ok, n_ok).to(res.grad.dtype)[:, None, None]
        if trainer.cfg.gauss_newton:
            grad = attenuation_hook(src.detach(), res.gauss_newton, trainer.tunable.bounds, trainer.cfg.gn_rel_eps)(grad)
        if n_ok:
            src.backward(grad.to(src.dtype))
        return res.loss, res.rollout.position_rmse(tasks.ref), res.rollout.crashed, res.rollout

    return fn

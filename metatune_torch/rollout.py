"""Closed-loop simulation of B tasks × N steps, shared by every gradient path.

:func:`simulate` runs under whatever grad mode the caller has: :func:`rollout` (no
graph, for evaluation and the adjoint's forward) and :func:`autograd_loss` (plain
autograd through the same steps, the reference the adjoint is tested against).
"""
from __future__ import annotations

import math
from typing import Optional, Union

import torch

from . import layout as L
from .closed_loop import ClosedLoop, CrashCriteria, Rollout
from .engines import make_engine
from .gain_sources import PolicyGains, schedule_index, validate_schedule


def validate_inputs(x0, xh0, ref, dist, noise, task_features=None):
    """Shapes and finiteness of a batch of tasks; raises ValueError naming the field."""
    if ref.dim() != 3 or ref.shape[-1] != L.REF_DIM:
        raise ValueError(f"ref must have shape (B, N, {L.REF_DIM}), got {tuple(ref.shape)}")
    B, N = ref.shape[:2]
    expect = {"x0": (x0, (B, L.X_DIM)), "xh0": (xh0, (B, L.XH_DIM)), "dist": (dist, (B, N, L.DIST_DIM)),
              "noise": (noise, (B, N + 1, L.NOISE_DIM))}
    for name, (t, shape) in expect.items():
        if tuple(t.shape) != shape:
            raise ValueError(f"{name} must have shape {shape}, got {tuple(t.shape)}")
    if task_features is not None and (task_features.dim() != 3 or task_features.shape[:2] != (B, N)):
        raise ValueError(f"task_features must have shape (B, N, C) = ({B}, {N}, C), got {tuple(task_features.shape)}")
    for name, t in (("x0", x0), ("xh0", xh0), ("ref", ref), ("dist", dist), ("noise", noise)):
        if t.dtype != ref.dtype or t.device != ref.device:
            raise ValueError(f"{name} has dtype/device {t.dtype}/{t.device}, expected {ref.dtype}/{ref.device} like ref")
        # min and max are finite exactly when every entry is (NaN propagates): one pass, no mask
        if t.numel() and not all(math.isfinite(float(v)) for v in t.aminmax()):
            raise ValueError(f"{name} contains NaN or inf")
    return B, N


def simulate(loop: ClosedLoop, gains: Union[torch.Tensor, PolicyGains], x0, xh0, ref, dist, noise,
             task_features: Optional[torch.Tensor] = None, crash: CrashCriteria = CrashCriteria(),
             path: str = "eager") -> Rollout:
    """Roll the loop out; gradients flow where the caller's grad mode lets them.
    ``path`` picks the step engine (``engines.PATHS``)."""
    B, N = validate_inputs(x0, xh0, ref, dist, noise, task_features)
    engine = make_engine(loop, path)
    policy = gains if isinstance(gains, PolicyGains) else None
    if policy is None:
        validate_schedule(gains, B, N)
        chunk = N  # the whole schedule in one sweep
    else:
        chunk = policy.period_steps  # one sweep per policy update
    x, xh = x0, xh0
    y = y0 = loop.measurement.step(x0, noise[:, 0])
    # an engine with a sweeper (the compiled one) writes the whole trajectory into buffers
    # it allocates once, slot 0 the initial state: no per-chunk results to stack and join
    sweeper = engine.sweeper(x0, xh0, y0, ref, dist, noise) if hasattr(engine, "sweeper") else None
    outs, thetas, feats = [], [], []
    for k0 in range(0, N, chunk):
        k1 = min(k0 + chunk, N)
        if policy is None:
            table, index = gains, schedule_index(N, gains.shape[1], gains.device)
        else:
            tk = None if task_features is None else task_features[:, k0]
            f = policy.features(k0 * loop.dt, y.detach(), xh.detach(), ref[:, k0], tk).detach()
            theta = policy.next_gains(thetas[-1] if thetas else None, f)
            feats.append(f)
            thetas.append(theta)
            table, index = theta[:, None], torch.zeros(k1 - k0, dtype=torch.long, device=theta.device)
        if sweeper is not None:
            sweeper.run(k0, k1, table, index[k0:k1] if policy is None else index)
            x, y, xh = sweeper.state(k1)
            continue
        G = time_major_take(table, index) if policy is None else table.expand(B, k1 - k0, table.shape[-1])
        out = engine.steps(x, xh, ref[:, k0:k1], dist[:, k0:k1], noise[:, k0 + 1:k1 + 1], G)
        outs.append(out)
        x, y, xh = out[2][:, -1], out[3][:, -1], out[4][:, -1]
    if sweeper is not None:
        U, ell, X, Y, XH = sweeper.outputs()
    else:
        U, ell, X, Y, XH = (_join(s, first) for s, first in zip(zip(*outs), (None, None, x0, y0, xh0)))
    crashed, first = crash.summarise(X.detach(), ref)
    return Rollout(x=X, xh=XH, u=U, y=Y, ell=ell,
                   loss=ell.mean(1), gains=gains if policy is None else torch.stack(thetas, 1),
                   features=None if policy is None else torch.stack(feats, 1), crashed=crashed, crash_step=first)


def _join(chunks, first=None):
    """``(B, K_i, ...)`` chunks (and the state ``first`` before them) -> ``(B, ΣK_i (+1), ...)``,
    stored time-major like the engines' sweeps return them, so that the adjoint's sweep
    reads it per step without a copy."""
    if first is None and len(chunks) == 1:
        return chunks[0]
    if chunks[0].dim() == 3 and chunks[0].stride(0) == 1:  # feature-major (K, n, B) storage (the
        # compiled engine's): kept, so that the adjoint's sweep reads it back without a copy either
        parts = ([] if first is None else [first.t()[None]]) + [c.permute(1, 2, 0) for c in chunks]
        return torch.cat(parts, 0).permute(2, 0, 1)
    parts = ([] if first is None else [first[None]]) + [c.transpose(0, 1) for c in chunks]
    return torch.cat(parts, 0).transpose(0, 1)


def time_major_take(gains, index):
    """``gains[:, index]`` (B, N, 18), stored time-major (see ``_join``); fixed gains (J = 1)
    as an expanded view, not an N-fold copy (every engine reads a stride-0 series)."""
    if gains.shape[1] == 1:
        return gains.expand(gains.shape[0], index.shape[0], gains.shape[2])
    return gains.transpose(0, 1)[index].transpose(0, 1)


@torch.no_grad()
def rollout(loop, gains, x0, xh0, ref, dist, noise, task_features=None, crash=CrashCriteria(),
            path: str = "eager") -> Rollout:
    """No-grad closed-loop rollout (evaluation, logging)."""
    return simulate(loop, gains, x0, xh0, ref, dist, noise, task_features, crash, path)


def autograd_loss(loop, gains, x0, xh0, ref, dist, noise, task_features=None) -> torch.Tensor:
    """Per-task loss (B,) with a full autograd graph through every step (the reference
    the adjoint is checked against; memory and time grow with the graph)."""
    return simulate(loop, gains, x0, xh0, ref, dist, noise, task_features).loss

"""Reference chunks around the tasks: take-off, lead-in onto a task, braking, hovering.

A task's reference starts in motion (a circle at 2 m/s), while a PX4 vehicle starts at rest
on the ground, so the bridge flies connecting chunks whose end state matches the next
chunk's start exactly up to jerk: per axis (x, y, z world NED, and yaw) a degree-7
polynomial in ``τ = t / T`` with position, velocity, acceleration and jerk fixed at both
ends (a two-point Hermite problem, 8 conditions, 8 coefficients). Chunks are turned into
the controller's reference by the package's own flatness map (``reference.flat_reference``)
and task features (``tasks.taylor_features``), so they look to the controller and to the
policy exactly like a task.

Sampling: a chunk of duration ``T = n dt`` holds the samples ``k = 0 .. n−1``; its end state,
at ``k = n``, is not sampled: it is the first sample of the next chunk (so consecutive chunks
neither repeat nor skip a tick).
"""
from __future__ import annotations

import math

import numpy as np
import torch

from metatune_torch.reference import flat_reference
from metatune_torch.tasks import taylor_features
from metatune_torch.trajectories.base import TrajectorySamples

N_DERIV = 4  # position .. jerk fixed at each end


def _fall(k: int, n: int) -> float:
    return float(math.perm(k, n)) if k >= n else 0.0


def hermite_coeffs(start: np.ndarray, end: np.ndarray, T: float) -> np.ndarray:
    """Coefficients (8, D) in τ of the degree-7 curve with derivatives ``start``/``end``
    (4, D: value, d/dt, d²/dt², d³/dt³) at t = 0 and t = T."""
    A = np.zeros((8, 8))
    b = np.zeros((8, start.shape[1]))
    for n in range(N_DERIV):
        A[n, n] = _fall(n, n)                                   # τ = 0: only c_n survives
        A[N_DERIV + n] = [_fall(k, n) for k in range(8)]         # τ = 1
        b[n], b[N_DERIV + n] = start[n] * T ** n, end[n] * T ** n
    return np.linalg.solve(A, b)


def _derivs(c: np.ndarray, tau: np.ndarray, T: float, orders: int = 5) -> list:
    out = []
    for n in range(orders):
        P = np.stack([_fall(k, n) * tau ** max(k - n, 0) for k in range(8)], axis=-1)  # (S, 8)
        out.append(P @ c / T ** n)
    return out


def plan_duration(start: np.ndarray, end: np.ndarray, dt: float, *, v_max: float = 2.0, a_max: float = 3.0,
                  min_time: float = 1.0) -> float:
    """Shortest ``T`` (a whole number of ``dt``) whose curve keeps |v| <= max(v_max, end speeds)
    and |a| <= max(a_max, end accelerations) (on a 64-point grid); if none of the candidates
    up to 10× the first guess does (large end jerk makes a longer curve swing wider, not
    gentler), the one with the smallest excess."""
    dist = float(np.linalg.norm(end[0, :3] - start[0, :3]))
    vlim = max(v_max, float(np.linalg.norm(end[1, :3])), float(np.linalg.norm(start[1, :3]))) * 1.05
    alim = max(a_max, float(np.linalg.norm(end[2, :3])), float(np.linalg.norm(start[2, :3]))) * 1.1
    T0 = max(min_time, 1.5 * dist / max(v_max, 1e-3))
    tau = np.linspace(0.0, 1.0, 64)
    best, best_excess = T0, math.inf
    for T in T0 * np.geomspace(1.0, 10.0, 40):
        _, v, a = _derivs(hermite_coeffs(start, end, T), tau, T, 3)
        excess = max(np.linalg.norm(v[:, :3], axis=1).max() / vlim, np.linalg.norm(a[:, :3], axis=1).max() / alim)
        if excess <= 1.0:
            best = T
            break
        if excess < best_excess:
            best, best_excess = T, excess
    return math.ceil(best / dt - 1e-9) * dt


class Chunk:
    """A reference chunk: ``ref`` (N, 25) and ``task_k`` (N, 15) float64 tensors, and its end
    state ``end`` (4, 4) [value..jerk] × [x, y, z, yaw] (world NED m…, yaw rad…)."""

    def __init__(self, ref: torch.Tensor, task_k: torch.Tensor, end: np.ndarray, name: str):
        self.ref, self.task_k, self.end, self.name = ref, task_k, end, name

    @property
    def n(self) -> int:
        return self.ref.shape[0]


def _chunk(pos, vel, acc, jerk, snap, yaw, yaw_rate, yaw_acc, end, name) -> Chunk:
    t = lambda a: torch.as_tensor(np.ascontiguousarray(a), dtype=torch.float64)[None]  # noqa: E731
    traj = TrajectorySamples(pos=t(pos), vel=t(vel), acc=t(acc), jerk=t(jerk), snap=t(snap), yaw=t(yaw),
                             yaw_rate=t(yaw_rate), yaw_acc=t(yaw_acc), coeffs=torch.zeros(1, len(yaw), 0,
                                                                                        dtype=torch.float64))
    return Chunk(flat_reference(traj)[0], taylor_features(traj)[0], end, name)


def segment(start: np.ndarray, end: np.ndarray, dt: float, T: float = None, *, name: str = "segment",
            **limits) -> Chunk:
    """Chunk from state ``start`` to ``end`` (each (4, 4), see :class:`Chunk`) in ``T`` s
    (planned by :func:`plan_duration` with ``limits`` if None)."""
    start, end = np.asarray(start, dtype=np.float64), np.asarray(end, dtype=np.float64)
    T = plan_duration(start, end, dt, **limits) if T is None else math.ceil(T / dt - 1e-9) * dt
    n = max(int(round(T / dt)), 1)
    k = np.arange(n)
    c = hermite_coeffs(start, end, T)
    d = _derivs(c, k * dt / T, T)
    return _chunk(d[0][:, :3], d[1][:, :3], d[2][:, :3], d[3][:, :3], d[4][:, :3], d[0][:, 3], d[1][:, 3],
                  d[2][:, 3], end, name)


def hover(position, yaw: float, duration: float, dt: float, name: str = "hover") -> Chunk:
    """Hold ``position`` (3,) m and ``yaw`` rad for ``duration`` s."""
    n = max(int(round(duration / dt)), 1)
    P = np.tile(np.asarray(position, dtype=np.float64), (n, 1))
    Z = np.zeros((n, 3))
    end = rest_state(position, yaw)
    return _chunk(P, Z, Z, Z, Z, np.full(n, yaw), np.zeros(n), np.zeros(n), end, name)


def rest_state(position, yaw: float) -> np.ndarray:
    s = np.zeros((N_DERIV, 4))
    s[0, :3], s[0, 3] = position, yaw
    return s


def task_start_state(ref: torch.Tensor, task_k: torch.Tensor, dt: float) -> np.ndarray:
    """State (4, 4) of a task's first sample, from its task features ``[p, v, a/2, j/6, s/24]``
    and yaw (yaw rate and acceleration by finite differences of the reference yaw)."""
    f = task_k[0].detach().cpu().numpy().astype(np.float64)
    yaw = ref[:3, 9].detach().cpu().numpy().astype(np.float64)
    s = np.zeros((N_DERIV, 4))
    s[0, :3], s[1, :3], s[2, :3], s[3, :3] = f[0:3], f[3:6], 2 * f[6:9], 6 * f[9:12]
    s[0, 3] = yaw[0]
    if len(yaw) >= 3:
        s[1, 3] = (yaw[1] - yaw[0]) / dt
        s[2, 3] = (yaw[2] - 2 * yaw[1] + yaw[0]) / dt ** 2
    return s


def task_end_state(ref: torch.Tensor, task_k: torch.Tensor, dt: float) -> np.ndarray:
    """State (4, 4) one tick after a task's last sample (Taylor step of its features)."""
    f = task_k[-1].detach().cpu().numpy().astype(np.float64)
    c = [f[0:3], f[3:6], f[6:9], f[9:12], f[12:15]]  # p, v, a/2, j/6, s/24
    s = np.zeros((N_DERIV, 4))
    for n in range(N_DERIV):  # n-th derivative of Σ c_i t^i at t = dt
        s[n, :3] = sum(_fall(i, n) * c[i] * dt ** (i - n) for i in range(n, 5))
    yaw = ref[-2:, 9].detach().cpu().numpy().astype(np.float64)
    rate = (yaw[-1] - yaw[0]) / dt if len(yaw) == 2 else 0.0
    s[0, 3], s[1, 3] = yaw[-1] + rate * dt, rate
    return s


def brake_target(state: np.ndarray, decel: float = 3.0) -> np.ndarray:
    """A rest state ahead of ``state`` along its velocity: where a smooth stop with mean
    deceleration about ``decel`` m/s² ends (``T ≈ 2 |v| / decel``, distance ``|v| T / 2``)."""
    v = state[1, :3]
    T = 2.0 * float(np.linalg.norm(v)) / max(decel, 1e-3)
    return rest_state(state[0, :3] + 0.5 * v * T, state[0, 3])

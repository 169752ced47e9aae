"""From a sampled flat-output trajectory to the controller's reference tensor.

Differential flatness (Mellinger & Kumar 2011) in NED: the specific thrust vector is
``t = g e3 − a`` (so ``f R e3 / m = t`` without disturbance), the reference attitude is
``R_ref = attitude_from_thrust_yaw(t, ψ)``, and with ``ṫ = −jerk``, ``ẗ = −snap`` the body
rate and its derivative follow from ``Ω^ = R_refᵀ Ṙ_ref`` and
``Ω̇^ = Ṙ_refᵀ Ṙ_ref + R_refᵀ R̈_ref``. ``Ṙ`` and ``R̈`` are exact time derivatives of the
construction, taken by forward-mode differentiation along the reference's local
second-order expansion in time (so no formula for them is written twice).
The result is exogenous to the closed loop: nothing differentiates through this map.
"""
from __future__ import annotations

import torch
from torch.func import jvp

from . import layout as L
from .frames import attitude_from_thrust_yaw
from .so3 import vee
from .trajectories.base import TrajectorySamples


def flat_reference(traj: TrajectorySamples, gravity: float = 9.81) -> torch.Tensor:
    """Reference tensor ``(B, N, 25)`` in the layout of ``layout.py`` (R_* slices)."""
    traj.validate()
    acc = traj.acc
    ge3 = acc.new_tensor((0.0, 0.0, gravity))
    t0, t1, t2 = ge3 - acc, -traj.jerk, -traj.snap
    y0, y1, y2 = traj.yaw, traj.yaw_rate, traj.yaw_acc
    if bool((t0.norm(dim=-1) < 1e-3 * gravity).any()):
        raise ValueError("reference.acc: the trajectory asks for (near) free fall, |g e3 − a| ≈ 0; "
                         "its attitude is undefined")

    def R_of(s):
        return attitude_from_thrust_yaw(t0 + t1 * s[..., None] + 0.5 * t2 * (s * s)[..., None],
                                        y0 + y1 * s + 0.5 * y2 * s * s)

    s0 = torch.zeros_like(y0)
    one = torch.ones_like(y0)
    R, Rd = jvp(R_of, (s0,), (one,))
    _, Rdd = jvp(lambda s: jvp(R_of, (s,), (one,))[1], (s0,), (one,))
    Rt = R.transpose(-1, -2)
    W = vee(Rt @ Rd)
    dW = vee(Rd.transpose(-1, -2) @ Rd + Rt @ Rdd)
    B, N = y0.shape
    return torch.cat((traj.pos, traj.vel, acc, y0[..., None], W, dW, R.reshape(B, N, 9)), dim=-1)


def flatness_force(a: torch.Tensor, mass: float, gravity: float = 9.81, v: torch.Tensor = None,
                   drag: float = 0.0) -> torch.Tensor:
    """Thrust vector ``f R e3 = m (g e3 − a) − c_v v`` (N, world NED, shape (..., 3)) that holds
    the acceleration ``a`` (..., 3, m/s²) at velocity ``v`` (m/s) against a linear drag
    ``c_v = drag`` (N/(m/s); none by default). The rotors push along ``−R e3``, so the
    vehicle's tilt is the angle between this vector and ``e3``."""
    F = mass * (a.new_tensor((0.0, 0.0, gravity)) - a)
    if v is not None and drag:
        F = F - drag * v
    return F


def flatness_thrust(a: torch.Tensor, mass: float, gravity: float = 9.81, v: torch.Tensor = None,
                    drag: float = 0.0) -> torch.Tensor:
    """Collective thrust ``|m (g e3 − a) − c_v v|`` (N, shape (..., 1)) that holds the world-NED
    acceleration ``a`` (..., 3) at velocity ``v`` (m/s) against a linear drag ``c_v = drag``
    (N/(m/s); none by default): what a reference asks of the rotors (:func:`flatness_force`)."""
    return flatness_force(a, mass, gravity, v, drag).norm(dim=-1, keepdim=True)


def initial_estimate(p, v, R, W, a, mass: float, gravity: float = 9.81) -> torch.Tensor:
    """Observer state (B,28) at position ``p``, velocity ``v`` (world NED), attitude ``R``
    (B,9 row-major) and body rate ``W``: no disturbance estimate, and the wrench that holds
    the acceleration ``a`` (B,3, world) with the nominal ``mass`` (thrust ``m |g e3 − a|``,
    zero torque). The training tasks and the flown controller both start the ESO here."""
    z = torch.zeros_like(p)
    return torch.cat((p, v, z, R, W, z, flatness_thrust(a, mass, gravity), z), dim=-1)


def initial_states(ref: torch.Tensor, vehicle=None, dt: float = 0.005, params: torch.Tensor = None) -> tuple:
    """Plant and observer states ``(B,95), (B,28)`` on the reference's first sample.

    Position, velocity, attitude and body rate of the reference; the motors already
    deliver the flatness thrust ``m |g e3 − a_d|`` (N, with the task's own mass) and zero
    torque; the delay line holds this same state (the vehicle has flown the reference for
    a while). ``params`` (B, ``layout.X_PAR_DIM``) are the per-task plant parameters
    (``dynamics.plant_parameters``); None: the vehicle's own, with one step of latency.
    The observer starts at the true pose (:func:`initial_estimate`)."""
    from .dynamics import fill_delay_line, plant_parameters
    from .vehicles import SIH_QUADX
    vehicle = SIH_QUADX if vehicle is None else vehicle
    r0 = ref[:, 0]
    B = r0.shape[0]
    if params is None:
        params = plant_parameters(vehicle, dt, B, delay_steps=1, dtype=ref.dtype, device=ref.device)
    params = params.to(ref.dtype)
    xh0 = initial_estimate(r0[:, L.R_P], r0[:, L.R_V], r0[:, L.R_RREF], r0[:, L.R_W], r0[:, L.R_A],
                           vehicle.mass, vehicle.gravity)
    # the true plant's wrench: the same specific thrust times the task's own mass
    mass = params[:, L.X_MASS.start - L.X_PAR.start][:, None]
    U = torch.cat((mass / vehicle.mass * xh0[:, L.XH_U][:, :1], xh0[:, L.XH_U][:, 1:]), dim=-1)
    body = torch.cat((r0[:, L.R_P], r0[:, L.R_V], r0[:, L.R_RREF], r0[:, L.R_W]), dim=-1)
    x0 = torch.cat((body, U, r0.new_zeros(B, L.X_BUF.stop - L.X_BUF.start), params), dim=-1)
    return fill_delay_line(x0), xh0

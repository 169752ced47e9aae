"""From the companion controller's tick to what PX4 accepts over MAVLink (SET_ATTITUDE_TARGET).

PX4 takes neither a thrust + torque setpoint nor actuator setpoints over MAVLink (DESIGN §8),
so the geometric controller's wrench ``u = (f, τ)`` is handed over in one of two forms:

* ``"attitude"`` (type_mask 7): the desired attitude ``R_d`` exactly as the controller built
  it for this tick (``GeometricController.desired``: ``b3 = F/|F|`` with the heading of the reference,
  ``frames.attitude_from_thrust_yaw``), and the controller's thrust ``f = F · R̂ e3``
  normalised. PX4's attitude P / rate PID then close the rotational loop with the MC_* gains
  of ``params.mc_gains(mode="attitude")``.
* ``"rates"`` (type_mask 128): the torque-equivalent body rate
  ``Ω_sp = Ω̂ + τ / (S ∘ P_rate)``: PX4's rate loop applies ``S ∘ P_rate ∘ (Ω_sp − Ω)``, which
  is the controller's ``τ`` wherever PX4's gyro agrees with the ESO's ``Ω̂`` (the
  difference acts as extra rate damping with PX4's gyro). ``P_rate`` is the MC_*RATE_P
  PX4 confirmed (``params.ParamClient.current``), ``S`` is ``params.torque_scale``.
"""
from __future__ import annotations

import numpy as np
import torch

from . import px4
from .convert import R_to_quat
from .params import thrust_to_normalised

MODES = {"attitude": px4.TYPE_MASK_ATTITUDE, "rates": px4.TYPE_MASK_RATES}


def desired_attitude(controller, xh: torch.Tensor, r: torch.Tensor, theta: torch.Tensor) -> np.ndarray:
    """``R_d`` (3, 3) of vehicle 0, body FRD -> world NED, as ``controller.step`` computed it."""
    # GeometricController.desired is the one place R_d is built; calling it keeps the
    # attitude sent to PX4 identical to the one the torque was computed for
    return controller.desired(xh, r, theta)[0].detach().cpu().numpy().astype(np.float64)


def attitude_setpoint(controller, xh, r, theta, u, vehicle, Rd=None) -> tuple:
    """``(q (w,x,y,z), thrust 0..1)`` for type_mask 7; ``Rd``: the step's own R_d if it kept it
    (``OnlineController.desired``, cpp engine: the same map, not recomputed)."""
    Rd = desired_attitude(controller, xh, r, theta) if Rd is None else np.asarray(Rd, np.float64).reshape(-1, 3, 3)[0]
    return R_to_quat(Rd), thrust_to_normalised(float(u[0, 0]), vehicle)


def rates_setpoint(u, W_hat, rate_gain: np.ndarray, vehicle, max_rate: float = 10.0) -> tuple:
    """``(Ω_sp rad/s body FRD, thrust 0..1)`` for type_mask 128; ``rate_gain = S ∘ P_rate``
    (N·m per rad/s, per axis); ``|Ω_sp|`` is clamped to ``max_rate`` per axis."""
    tau = u[0, 1:4].detach().cpu().numpy().astype(np.float64)
    W = np.asarray(W_hat, dtype=np.float64).reshape(3)
    rates = np.clip(W + tau / rate_gain, -max_rate, max_rate)
    return rates, thrust_to_normalised(float(u[0, 0]), vehicle)

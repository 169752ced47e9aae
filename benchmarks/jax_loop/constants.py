"""The plain numbers the JAX port needs, derived from a torch ``ClosedLoop``'s configuration.

Mirrors what the torch modules compute in their ``__init__`` from their constructor
arguments (``VehicleParams``, ``dt``, ``ESOShape``, ``motor_lag``, the ESO's ``saturation``
where it has one, ``ControllerLimits``, ``LossWeights``, ``CrashCriteria``): only those
configuration values are read, and
the derived constants are re-derived here the same way (so a torch-side change of a
derivation shows up as a failed float64 check, not as a silently copied number).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Tuple


@dataclass(frozen=True)
class LoopConstants:
    """Constants of the default loop (SI units; world NED, body FRD).

    Plant (``dynamics.QuadrotorDynamics``; per-task m, J, drag, damping, lag, t_max and
    delay weights live in the state's PAR block, not here):
        dt s, gravity m/s², arm m, k_yaw m (yaw torque per N of rotor thrust)
    Nominal model (observer, controller, loss; the vehicle's own numbers):
        mass kg, inertia (Jxx, Jyy, Jzz) kg·m², drag N/(m/s), angular_damping N·m/(rad/s)
    Observer (``observer.ExtendedStateObserver``):
        a_n nominal motor lag per step (1: none), alpha1, alpha2, delta_p m, delta_R rad,
        eso_saturation (predict with the wrench the nominal rotors deliver, ``A mix(u)``,
        rather than the command; False where the torch observer has no such option),
        t_max N (the nominal rotors' limit, the vehicle's max_rotor_thrust)
    Controller limits (``controller.ControllerLimits``; ``limited`` False: unlimited):
        f_min N, f_max N, tan_tilt, tau_z_max N·m, c_v_ff N/(m/s) (drag feed-forward, 0 off)
    Loss (``loss.TrackingLoss``): w_x (12), w_xh (18), lambda_u, hover N
    Crash criteria (``closed_loop.CrashCriteria``): cos_tilt_min, max_pos_error m
    """

    dt: float
    gravity: float
    arm: float
    k_yaw: float
    mass: float
    inertia: Tuple[float, float, float]
    drag: float
    angular_damping: float
    a_n: float
    alpha1: float
    alpha2: float
    delta_p: float
    delta_R: float
    eso_saturation: bool
    t_max: float
    limited: bool
    f_min: float
    f_max: float
    tan_tilt: float
    tau_z_max: float
    c_v_ff: float
    w_x: Tuple[float, ...]
    w_xh: Tuple[float, ...]
    lambda_u: float
    hover: float
    cos_tilt_min: float
    max_pos_error: float

    @classmethod
    def from_closed_loop(cls, loop, crash=None) -> "LoopConstants":
        """From ``metatune_torch.closed_loop.ClosedLoop.default(...)`` (any vehicle, dt, ESO
        shape, motor lag, limits, loss weights) and a ``CrashCriteria`` (None: its default).

        Raises ValueError for a loop whose modules are not the built-in ones."""
        names = {"dynamics": "QuadrotorDynamics", "measurement": "NoisyMeasurement",
                 "observer": "ExtendedStateObserver", "controller": "GeometricController",
                 "loss": "TrackingLoss"}
        for role, want in names.items():
            got = type(getattr(loop, role)).__name__
            if got != want:
                raise ValueError(f"the JAX port covers the default loop only: {role} is {got}, not {want}")
        veh, dt = loop.dynamics.vehicle, float(loop.dt)
        obs, ctl, wts = loop.observer, loop.controller, loop.loss.weights
        if obs.vehicle != veh or ctl.vehicle != veh or loop.loss.vehicle != veh:
            raise ValueError("the JAX port assumes one vehicle for plant, observer, controller and loss")
        tau_m = float(veh.motor_tau)
        # observer.py: a_n = 1 − exp(−dt/τ_m) via expm1, 1 without the nominal lag
        a_n = -math.expm1(-dt / tau_m) if (obs.motor_lag and tau_m > 0) else 1.0
        lim = ctl.limits
        if lim is not None:
            t4 = 4 * veh.max_rotor_thrust
            f_min, f_max = lim.thrust_min_frac * t4, lim.thrust_max_frac * t4
            tan_tilt, tau_z_max = math.tan(math.radians(lim.tilt_max_deg)), float(lim.yaw_torque_max)
            c_v_ff = float(veh.drag) if lim.drag_ff else 0.0
        else:
            f_min = f_max = tan_tilt = tau_z_max = c_v_ff = 0.0
        if crash is None:
            from metatune_torch.closed_loop import CrashCriteria
            crash = CrashCriteria()
        s = obs.shape
        return cls(dt=dt, gravity=float(veh.gravity), arm=float(veh.arm),
                   k_yaw=veh.max_rotor_torque / veh.max_rotor_thrust,
                   mass=float(veh.mass), inertia=tuple(float(j) for j in veh.inertia), drag=float(veh.drag),
                   angular_damping=float(veh.angular_damping), a_n=a_n,
                   alpha1=float(s.alpha1), alpha2=float(s.alpha2), delta_p=float(s.delta_p),
                   delta_R=float(s.delta_R), eso_saturation=bool(getattr(obs, "saturation", False)),
                   t_max=float(veh.max_rotor_thrust), limited=lim is not None, f_min=f_min, f_max=f_max,
                   tan_tilt=tan_tilt, tau_z_max=tau_z_max, c_v_ff=c_v_ff,
                   w_x=tuple(wts.w_x), w_xh=tuple(wts.w_xh), lambda_u=float(wts.lambda_u),
                   hover=float(veh.hover_thrust),
                   cos_tilt_min=math.cos(math.radians(crash.max_tilt_deg)),
                   max_pos_error=float(crash.max_pos_error))


def const(values, like):
    """A constant array of ``like``'s dtype (a float64 NumPy constant would promote a
    float32 computation under ``jax_enable_x64``)."""
    import jax.numpy as jnp
    return jnp.asarray(values, dtype=like.dtype)

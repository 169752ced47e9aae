"""The closed loop of problem (P): plant, measurement, observer, controller and loss.

One control step ``k`` (control period ``dt``), in this order::

    u_k     = h(x̂_k, r_k; θ_j)                  controller on the estimate
    ℓ_k     = ℓ(x_k, x̂_k, u_k, r_k, d_k)
    x_{k+1} = f(x_k, u_k, d_k)
    y_{k+1} = g(x_{k+1}, n_{k+1})
    x̂_{k+1} = o(x̂_k, u_k, y_{k+1}; ψ_j)

with ``j = j(k) = ⌊k J / N⌋`` the gain interval (zero-order hold of ``Θ_j = [θ_j, ψ_j]``).
The per-task loss is ``L_b = (1/N) Σ_k ℓ_k``. :func:`closed_loop_step` is the single
place where this step is written; the no-grad rollout here, the adjoint Function's
forward and the plain-autograd reference all call it.

Module roles (the interface a user module implements; ``vjp`` is optional, without it
the adjoint falls back to ``torch.func.vjp`` of ``step``)::

    dynamics.step(x, u, d) -> x⁺             dynamics.vjp(x, u, d, g) -> (gx, gu, gd)
      or, a plant that also reads the companion's side of the link (``link_inputs = True``,
      ``px4_rate_loop.PX4RatePlant``: PX4's rate loop behind a rate setpoint), with the
      estimate's body rate Ω̂_k = x̂_k[XH_W], the gains' k_Ω,j = Θ_j[G_KW] and the rate
      noise n_{k+1}[N_W] (PX4's gyro):
    dynamics.step(x, u, d, Ω̂, k_Ω, n_g) -> x⁺   dynamics.vjp(..., g) -> (gx, gu, gd, gΩ̂, gk_Ω, gn_g)
    measurement.step(x, n) -> y               measurement.vjp(x, n, g) -> (gx, gn)
    observer.step(xh, u, y, psi) -> xh⁺       observer.vjp(xh, u, y, psi, g) -> (gxh, gu, gy, gpsi)
    controller.step(xh, r, theta) -> u        controller.vjp(xh, r, theta, g) -> (gxh, gr, gtheta)
    loss.step(x, xh, u, r, d) -> ℓ (B,)       loss.vjp(x, xh, u, r, d, g) -> (gx, gxh, gu, gr, gd)

All functions are batched over the first dimension and must be written with torch ops
that ``torch.func`` can transform if they have no ``vjp``.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Optional

import torch

from . import layout as L
from .controller import ControllerLimits, GeometricController
from .dynamics import QuadrotorDynamics
from .loss import LossWeights, TrackingLoss
from .measurement import NoisyMeasurement
from .observer import ESOShape, ExtendedStateObserver
from .vehicles import SIH_QUADX, VehicleParams


@dataclass
class ClosedLoop:
    """The five modules of the loop and the control period ``dt`` (s)."""

    dynamics: Any
    measurement: Any
    observer: Any
    controller: Any
    loss: Any
    dt: float

    @classmethod
    def default(cls, vehicle: VehicleParams = SIH_QUADX, dt: float = 0.005,
                weights: LossWeights = LossWeights(), eso: ESOShape = ESOShape(),
                motor_lag: bool = True, limits: Optional[ControllerLimits] = ControllerLimits(),
                eso_saturation: bool = True, px4_rate_loop=None) -> "ClosedLoop":
        """The built-in quadrotor loop (all modules with hand-written VJPs): the plant with
        rotor allocation and saturation, motor lag, drag, damping, the delay line and
        per-task parameters; the ESO with the nominal drag, lag and (``eso_saturation``) rotor
        saturation; the controller with the drag feed-forward and ``limits`` (None: the
        unlimited textbook controller). ``px4_rate_loop`` (a ``px4_rate_loop.PX4RateLoop``):
        the loop as flown on PX4 in rates mode, the companion's torque sent as a rate setpoint
        and PX4's rate loop on its filtered gyro in the plant (``px4_rate_loop.PX4RatePlant``)."""
        plant = QuadrotorDynamics(vehicle, dt, motor_lag)
        if px4_rate_loop is not None:
            from .px4_rate_loop import PX4RatePlant
            plant = PX4RatePlant(plant, px4_rate_loop)
        return cls(plant, NoisyMeasurement(),
                   ExtendedStateObserver(vehicle, dt, eso, motor_lag=motor_lag, saturation=eso_saturation),
                   GeometricController(vehicle, limits), TrackingLoss(vehicle, weights), dt)


def _link(loop: ClosedLoop) -> bool:
    """Whether the plant reads the companion's side of the link (module docstring)."""
    return bool(getattr(loop.dynamics, "link_inputs", False))


def closed_loop_step(loop: ClosedLoop, x, xh, r, d, n_next, gains):
    """One step of the loop; returns ``(u, ell, x_next, y_next, xh_next)``."""
    u = loop.controller.step(xh, r, gains[:, L.G_THETA])
    ell = loop.loss.step(x, xh, u, r, d)
    if _link(loop):
        x_next = loop.dynamics.step(x, u, d, xh[:, L.XH_W], gains[:, L.G_KW], n_next[:, L.N_W])
    else:
        x_next = loop.dynamics.step(x, u, d)
    y_next = loop.measurement.step(x_next, n_next)
    xh_next = loop.observer.step(xh, u, y_next, gains[:, L.G_PSI])
    return u, ell, x_next, y_next, xh_next


def _scatter(g: torch.Tensor, sl: slice, width: int) -> torch.Tensor:
    """``g`` (B, k) placed at ``sl`` in zeros of (B, width) (no empty parts: the compiled
    engine's lane rewrite has no zero-width tensors)."""
    parts = [g]
    if sl.start:
        parts.insert(0, g.new_zeros(g.shape[0], sl.start))
    if width > sl.stop:
        parts.append(g.new_zeros(g.shape[0], width - sl.stop))
    return torch.cat(parts, dim=-1)


def module_vjp(module, n_inputs: int):
    """The module's hand-written ``vjp`` or a ``torch.func.vjp`` fallback of its ``step``."""
    fn = getattr(module, "vjp", None)
    if fn is not None:
        return fn

    def fallback(*args):
        inputs, g = args[:n_inputs], args[n_inputs]
        _, pull = torch.func.vjp(module.step, *inputs)
        return pull(g)

    return fallback


def closed_loop_step_vjp(loop: ClosedLoop, x, xh, u, y_next, x_next, r, d, n_next, gains, w, lam_x, lam_xh):
    """One step of the adjoint sweep (paper eqs. λ_u, λ_x̂, λ_x) for the step at ``k``.

    Inputs are the stored ``x_k, x̂_k, u_k, y_{k+1}, x_{k+1}, r_k, d_k, n_{k+1}, Θ_j``, the
    per-task loss weight ``w`` (B,) and the adjoints ``λ_x,k+1`` (of x_{k+1} through
    dynamics and loss at later steps) and ``λ_x̂,k+1``. Returns ``(λ_x,k, λ_x̂,k, ∂L/∂Θ_k (B,18),
    ∂L/∂r_k, ∂L/∂d_k, ∂L/∂n_{k+1})``.
    """
    gxh_o, gu_o, gy_o, gpsi = module_vjp(loop.observer, 4)(xh, u, y_next, gains[:, L.G_PSI], lam_xh)
    gx_m, gn = module_vjp(loop.measurement, 2)(x_next, n_next, gy_o)
    if _link(loop):
        gx_f, gu_f, gd_f, gW_f, gkW_f, gng_f = module_vjp(loop.dynamics, 6)(
            x, u, d, xh[:, L.XH_W], gains[:, L.G_KW], n_next[:, L.N_W], lam_x + gx_m)
    else:
        gx_f, gu_f, gd_f = module_vjp(loop.dynamics, 3)(x, u, d, lam_x + gx_m)
    gx_l, gxh_l, gu_l, gr_l, gd_l = module_vjp(loop.loss, 5)(x, xh, u, r, d, w)
    lam_u = gu_l + gu_f + gu_o
    gxh_h, gr_h, gth = module_vjp(loop.controller, 3)(xh, r, gains[:, L.G_THETA], lam_u)
    gxh = gxh_l + gxh_o + gxh_h
    if _link(loop):  # the link's inputs are slices of x̂, θ and n⁺: scatter their cotangents back
        gxh = gxh + _scatter(gW_f, L.XH_W, L.XH_DIM)
        gth = gth + _scatter(gkW_f, L.G_KW, L.G_THETA.stop)
        gn = gn + _scatter(gng_f, L.N_W, L.NOISE_DIM)
    return (gx_l + gx_f, gxh, torch.cat((gth, gpsi), dim=-1), gr_l + gr_h, gd_f + gd_l, gn)


@dataclass
class Rollout:
    """A closed-loop rollout (no autograd graph). Shapes: B tasks, N steps, J intervals.

    x (B,N+1,108), xh (B,N+1,28), u (B,N,4), y (B,N+1,15) (``y[:,0]`` measures x_0),
    ell (B,N), loss (B,) = mean over steps of ell, gains (B,J,18) the schedule applied,
    features (B,J,F) or None (policy inputs), crashed (B,) bool, crash_step (B,) long
    (first step flagged, N if none). The per-step series are stored time-major (a
    transposed view, so the adjoint reads them step by step without a copy): index them
    freely, call ``.contiguous()`` before ``.view``.
    """

    x: torch.Tensor
    xh: torch.Tensor
    u: torch.Tensor
    y: torch.Tensor
    ell: torch.Tensor
    loss: torch.Tensor
    gains: torch.Tensor
    features: Optional[torch.Tensor]
    crashed: torch.Tensor
    crash_step: torch.Tensor

    def position_rmse(self, ref: torch.Tensor) -> torch.Tensor:
        """Per-task position RMSE (m) over the N control steps; NaN for crashed tasks."""
        e = self.x[:, :-1, L.X_P] - ref[..., L.R_P]
        rmse = e.pow(2).sum(-1).mean(-1).sqrt()
        return torch.where(self.crashed, torch.full_like(rmse, float("nan")), rmse)


@dataclass(frozen=True)
class CrashCriteria:
    """When a rollout counts as diverged: non-finite state, tilt beyond ``max_tilt_deg``
    (angle between body z and world z), or position error beyond ``max_pos_error`` m."""

    max_tilt_deg: float = 90.0
    max_pos_error: float = 10.0

    def flags(self, x: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
        """Per step flags ``(B, N+1)`` for states ``x`` (B,N+1,≥18) against ``ref`` (B,N,25).
        Finiteness is checked on the rigid body only: a non-finite wrench, delay-line or
        parameter entry reaches it within a step, and the full (then 95-wide) state made this check
        a tenth of a loss + gradient at B = 64 (issue 15's profile)."""
        import math
        # elementwise ops on (B, N+1) slices only: a reduction over the feature dimension of
        # the compiled engine's feature-major storage (stride B) ran unvectorised, 30 of the
        # 78 ms of a B = 64, N = 2000 forward (issue 15's profile); slices are fast in either layout
        cos_tilt = x[..., 14]  # R[2,2] = e3 · R e3
        pos_ref = torch.cat((ref[..., L.R_P], ref[:, -1:, L.R_P]), dim=1)
        d = [x[..., i] - pos_ref[..., i] for i in range(3)]
        err = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt()
        # v·0 is 0 for a finite v and NaN for ±inf or NaN, so the sum is NaN iff one entry is
        # not finite (a plain sum could also overflow)
        nan_if_bad = x[..., 0] * 0
        for i in range(1, L.X_BODY_DIM):
            nan_if_bad = nan_if_bad + x[..., i] * 0
        bad = torch.isnan(nan_if_bad)
        bad |= cos_tilt < math.cos(math.radians(self.max_tilt_deg))
        bad |= err > self.max_pos_error
        return bad

    def summarise(self, x, ref):
        flags = self.flags(x, ref)
        crashed = flags.any(-1)
        n1 = flags.shape[1]
        first = torch.where(flags, torch.arange(n1, device=x.device), torch.full_like(flags, n1, dtype=torch.long))
        return crashed, first.min(-1).values.clamp(max=n1 - 1)


def loop_settings(loop: ClosedLoop, tunable=None) -> dict:
    """Plain-data settings of the loop that the flown controller must reproduce (stored as an
    artefact's ``loop`` entry): the controller's limits and drag feed-forward (``limits``, a
    dict of ``ControllerLimits`` fields or None for the unlimited controller), whether the
    ESO models the motor lag (``motor_lag``) and the rotors' saturation (``eso_saturation``),
    and the policy's rate limit (``rate_limit``, fraction of a gain's span per update; 0 =
    none), and the inner loop the plant was trained with (``px4_rate_loop``: the
    ``px4_rate_loop.PX4RateLoop`` fields as plain data, or None: the torque acted directly).
    :func:`flight_modules` reads it back."""
    limits = getattr(loop.controller, "limits", None)
    px4 = getattr(loop.dynamics, "cfg", None) if _link(loop) else None
    return {"limits": None if limits is None else dataclasses.asdict(limits),
            "motor_lag": bool(getattr(loop.observer, "motor_lag", True)),
            "eso_saturation": bool(getattr(loop.observer, "saturation", False)),
            "rate_limit": float(getattr(tunable, "rate_limit", 0.0)),
            "px4_rate_loop": None if px4 is None else px4.to_dict()}


def flight_modules(vehicle: VehicleParams, dt: float, eso: ESOShape, settings: dict) -> tuple:
    """``(observer, controller, rate_limit)`` as trained, from :func:`loop_settings`' dict.
    Keys it lacks take the defaults of :meth:`ClosedLoop.default` (an artefact from before
    they existed flies with the current defaults), except ``eso_saturation``: an artefact
    without it was trained with an ESO that predicts with the raw command, and flies so.
    ``px4_rate_loop`` changes no flown module (the companion flies the same ESO and
    controller; PX4's rate loop was the trained plant's) and is only validated here."""
    settings = settings or {}
    px4 = settings.get("px4_rate_loop")
    if px4 is not None:
        from .px4_rate_loop import PX4RateLoop
        if not isinstance(px4, dict):
            raise ValueError(f"loop.px4_rate_loop must be a dict or None, got {type(px4).__name__}")
        try:
            PX4RateLoop.from_dict(px4)
        except (TypeError, ValueError) as e:
            raise ValueError(f"loop.px4_rate_loop: {e}") from None
    lim = settings.get("limits", dataclasses.asdict(ControllerLimits()))
    limits = None if lim is None else ControllerLimits(**lim)
    obs = ExtendedStateObserver(vehicle, dt, eso, motor_lag=bool(settings.get("motor_lag", True)),
                                saturation=bool(settings.get("eso_saturation", False)))
    return obs, GeometricController(vehicle, limits), float(settings.get("rate_limit", 0.0))

"""Observer ``o``: nonlinear extended state observer (ESO) on SE(3), 6 gains.

Predict with a nominal model of the vehicle, correct with the new measurement ``y_{k+1}``
(so the map has the paper's form ``x̂⁺ = o(x̂, u, y⁺; ψ)``). The estimate ``x̂`` (28, see
``layout.py``) is ``(p̂, v̂, d̂_f, R̂, Ω̂, d̂_τ, û)``.

Nominal model (from ``VehicleParams``, not tuned): mass ``m`` (kg), inertia ``J`` (kg·m²),
linear drag ``c_v = vehicle.drag`` (N/(m/s), force ``−c_v v``, world), angular damping
``c_W = vehicle.angular_damping`` (N·m/(rad/s), torque ``−c_W Ω``, body) and the motor lag
per control step ``a_n = 1 − exp(−dt/vehicle.motor_tau)`` (``a_n = 1``, no lag, when
``motor_lag=False`` or ``motor_tau = 0``). The commanded wrench ``u = (f, τ)`` (N, N·m) is
passed through the nominal rotor allocation with saturation (``allocation.mix_quad_x`` with
the vehicle's ``max_rotor_thrust``, ``saturation=True``) and that lag, like the plant's
actuated wrench::

    u_s = A mix(u, T_max)   (u itself when saturation=False)
    û⁺  = û + a_n (u_s − û),   (f̂, τ̂) = û⁺          (the wrench acting over the step)

Why the saturation: when the rotors cannot deliver ``u`` (a roll/pitch demand beyond the
rotors' range makes the mixer give up collective thrust), an ESO that predicts with ``u``
reads the shortfall as a disturbance and its estimate winds up: the controller then asks
for even more thrust and torque, the mixer cuts more, and the loop is caught in a cycle of
saturation (measured on the PX4 peer at 4 m/s: 17.9 N commanded, 10.6–13.4 N delivered, a
5 N ``d̂_f``; with the saturation in the prediction, ``d̂_f`` stays at its 0.35 N noise floor).

Translational part, world frame NED::

    e_p  = p̂ + dt v̂ − p_m                          (prediction error, m)
    p̂⁺  = p̂ + dt (v̂ − β1 e_p)
    v̂⁺  = v̂ + dt (g e3 − f̂ R̂ e3 / m − c_v v̂ / m + d̂_f / m − β2 fal(e_p, α1))
    d̂_f⁺ = d̂_f − dt m β3 fal(e_p, α2)              (N)

Rotational part, analogous on SO(3), body frame FRD::

    e_R  = ½ vee(R_mᵀ R̄ − R̄ᵀ R_m),  R̄ = R̂ exp(dt Ω̂^)   (prediction error, rad)
    R̂⁺  = R̂ exp(dt (Ω̂ − β4 e_R)^)
    Ω̂⁺  = Ω̂ + dt (J⁻¹(τ̂ + d̂_τ − Ω̂ × JΩ̂ − c_W Ω̂) − β5 fal(e_R, α1))
    d̂_τ⁺ = d̂_τ − dt β6 J fal(e_R, α2)              (N·m)

Why the nominal drag and lag: on the evaluation plant the drag force ``−c_v v`` turns with
the velocity, and an ESO that must learn it as a "disturbance" lags it by its bandwidth;
measured there, that lag was most of the tracking error. With the known drag, damping and
motor lag in the prediction, ``d̂_f`` and ``d̂_τ`` estimate only what the nominal model does
not explain (mass/parameter error, wind, ...), and the estimate of the wrench actually
acting (``û``) is what the plant's rotors deliver rather than the instantaneous command.

``fal(e, α) = e ((e² + δ²)/δ²)^((α−1)/2)`` is a smooth surrogate of Han's fal, scaled to
unit slope at ``e = 0``: small errors see the linear ESO (poles set by β, see
``gains.py``), large errors a gain that falls off like ``|e|^(α−1)`` (less peaking).
The measured body rate enters only through ``R_m``'s history: like the position
channel, the rotational channel is driven by its lowest-order measurement.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from . import layout as L
from .allocation import allocation_matrix, mix_quad_x, mix_quad_x_vjp
from .so3 import attitude_error, attitude_error_vjp, exp_so3, exp_so3_vjp
from .vehicles import VehicleParams


@dataclass(frozen=True)
class ESOShape:
    """Fixed (not tuned) shape of the fal nonlinearity: exponents and linear zone widths."""

    alpha1: float = 0.75
    alpha2: float = 0.5
    delta_p: float = 0.05   # m
    delta_R: float = 0.05   # rad

    def __post_init__(self):
        for name in ("alpha1", "alpha2"):
            a = getattr(self, name)
            if not 0 < a <= 1:
                raise ValueError(f"eso.{name} must lie in (0, 1], got {a}")
        for name in ("delta_p", "delta_R"):
            if not getattr(self, name) > 0:
                raise ValueError(f"eso.{name} must be > 0, got {getattr(self, name)}")


def fal(e: torch.Tensor, alpha: float, delta: float) -> torch.Tensor:
    """Smooth unit-slope fal, elementwise."""
    return e * (1 + (e / delta) ** 2) ** (0.5 * (alpha - 1))


class ExtendedStateObserver:
    """Observer role: ``step(xh, u, y, psi) -> xh⁺``, ``(B,28),(B,4),(B,15),(B,6) -> (B,28)``,
    and its transposed Jacobian ``vjp``.

    ``motor_lag``: whether the nominal model lags the commanded wrench with the vehicle's
    ``motor_tau`` (``a_n < 1``) or takes it as acting at once (``a_n = 1``; then ``û⁺ = u``).
    ``saturation``: whether it predicts with the wrench the nominal rotors can deliver
    (``A mix(u, T_max)``) rather than the command itself (see the module docstring).
    """

    def __init__(self, vehicle: VehicleParams, dt: float, shape: ESOShape = ESOShape(),
                 motor_lag: bool = True, saturation: bool = False):
        if not dt > 0:
            raise ValueError(f"dt must be > 0 s, got {dt}")
        self.vehicle, self.dt, self.shape, self.motor_lag = vehicle, float(dt), shape, bool(motor_lag)
        self.m, self.g, self.J = vehicle.mass, vehicle.gravity, vehicle.inertia
        self.c_v, self.c_W = float(vehicle.drag), float(vehicle.angular_damping)
        tau_m = float(vehicle.motor_tau)
        # lag per step (dimensionless): 1 − exp(−dt/τ_m), written with expm1 for small dt/τ_m
        self.a_n = -math.expm1(-self.dt / tau_m) if (self.motor_lag and tau_m > 0) else 1.0
        self.saturation = bool(saturation)
        self.arm, self.t_max = float(vehicle.arm), float(vehicle.max_rotor_thrust)
        self.k_yaw = float(vehicle.max_rotor_torque) / self.t_max
        self._cache = {}

    def _consts(self, like):
        """``J``, ``g e3``, per-channel fal widths ``δ`` and ``d̂`` scales ``(m, m, m, J)``.

        Cached per dtype/device: ``step`` and ``vjp`` run thousands of times per sweep, and
        a fresh ``new_tensor`` is a host-to-device copy on an accelerator. Under
        ``torch.compile`` they are built in place (dynamo folds them into graph constants).
        """
        if torch.compiler.is_compiling():
            return self._build_consts(like)
        key = (like.dtype, like.device)
        c = self._cache.get(key)
        if c is None:
            # built outside inference mode: a cached inference tensor would break later autograd
            with torch.inference_mode(False):
                c = self._cache[key] = self._build_consts(like)
        return c

    def _build_consts(self, like):
        s, J = self.shape, tuple(self.J)
        return (like.new_tensor(J), like.new_tensor((0.0, 0.0, self.g)),
                like.new_tensor((s.delta_p,) * 3 + (s.delta_R,) * 3),
                like.new_tensor((self.m,) * 3 + J),
                allocation_matrix(self.arm, self.k_yaw, dtype=like.dtype, device=like.device))

    def _deliverable(self, u, A):
        """``u_s``: the wrench the nominal rotors deliver for the command ``u`` (B,4)."""
        if not self.saturation:
            return u
        return mix_quad_x(u, self.arm, self.k_yaw, self.t_max) @ A.T

    def _forward(self, xh, u, y, psi, with_output=True):
        """``step``'s map, returning ``xh⁺`` (``None`` unless ``with_output``) and the
        intermediates ``vjp`` reuses.

        ``e = (e_p, e_R)`` (B,6) stacks both prediction errors (m, rad) so that one ``fal``
        evaluation serves both channels; ``q = (e/δ)²`` and ``s_i = (1 + q)^((α_i−1)/2)``
        give ``fal(e, α_i) = e s_i`` here and its slope in ``vjp`` without a second power.
        """
        dt, m, s, a_n = self.dt, self.m, self.shape, self.a_n
        J, ge3, delta, _, A = self._consts(xh)
        p, v, df = xh[:, L.XH_P], xh[:, L.XH_V], xh[:, L.XH_DF]
        R, W, dtau = L.mat(xh[:, L.XH_R]), xh[:, L.XH_W], xh[:, L.XH_DT]
        uh = xh[:, L.XH_U]
        # nominal motor lag: the wrench over the step (lerp is exact at a_n = 1: û⁺ = u)
        uh_n = torch.lerp(uh, self._deliverable(u, A), a_n)
        f, tau = uh_n[:, L.U_F], uh_n[:, L.U_TAU]
        R_m = L.mat(y[:, L.Y_R])
        b1, b2, b3, b4, b5, b6 = psi.unbind(-1)
        col = lambda t: t[:, None]  # noqa: E731

        e_p = p + dt * v - y[:, L.Y_P]
        dtW = dt * W
        E1 = exp_so3(dtW)
        R_bar = R @ E1
        e_R = attitude_error(R_bar, R_m)
        e = torch.cat((e_p, e_R), dim=-1)
        q = (e / delta) ** 2
        s1 = (1 + q) ** (0.5 * (s.alpha1 - 1))
        s2 = (1 + q) ** (0.5 * (s.alpha2 - 1))
        phi = dt * (W - col(b4) * e_R)
        E2 = exp_so3(phi)
        saved = (R, W, f, R_m, dtW, E1, R_bar, e, q, s1, s2, phi, E2)
        if not with_output:
            return None, saved
        fal1, fal2 = e * s1, e * s2
        p_n = p + dt * (v - col(b1) * e_p)
        v_n = v + dt * (ge3 + (df - f * R[:, :, 2] - self.c_v * v) / m - col(b2) * fal1[:, :3])
        df_n = df - dt * m * col(b3) * fal2[:, :3]
        R_n = R @ E2
        W_n = W + dt * ((tau + dtau - torch.cross(W, J * W, dim=-1) - self.c_W * W) / J
                        - col(b5) * fal1[:, 3:])
        dtau_n = dtau - dt * col(b6) * J * fal2[:, 3:]
        out = torch.cat((p_n, v_n, df_n, R_n.reshape(-1, 9), W_n, dtau_n, uh_n), dim=-1)
        return out, saved

    def step(self, xh, u, y, psi):
        return self._forward(xh, u, y, psi)[0]

    def predicted_measurement(self, xh: torch.Tensor) -> torch.Tensor:
        """The measurement ``y`` (B,15) this observer predicts for its next step from
        ``x̂`` (B,28): ``p̂ + dt v̂``, ``R̄ = R̂ exp(dt Ω̂^)`` and ``Ω̂`` (the rate does not
        enter the map). Stepping with it makes both prediction errors zero, so
        ``step(xh, u, predicted_measurement(xh), psi)`` is the nominal model alone: the
        observer *coasts* (a flight computer without a fresh measurement; the disturbance
        estimates stay as they are). Not differentiated (flight use only)."""
        p, v, W = xh[:, L.XH_P], xh[:, L.XH_V], xh[:, L.XH_W]
        R_bar = L.mat(xh[:, L.XH_R]) @ exp_so3(self.dt * W)
        return torch.cat((p + self.dt * v, R_bar.reshape(-1, 9), W), dim=-1)

    def vjp(self, xh, u, y, psi, g_out):
        """Transposed Jacobian of :meth:`step`: ``(g_xh, g_u, g_y, g_psi)`` given ``g_out = dL/dx̂⁺``.

        Shapes ``(B,28), (B,4), (B,15), (B,6), (B,28) -> (B,28), (B,4), (B,15), (B,6)``. Each
        gradient uses the layout, frames and units of the quantity it is taken with respect
        to (``L`` per unit of it); ``dL/dR̂`` and ``dL/dR_m`` are w.r.t. the 9 raw matrix
        entries (ambient, not tangent vectors), matching autograd through ``step``. The
        measured body rate ``y[12:15]`` does not enter the map, so its gradient is zero.
        Analytic: the forward intermediates are recomputed, not taken from a tape.
        """
        dt, m, s, a_n = self.dt, self.m, self.shape, self.a_n
        J, _, _, scale, A = self._consts(xh)
        B = xh.shape[0]
        _, (R, W, f, R_m, dtW, E1, R_bar, e, q, s1, s2, phi, E2) = self._forward(xh, u, y, psi, with_output=False)
        gp, gv, gdf = g_out[:, L.XH_P], g_out[:, L.XH_V], g_out[:, L.XH_DF]
        gRn, gWn, gdt = L.mat(g_out[:, L.XH_R]), g_out[:, L.XH_W], g_out[:, L.XH_DT]
        Rt = R.transpose(-1, -2)

        # R̂⁺ = R̂ exp(phi): phi's cotangent is needed before e_R's, which feeds the R̄ branch
        g_phi = exp_so3_vjp(phi, Rt @ gRn)
        # Both channels share one pattern: e enters output row k (k = 0: p̂⁺ / phi, 1: v̂⁺ / Ω̂⁺,
        # 2: d̂⁺) as −dt β_k c_k F_k(e) with F = (identity, fal α1, fal α2) and c = (1, 1, m or J);
        # G, cF and D below hold, per row, that output's cotangent, c_k F_k(e) and c_k F_k'(e)
        G = torch.stack((torch.cat((gp, g_phi), -1), torch.cat((gv, gWn), -1),
                         torch.cat((gdf, gdt), -1)), dim=1)
        cF = torch.stack((e, e * s1, scale * (e * s2)), dim=1)
        # d/de [e (1+q)^((α−1)/2)] = (1+q)^((α−1)/2) (1 + α q) / (1 + q), finite for all e
        rq = 1 / (1 + q)
        D = torch.stack((torch.ones_like(e), s1 * (1 + s.alpha1 * q) * rq,
                         scale * (s2 * (1 + s.alpha2 * q) * rq)), dim=1)
        beta = psi.reshape(B, 2, 3).transpose(1, 2).repeat_interleave(3, dim=-1)
        g_e = -dt * (beta * D * G).sum(1)
        g_psi = -dt * (cF * G).reshape(B, 3, 2, 3).sum(-1).transpose(1, 2).reshape(B, 6)

        g_ep, g_eR = g_e[:, :3], g_e[:, 3:]
        g_Rbar, g_Rm = attitude_error_vjp(R_bar, R_m, g_eR)
        g_dtW = exp_so3_vjp(dtW, Rt @ g_Rbar)
        # R̂ reaches the output through R̂⁺ = R̂ E2, R̄ = R̂ E1 and the thrust axis R̂ e3 in v̂⁺
        gR = torch.baddbmm(gRn @ E2.transpose(-1, -2), g_Rbar, E1.transpose(-1, -2))
        gR[:, :, 2] -= (dt / m) * f * gv
        h = (dt / J) * gWn
        # d(Ω × JΩ) = −(JΩ)^ dΩ + Ω^ J dΩ, whose transpose maps h to JΩ × h − J (Ω × h)
        cr = torch.linalg.cross(torch.stack((J * W, W), dim=1), h[:, None, :].expand(-1, 2, -1))
        gW = gWn + dt * (g_phi + g_dtW) - cr[:, 0] + J * cr[:, 1] - self.c_W * h
        # û⁺ = (f̂, τ̂) is an output itself and drives v̂⁺ (−dt f̂ R̂e3/m) and Ω̂⁺ (dt J⁻¹ τ̂)
        g_f = -(dt / m) * (gv * R[:, :, 2]).sum(-1, keepdim=True)
        g_uh_n = g_out[:, L.XH_U] + torch.cat((g_f, h), dim=-1)
        g_xh = torch.cat((gp + g_ep, gv + dt * (gp + g_ep) - (dt * self.c_v / m) * gv,
                          gdf + (dt / m) * gv, gR.reshape(B, 9), gW, gdt + h,
                          (1 - a_n) * g_uh_n), dim=-1)
        g_u = a_n * g_uh_n
        if self.saturation:  # u_s = A mix(u): pull back through A, then the mixer's pieces
            g_u = mix_quad_x_vjp(u, self.arm, self.k_yaw, self.t_max, g_u @ A)[0]
        g_y = torch.cat((-g_ep, g_Rm.reshape(B, 9), torch.zeros_like(gW)), dim=-1)
        return g_xh, g_u, g_y, g_psi

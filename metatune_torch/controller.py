"""Controller ``h``: geometric tracking controller on SE(3) (Lee, Leok, McClamroch 2010),
with the vehicle's thrust and yaw-torque limits.

Acts on the observer's estimate ``x̂`` with axis-wise gains θ = (k_p, k_v, k_R, k_Ω) and
compensates the estimated disturbances. NED world, FRD body, thrust along −b3::

    e_p = p̂ − p_d,  e_v = v̂ − v_d
    F0  = k_p∘e_p + k_v∘e_v + m g e3 − m a_d + d̂_f − c_v v_d   (desired f R e3, N)
    F   = limit(F0)                                             (see below)
    b3d = F/|F|,  b2d = b3d × b1c / |b3d × b1c|,  b1d = b2d × b3d,  b1c = (cos ψ_d, sin ψ_d, 0)
    R_d = [b1d b2d b3d],  f = max(F · R̂ e3, 0)
    e_R = ½ vee(R_dᵀ R̂ − R̂ᵀ R_d),  Ω_c = R̂ᵀ R_d Ω_d,  e_Ω = Ω̂ − Ω_c
    τ   = −k_R∘e_R − k_Ω∘e_Ω + Ω̂ × JΩ̂ − J(Ω̂ × Ω_c − R̂ᵀ R_d Ω̇_d) − d̂_τ
    τ_z = clamp(τ_z, −τz_max, τz_max)

``−c_v v_d`` (``c_v = vehicle.drag``, N/(m/s)) is the feed-forward of the known linear drag
(``ControllerLimits.drag_ff``); the observer's nominal model carries the same drag, so
``d̂_f`` holds only the rest. ``limit`` keeps the command inside what the rotors can
deliver, in PX4's priority order (vertical thrust, then tilt, then magnitude; yaw last)::

    F_z = max(F0_z, f_min)                                   f_min = thrust_min_frac · 4 t_max
    F_h = F0_xy · min(1, F_z tan θ_max / |F0_xy|)            θ_max = tilt_max_deg
    F1  = (F_h, F_z),   F = F1 · min(1, f_max / |F1|)        f_max = thrust_max_frac · 4 t_max

so ``|F| ≤ f_max``, the angle between ``F`` and ``e3`` is at most ``θ_max`` and
``F_z ≥ min(f_min, f_max cos θ_max) > 0``; hence ``b3d`` is never horizontal, ``b3d ∦ b1c``
and ``R_d`` is defined everywhere. ``limits=None`` is the unlimited controller
(``F = F0`` without the drag term, ``f = F · R̂e3``, ``τ`` unclamped).

The feed-forward ``Ω_d, Ω̇_d`` comes from differential flatness of the reference alone
(jerk and snap, see ``reference.py``) and is expressed in the reference body frame; it
is an exogenous input here, so the loop does not differentiate through the flatness map.

With limits the map is piecewise smooth (kinks where a bound starts to bind);
:meth:`GeometricController.vjp` is the exact transposed Jacobian of the active branch,
derived by hand (no autograd). Without limits it is smooth wherever ``F ≠ 0`` and
``b3d ∦ b1c``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple, Optional

import torch

from . import layout as L
from .so3 import attitude_error, hat
from .vehicles import VehicleParams


@dataclass(frozen=True)
class ControllerLimits:
    """What the controller may command, as plain data with units.

    drag_ff          add the known drag's feed-forward ``−c_v v_d`` (``c_v = vehicle.drag``,
                     N/(m/s)) to the thrust vector
    tilt_max_deg     deg, in (0, 90): max angle between the thrust vector ``F`` and ``e3``
                     (PX4: MPC_TILTMAX_AIR)
    thrust_min_frac  in (0, 1): lower bound of ``F``'s e3 (vertical, down-positive in NED)
                     component, as a fraction of ``4 · max_rotor_thrust`` (PX4: MPC_THR_MIN)
    thrust_max_frac  in (thrust_min_frac, 1]: upper bound of ``|F|`` as a fraction of
                     ``4 · max_rotor_thrust``; below 1 it leaves headroom for attitude torques
                     (PX4: MPC_THR_MAX)
    yaw_torque_max   N·m, > 0 and finite: bound of ``|τ_z|`` (yaw has the lowest priority,
                     as in PX4's mixer)
    """

    drag_ff: bool = True
    tilt_max_deg: float = 55.0
    thrust_min_frac: float = 0.1
    thrust_max_frac: float = 0.9
    yaw_torque_max: float = 0.1

    def __post_init__(self):
        if not isinstance(self.drag_ff, bool):
            raise ValueError(f"controller.drag_ff must be a bool (True or False), got {self.drag_ff!r}")
        for name in ("tilt_max_deg", "thrust_min_frac", "thrust_max_frac", "yaw_torque_max"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"controller.{name} must be a finite number, got {v!r}")
        if not 0 < self.tilt_max_deg < 90:
            raise ValueError(f"controller.tilt_max_deg must lie in (0, 90) deg, got {self.tilt_max_deg}")
        if not 0 < self.thrust_min_frac < 1:
            raise ValueError(f"controller.thrust_min_frac must lie in (0, 1) "
                             f"(fraction of 4·max_rotor_thrust), got {self.thrust_min_frac}")
        if not self.thrust_min_frac < self.thrust_max_frac <= 1:
            raise ValueError(f"controller.thrust_max_frac must lie in (thrust_min_frac, 1] = "
                             f"({self.thrust_min_frac}, 1] (fraction of 4·max_rotor_thrust), "
                             f"got {self.thrust_max_frac}")
        if not self.yaw_torque_max > 0:
            raise ValueError(f"controller.yaw_torque_max must be > 0 N·m, got {self.yaw_torque_max}")


class _Lim(NamedTuple):
    """Active branches of the thrust limit (boolean masks as 0/1 of ``F``'s dtype) and
    what their derivatives need."""

    mz: torch.Tensor     # (B,1) F0_z > f_min (vertical component passes through)
    lt: torch.Tensor     # (B,1) |F0_xy| > F_z tan θ_max (tilt limited)
    sh: torch.Tensor     # (B,1) horizontal scale min(1, F_z tan θ_max / |F0_xy|)
    u_xy: torch.Tensor   # (B,2) F0_xy / |F0_xy| where tilt limited (else F0_xy, unused)
    lm: torch.Tensor     # (B,1) |F1| > f_max (magnitude limited)
    sm: torch.Tensor     # (B,1) magnitude scale min(1, f_max / |F1|)
    w: torch.Tensor      # (B,3) F1 / |F1|


class _Fwd(NamedTuple):
    """Intermediates of :meth:`GeometricController.step` that :meth:`~GeometricController.vjp` reuses."""

    e_p: torch.Tensor    # (B,3) position error p̂ − p_d, world, m
    e_v: torch.Tensor    # (B,3) velocity error v̂ − v_d, world, m/s
    F: torch.Tensor      # (B,3) desired thrust vector f R e3 after the limits, world, N
    nF: torch.Tensor     # (B,1) |F|, N
    b1c: torch.Tensor    # (B,3) heading direction, world
    nc: torch.Tensor     # (B,1) |b3d × b1c|
    Rd: torch.Tensor     # (B,3,3) desired attitude, body -> world
    R: torch.Tensor      # (B,3,3) estimated attitude, body -> world
    RtRd: torch.Tensor   # (B,3,3) R̂ᵀ R_d
    e_R: torch.Tensor    # (B,3) attitude error, rad
    W_c: torch.Tensor    # (B,3) R̂ᵀ R_d Ω_d, estimated body frame, rad/s
    dW_c: torch.Tensor   # (B,3) R̂ᵀ R_d Ω̇_d, estimated body frame, rad/s²
    lim: Optional[_Lim]  # thrust-limit branches (None without limits)


class GeometricController:
    """Controller role: ``step(xh, r, theta) -> u``, ``(B,28),(B,25),(B,12) -> (B,4)``.

    ``limits``: a :class:`ControllerLimits` (default: PX4-like bounds from the vehicle's
    rotor thrust) or ``None`` for the unlimited controller without drag feed-forward.
    """

    def __init__(self, vehicle: VehicleParams, limits: Optional[ControllerLimits] = ControllerLimits()):
        if limits is not None and not isinstance(limits, ControllerLimits):
            raise ValueError(f"controller limits must be a ControllerLimits or None, got {type(limits).__name__}")
        self.vehicle, self.limits = vehicle, limits
        self.m, self.g, self.J = vehicle.mass, vehicle.gravity, vehicle.inertia
        if limits is not None:
            t4 = 4 * vehicle.max_rotor_thrust
            self.f_min = limits.thrust_min_frac * t4           # N
            self.f_max = limits.thrust_max_frac * t4           # N
            self.tan_tilt = math.tan(math.radians(limits.tilt_max_deg))
            self.tau_z_max = float(limits.yaw_torque_max)      # N·m
            self.c_v = float(vehicle.drag) if limits.drag_ff else 0.0   # N/(m/s)
        self._const_cache = {}

    def _consts(self, like):
        """``(J, g e3)`` as tensors of ``like``'s dtype/device, cached: on a GPU each
        ``new_tensor`` is a blocking host-to-device copy, and step/vjp run thousands of times."""
        key = (like.dtype, like.device, self.J, self.g)
        c = self._const_cache.get(key)
        if c is None:
            c = self._const_cache[key] = (like.new_tensor(self.J), like.new_tensor((0.0, 0.0, self.g)))
        return c

    def desired(self, xh, r, theta) -> torch.Tensor:
        """The desired attitude ``R_d`` (B,3,3) the controller steers to at this estimate,
        built from the limited thrust vector (what an attitude setpoint to an autopilot
        should carry)."""
        return self._geometry(xh, r, theta).Rd

    def thrust_vector(self, xh, r, theta) -> torch.Tensor:
        """The desired thrust vector ``F = |F| R_d e3`` (B,3), world NED, N, after the limits
        (the commanded thrust is ``f = max(F · R̂ e3, 0)``)."""
        return self._geometry(xh, r, theta).F

    def _limit(self, F0):
        """``F = limit(F0)`` and its branches; every ``where`` has a finite unselected side
        (safe denominators), so neither autograd nor :meth:`vjp` sees inf/NaN at hover
        (``F0_xy = 0``)."""
        f_min, f_max, t = self.f_min, self.f_max, self.tan_tilt
        F0_xy, F0_z = F0[:, :2], F0[:, 2:]
        mz = F0_z > f_min
        F_z = torch.where(mz, F0_z, f_min)
        c = t * F_z                                            # allowed |F_xy|, > 0
        n2 = (F0_xy * F0_xy).sum(-1, keepdim=True)
        lt = n2 > c * c
        nxy = torch.sqrt(torch.where(lt, n2, torch.ones_like(n2)))   # > c > 0 where used
        sh = torch.where(lt, c / nxy, torch.ones_like(nxy))
        F1 = torch.cat((sh * F0_xy, F_z), dim=-1)
        n1 = F1.norm(dim=-1, keepdim=True)                     # ≥ F_z ≥ f_min > 0
        lm = n1 > f_max
        sm = torch.where(lm, f_max / n1, torch.ones_like(n1))
        F = sm * F1
        one = lambda mask: mask.to(F0.dtype)  # noqa: E731
        return F, _Lim(one(mz), one(lt), sh, F0_xy / nxy, one(lm), sm, F1 / n1)

    def _limit_vjp(self, lim: _Lim, g_F):
        """Transposed Jacobian of :meth:`_limit` on its active branch: ``dL/dF -> dL/dF0``."""
        # F = sm F1; where magnitude limited, F = f_max w: dF = (f_max/|F1|)(I − w wᵀ) dF1
        w = lim.w
        g_F1 = lim.sm * (g_F - lim.lm * w * (w * g_F).sum(-1, keepdim=True))
        g_Fh, g_Fz = g_F1[:, :2], g_F1[:, 2:]
        # F_h = sh F0_xy; where tilt limited, F_h = t F_z u: dF_h = t u dF_z + sh (I − u uᵀ) dF0_xy
        u = lim.u_xy
        ug = lim.lt * (u * g_Fh).sum(-1, keepdim=True)
        g_F0_xy = lim.sh * (g_Fh - u * ug)
        g_Fz = g_Fz + self.tan_tilt * ug
        return torch.cat((g_F0_xy, lim.mz * g_Fz), dim=-1)

    def _geometry(self, xh, r, theta) -> _Fwd:
        m = self.m
        _, ge3 = self._consts(xh)
        p, v, df = xh[:, L.XH_P], xh[:, L.XH_V], xh[:, L.XH_DF]
        R = L.mat(xh[:, L.XH_R])
        kp, kv = theta[:, L.G_KP], theta[:, L.G_KV]
        yaw = r[:, L.R_YAW]

        e_p, e_v = p - r[:, L.R_P], v - r[:, L.R_V]
        F = kp * e_p + kv * e_v + m * (ge3 - r[:, L.R_A]) + df
        lim = None
        if self.limits is not None:
            if self.c_v:
                F = F - self.c_v * r[:, L.R_V]
            F, lim = self._limit(F)
        nF = F.norm(dim=-1, keepdim=True)
        b3 = F / nF
        b1c = torch.cat((torch.cos(yaw), torch.sin(yaw), torch.zeros_like(yaw)), dim=-1)
        c = torch.cross(b3, b1c, dim=-1)
        nc = c.norm(dim=-1, keepdim=True)
        b2 = c / nc
        b1 = torch.cross(b2, b3, dim=-1)
        Rd = torch.stack((b1, b2, b3), dim=-1)

        e_R = attitude_error(R, Rd)
        RtRd = R.transpose(-1, -2) @ Rd
        # Ω_d and Ω̇_d are adjacent in r (layout.py): one (3×3)(3×2) product maps both
        W_cc = RtRd @ r[:, L.R_W.start:L.R_DW.stop].reshape(-1, 2, 3).transpose(-1, -2)
        return _Fwd(e_p, e_v, F, nF, b1c, nc, Rd, R, RtRd, e_R, W_cc[..., 0], W_cc[..., 1], lim)

    def _tau_raw(self, xh, theta, fw):
        """``τ`` before the yaw clamp, (B,3), body FRD, N·m."""
        J, _ = self._consts(xh)
        W, dtau = xh[:, L.XH_W], xh[:, L.XH_DT]
        kR, kW = theta[:, L.G_KR], theta[:, L.G_KW]
        return (-kR * fw.e_R - kW * (W - fw.W_c) + torch.cross(W, J * W, dim=-1)
                - J * (torch.cross(W, fw.W_c, dim=-1) - fw.dW_c) - dtau)

    def step(self, xh, r, theta):
        """Control ``u = (f [N], τ [N·m, body FRD])``, ``(B,4)``, from the estimate ``xh``,
        reference ``r`` and gains ``theta`` (layouts in ``layout.py``; ``xh[XH_U]`` is not used)."""
        fw = self._geometry(xh, r, theta)
        f = (fw.F * fw.R[:, :, 2]).sum(-1, keepdim=True)
        tau = self._tau_raw(xh, theta, fw)
        if self.limits is not None:
            f = torch.where(f > 0, f, torch.zeros_like(f))
            tz = self.tau_z_max
            tau = torch.cat((tau[:, :2], tau[:, 2:].clamp(-tz, tz)), dim=-1)
        return torch.cat((f, tau), dim=-1)

    def vjp(self, xh, r, theta, g_out):
        """Transposed Jacobian of :meth:`step`: ``g_out = dL/du (B,4) -> (dL/dxh, dL/dr, dL/dθ)``.

        Returns ``(B,28), (B,25), (B,12)`` in the layouts of ``layout.py`` (same frames and
        units as the inputs, per unit of L). ``R̂`` and ``R_ref`` are treated as free 3×3
        entries (as autograd does), not as points on SO(3); the ``R_ref`` slice of ``r``
        and the ``XH_U`` slice of ``xh`` do not enter the controller, so their gradients
        are zero. With limits, the derivative is that of the active branch of each bound
        (a saturated output passes no gradient).
        """
        m = self.m
        J, _ = self._consts(xh)
        kR, kW = theta[:, L.G_KR], theta[:, L.G_KW]
        W = xh[:, L.XH_W]
        fw = self._geometry(xh, r, theta)
        Rd, R = fw.Rd, fw.R
        b2, b3 = Rd[:, :, 1], Rd[:, :, 2]
        cross = lambda a, b: torch.cross(a, b, dim=-1)  # noqa: E731
        g_f, g_tau = g_out[:, L.U_F], g_out[:, L.U_TAU]
        if self.limits is not None:
            # f = max(f_raw, 0), τ_z = clamp(τ_z,raw): recompute the raw values' side of each bound
            f_raw = (fw.F * R[:, :, 2]).sum(-1, keepdim=True)
            tau_raw_z = self._tau_raw(xh, theta, fw)[:, 2:]
            g_f = g_f * (f_raw > 0).to(g_f.dtype)
            g_tau = torch.cat((g_tau[:, :2], g_tau[:, 2:] * (tau_raw_z.abs() < self.tau_z_max).to(g_tau.dtype)), -1)

        # torque τ(e_R, Ω̂, Ω_c, Ω̇_c = R̂ᵀR_dΩ̇_d); J is diagonal so J∘ is self-adjoint
        h = J * g_tau
        g_W = -kW * g_tau + cross(J * W, g_tau) + J * cross(g_tau, W) - cross(fw.W_c, h)
        g_Wc = kW * g_tau + cross(W, h)

        # Ω_c = A Ω_d, Ω̇_c = A Ω̇_d and e_R = ½ vee(Aᵀ − A) all read A = R̂ᵀR_d; fusing them
        # into one cotangent of A saves the two products attitude_error_vjp would cost.
        # The adjoint of e ↦ ½ vee(Aᵀ − A) is g ↦ −½ hat(g) (vee = (M32, M13, M21) as in so3.py),
        # and g_eR = −k_R∘g_τ.
        g_cc = torch.stack((g_Wc, h), dim=-1)  # (B,3,2): cotangents of [Ω_c Ω̇_c]
        g_A = g_cc @ r[:, L.R_W.start:L.R_DW.stop].reshape(-1, 2, 3) + hat(0.5 * kR * g_tau)
        g_R = Rd @ g_A.transpose(-1, -2)
        g_R[:, :, 2] += g_f * fw.F  # f = F · R̂e3
        g_Rd = R @ g_A

        # R_d = [b1 b2 b3] with b1 = b2 × b3, b2 = c/|c|, c = b3 × b1c, b3 = F/|F|
        g_b1 = g_Rd[:, :, 0]
        g_b2 = g_Rd[:, :, 1] + cross(b3, g_b1)
        g_c = (g_b2 - b2 * (b2 * g_b2).sum(-1, keepdim=True)) / fw.nc
        g_b3 = g_Rd[:, :, 2] + cross(g_b1, b2) + cross(fw.b1c, g_c)
        g_b1c = cross(g_c, b3)
        b1c = fw.b1c
        # db1c/dψ = (−sin ψ, cos ψ, 0)
        g_yaw = (b1c[:, :1] * g_b1c[:, 1:2] - b1c[:, 1:2] * g_b1c[:, :1])
        g_F = (g_b3 - b3 * (b3 * g_b3).sum(-1, keepdim=True)) / fw.nF + g_f * R[:, :, 2]
        if fw.lim is not None:
            g_F = self._limit_vjp(fw.lim, g_F)   # now dL/dF0

        # (Ω_d, Ω̇_d) cotangents Aᵀ[g_Ωc g_Ω̇c], laid out as r[10:16]
        g_Wd_dWd = (fw.RtRd.transpose(-1, -2) @ g_cc).transpose(-1, -2).reshape(-1, 6)

        g_kpv = theta[:, L.G_KP.start:L.G_KV.stop] * g_F.repeat(1, 2)  # (k_p∘g_F, k_v∘g_F)
        g_vd = -g_kpv[:, 3:]
        if self.limits is not None and self.c_v:
            g_vd = g_vd - self.c_v * g_F
        zeros = g_F.new_zeros
        g_xh = torch.cat((g_kpv, g_F, g_R.reshape(-1, 9), g_W, -g_tau, zeros(g_F.shape[0], 4)), dim=-1)
        g_r = torch.cat((-g_kpv[:, :3], g_vd, -m * g_F, g_yaw, g_Wd_dWd, zeros(g_F.shape[0], 9)), dim=-1)
        g_theta = torch.cat((fw.e_p * g_F, fw.e_v * g_F, -fw.e_R * g_tau,
                             -(W - fw.W_c) * g_tau), dim=-1)
        return g_xh, g_r, g_theta

"""Plant ``f``: quad-X rotors with saturation and lag driving an SE(3) rigid body with drag.

The training model is the loop that flies: it has the evaluation plant's rotor allocation
and saturation (one copy, ``allocation.mix_quad_x``), the motor lag, linear drag, angular
damping and a measurement delay line, and reads every physical parameter per task from the
state's constant PAR block (``layout.py``), so one batch can hold differently randomised
plants and the adjoint gives gradients w.r.t. those parameters too.

Continuous model (paper §IV, NED world, FRD body)::

    ṗ = v,   m v̇ = m g e3 − f R e3 − c_v v + d_f,   Ṙ = R Ω^,
    J Ω̇ = −Ω × JΩ − c_Ω Ω + τ + d_τ

Discrete map over one control step ``dt`` (semi-implicit Euler, drag and damping implicit
like the evaluation plant's, exact SO(3) update), differentiated exactly by ``vjp``::

    T_cmd = mix_quad_x(u, arm, k, T_max)      rotor thrusts in [0, T_max] (priority roll/pitch
                                              > collective > yaw), u = commanded wrench
    u_sat = A T_cmd                           the wrench the rotors are asked for
    u_a⁺  = u_a + a (u_sat − u_a)             first-order lag, a = 1 − exp(−dt/τ_m); the four
                                              rotors are identical and A is linear, so lagging
                                              the wrench is lagging each rotor
    (f, τ) = u_a⁺
    v⁺ = (v + dt (g e3 − f R e3 / m + d_f / m)) / (1 + dt c_v / m)
    p⁺ = p + dt v⁺
    Ω⁺ = (Ω + dt J⁻¹ (τ + d_τ − Ω × JΩ)) / (1 + dt c_Ω / J)      (J diagonal, elementwise)
    R⁺ = R exp(dt Ω⁺^)                        (stays on SO(3) up to round-off)
    BUF⁺ = [measured_part(x), BUF slots 0..MAX_DELAY−2]   (the oldest slot is dropped)
    PAR⁺ = PAR                                (PX4's rate-loop block too: this plant has none;
                                              ``px4_rate_loop.PX4RatePlant`` wraps it with one)

``m, J, c_v, c_Ω, a, T_max`` are the state's PAR entries (``X_MASS`` ... ``X_TMAX``); the
vehicle supplies only what is not randomised: the rotor geometry (``arm``, ``k =
max_rotor_torque / max_rotor_thrust``) and gravity. :func:`plant_parameters` builds the
PAR block from a vehicle with optional per-task overrides; :func:`fill_delay_line` starts
the delay line as a plant that has sat still.
"""
from __future__ import annotations

import math

import torch

from . import layout as L
from .allocation import allocation_matrix, mix_quad_x, mix_quad_x_vjp
from .measurement import measured_part
from .so3 import exp_so3, exp_so3_and_vjp
from .vehicles import VehicleParams


# -- parameters ------------------------------------------------------------------------------

def _per_task(name, value, default, batch, width, dtype, device, *, strict, unit):
    """``value`` (None: ``default``; a number, a ``width``-sequence, or a tensor of shape
    (), (width,), (B,) for width 1, (B,1) or (B,width)) as a (B,width) tensor, checked to be
    finite and > 0 (``strict``) or >= 0."""
    v = default if value is None else value
    t = torch.as_tensor(v, dtype=dtype, device=device)
    if t.dim() == 1 and width == 1 and t.shape[0] == batch:
        t = t[:, None]
    if t.dim() > 2 or (t.dim() >= 1 and t.shape[-1] not in (1, width)) or (t.dim() == 2 and t.shape[0] not in (1, batch)):
        raise ValueError(f"plant_parameters: {name} must be a number or have shape ({batch},)"
                         + (f", ({width},) or ({batch}, {width})" if width > 1 else "") + f", got shape {tuple(t.shape)}")
    t = t.expand(batch, width).clone() if t.dim() else t.reshape(1, 1).expand(batch, width).clone()
    ok = torch.isfinite(t) & ((t > 0) if strict else (t >= 0))
    if not bool(ok.all()):
        bad = t[~ok].flatten()[0].item()
        raise ValueError(f"plant_parameters: {name} must be finite and {'>' if strict else '>='} 0 {unit}, got {bad!r}")
    return t


def _delay_weights(delay_steps, batch, dtype, device):
    """One-hot delay weights (B, MAX_DELAY+1) for an int or (B,) integer tensor of steps."""
    rng = f"[0, {L.MAX_DELAY}]"
    if isinstance(delay_steps, torch.Tensor):
        if delay_steps.dtype.is_floating_point or delay_steps.dtype == torch.bool or delay_steps.dim() > 1 \
                or (delay_steps.dim() == 1 and delay_steps.shape[0] != batch):
            raise ValueError(f"plant_parameters: delay_steps must be an int or a ({batch},) integer tensor "
                             f"with entries in {rng}, got dtype {delay_steps.dtype} shape {tuple(delay_steps.shape)}")
        k = delay_steps.to(device=device, dtype=torch.long).expand(batch)
    elif isinstance(delay_steps, int) and not isinstance(delay_steps, bool):
        k = torch.full((batch,), delay_steps, dtype=torch.long, device=device)
    else:
        raise ValueError(f"plant_parameters: delay_steps must be an int in {rng} (control steps), got {delay_steps!r}")
    if bool(((k < 0) | (k > L.MAX_DELAY)).any()):
        raise ValueError(f"plant_parameters: delay_steps must lie in {rng} control steps, got {k.tolist()}")
    return torch.nn.functional.one_hot(k, L.MAX_DELAY + 1).to(dtype)


def plant_parameters(vehicle: VehicleParams, dt: float, batch: int, *, mass=None, inertia=None, drag=None,
                     angular_damping=None, motor_tau=None, t_max=None, delay_steps=0, motor_lag: bool = True,
                     dtype=torch.float64, device=None) -> torch.Tensor:
    """The PAR block ``(batch, L.X_PAR_DIM)`` of the plant state (layout.py), per task.

    Every field defaults to the vehicle's; an override is a number (all tasks) or one value
    per task, a ``(batch,)`` tensor (``inertia``: a 3-sequence or a ``(batch, 3)`` tensor):
    mass kg (> 0), inertia (Jxx, Jyy, Jzz) kg·m² (> 0), drag c_v N/(m/s) (>= 0),
    angular_damping c_Ω N·m/(rad/s) (>= 0), motor_tau s (>= 0; 0 = no lag), t_max N per
    rotor (> 0, default ``vehicle.max_rotor_thrust``). The lag per control step is
    ``a = 1 − exp(−dt/τ_m)``, and 1 where ``τ_m = 0`` or ``motor_lag`` is False.
    ``delay_steps`` (an int or a ``(batch,)`` integer tensor in ``[0, L.MAX_DELAY]``) is the
    measurement latency in control steps, stored as one-hot delay weights.
    """
    if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0):
        raise ValueError(f"plant_parameters: dt must be a finite number > 0 s, got {dt!r}")
    if isinstance(batch, bool) or not isinstance(batch, int) or batch < 1:
        raise ValueError(f"plant_parameters: batch must be an int >= 1, got {batch!r}")
    kw = dict(batch=batch, dtype=dtype, device=device)
    m = _per_task("mass", mass, vehicle.mass, width=1, strict=True, unit="kg", **kw)
    J = _per_task("inertia", inertia, vehicle.inertia, width=3, strict=True, unit="kg·m²", **kw)
    c_v = _per_task("drag", drag, vehicle.drag, width=1, strict=False, unit="N/(m/s)", **kw)
    c_W = _per_task("angular_damping", angular_damping, vehicle.angular_damping, width=1, strict=False,
                    unit="N·m/(rad/s)", **kw)
    tau = _per_task("motor_tau", motor_tau, vehicle.motor_tau, width=1, strict=False, unit="s", **kw)
    tmax = _per_task("t_max", t_max, vehicle.max_rotor_thrust, width=1, strict=True, unit="N", **kw)
    # exact lag of a held command over dt; the safe divisor keeps the unused branch finite
    lagged = tau > 0
    a = torch.where(lagged, 1 - torch.exp(-dt / torch.where(lagged, tau, torch.ones_like(tau))), torch.ones_like(tau))
    if not motor_lag:
        a = torch.ones_like(a)
    w = _delay_weights(delay_steps, batch, dtype, device)
    # PX4's rate loop (layout.X_PX4): no rate gain set yet, filter at rest (fill_delay_line
    # puts it on the body rate); only px4_rate_loop.PX4RatePlant moves these entries
    px4 = torch.zeros(batch, L.X_PX4_DIM, dtype=dtype, device=device)
    return torch.cat((m, J, c_v, c_W, a, tmax, w, px4), dim=-1)


def fill_delay_line(x: torch.Tensor) -> torch.Tensor:
    """A copy of the plant state ``x`` (B,108) with every delay-line slot set to its own
    measured part, and PX4's gyro filter (``layout.X_GYRO_*``) at rest on the body rate: the
    past of a plant that has sat still, which is what a fresh start has."""
    x = x.clone()
    x[:, L.X_BUF] = measured_part(x).repeat(1, L.MAX_DELAY)
    W = x[:, L.X_W]
    x[:, L.X_GYRO_F], x[:, L.X_GYRO_S1], x[:, L.X_GYRO_S2] = W, W, W
    return x


def _check_state(x: torch.Tensor, u: torch.Tensor, d: torch.Tensor):
    if x.dim() != 2 or x.shape[1] != L.X_DIM or tuple(u.shape) != (x.shape[0], L.U_DIM) \
            or tuple(d.shape) != (x.shape[0], L.DIST_DIM):
        raise ValueError(f"dynamics: x, u, d must have shapes (B, {L.X_DIM}), (B, {L.U_DIM}), (B, {L.DIST_DIM}), "
                         f"got {tuple(x.shape)}, {tuple(u.shape)}, {tuple(d.shape)}")


# -- the plant -------------------------------------------------------------------------------

class QuadrotorDynamics:
    """Plant role: ``step(x, u, d) -> x⁺`` with shapes ``(B,108), (B,4), (B,6) -> (B,108)``.

    ``u`` is the commanded wrench ``[f N, τ N·m body FRD]``, ``d = [d_f N world NED, d_τ N·m
    body FRD]``. The physical parameters are the state's (per task); ``motor_lag`` only sets
    the default lag of :meth:`default_parameters` (False: the command's allocated wrench
    acts at once, ``a = 1``).
    """

    def __init__(self, vehicle: VehicleParams, dt: float, motor_lag: bool = True):
        if not dt > 0:
            raise ValueError(f"dt must be > 0 s, got {dt}")
        self.vehicle, self.dt, self.motor_lag = vehicle, float(dt), bool(motor_lag)
        self.g = vehicle.gravity
        self.arm = vehicle.arm
        self.k_yaw = vehicle.max_rotor_torque / vehicle.max_rotor_thrust  # m: yaw torque per N of thrust

    def default_parameters(self, batch: int, dtype=torch.float64, device=None, delay_steps=0) -> torch.Tensor:
        """PAR block (batch, L.X_PAR_DIM) of this vehicle (see :func:`plant_parameters`)."""
        return plant_parameters(self.vehicle, self.dt, batch, delay_steps=delay_steps, motor_lag=self.motor_lag,
                                dtype=dtype, device=device)

    def allocation(self, like: torch.Tensor) -> torch.Tensor:
        """``A`` (4,4), ``[f, τ] = A T`` for rotor thrusts ``T`` (dtype/device of ``like``)."""
        return allocation_matrix(self.arm, self.k_yaw, dtype=like.dtype, device=like.device)

    @staticmethod
    def _params(x: torch.Tensor):
        """``m (B,1) kg, J (B,3) kg·m², c_v (B,1), c_Ω (B,1), a (B,1), T_max (B,1) N`` from PAR."""
        return (x[:, L.X_MASS], x[:, L.X_INERTIA], x[:, L.X_DRAG], x[:, L.X_ANGDAMP],
                x[:, L.X_LAG], x[:, L.X_TMAX])

    def actuated(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """``(u_a⁺, u_sat)``: the lagged wrench after the step and the allocated one, (B,4) each."""
        A = self.allocation(x)
        u_sat = mix_quad_x(u, self.arm, self.k_yaw, x[:, L.X_TMAX]) @ A.T
        # lerp: a = 1 delivers u_sat exactly (u_a + (u_sat − u_a) would not, by round-off)
        return torch.lerp(x[:, L.X_U], u_sat, x[:, L.X_LAG]), u_sat

    def step(self, x: torch.Tensor, u: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
        _check_state(x, u, d)
        dt = self.dt
        m, J, c_v, c_W, _, _ = self._params(x)
        u_a, _ = self.actuated(x, u)
        f, tau = u_a[:, L.U_F], u_a[:, L.U_TAU]
        v, R, W = x[:, L.X_V], L.mat(x[:, L.X_R]), x[:, L.X_W]
        ge3 = x.new_tensor((0.0, 0.0, self.g))
        v_n = (v + dt * (ge3 - f * R[:, :, 2] / m + d[:, L.D_F] / m)) / (1 + dt * c_v / m)
        p_n = x[:, L.X_P] + dt * v_n
        W_n = (W + dt * (tau + d[:, L.D_TAU] - torch.cross(W, J * W, dim=-1)) / J) / (1 + dt * c_W / J)
        R_n = R @ exp_so3(dt * W_n)
        # the state before the step is one step old at k+1; the oldest slot falls off
        buf = torch.cat((measured_part(x), x[:, L.X_BUF.start:L.X_BUF.stop - L.Y_DIM]), dim=-1)
        return torch.cat((p_n, v_n, R_n.reshape(-1, 9), W_n, u_a, buf, x[:, L.X_PAR]), dim=-1)

    def vjp(self, x: torch.Tensor, u: torch.Tensor, d: torch.Tensor, g_out: torch.Tensor):
        """Transposed Jacobian of :meth:`step`: ``(gx, gu, gd)`` given ``g_out = dL/dx⁺``.

        Shapes ``(B,108), (B,4), (B,6), (B,108) -> (B,108), (B,4), (B,6)``; every gradient uses
        the layout (and hence the frames) of the quantity it is taken with respect to, in
        units of ``L`` per unit of that quantity. ``gx`` includes the delay line and the PAR
        block (mass, inertia, drag, damping, lag, t_max through the mixer; the delay
        weights only carry ``dL/dPAR⁺``). ``dL/dR`` is the gradient w.r.t. the 9 raw matrix
        entries (ambient, not a tangent vector), matching autograd through ``step``.
        Analytic: the forward intermediates are recomputed, not taken from a tape.
        """
        _check_state(x, u, d)
        dt = self.dt
        m, J, c_v, c_W, a, t_max = self._params(x)
        U = x[:, L.X_U]
        u_a, u_sat = self.actuated(x, u)
        f, tau = u_a[:, L.U_F], u_a[:, L.U_TAU]
        v, R, W = x[:, L.X_V], L.mat(x[:, L.X_R]), x[:, L.X_W]
        Re3, d_f = R[:, :, 2], d[:, L.D_F]
        ge3 = x.new_tensor((0.0, 0.0, self.g))
        den_v = 1 + dt * c_v / m
        v_n = (v + dt * (ge3 - f * Re3 / m + d_f / m)) / den_v
        JW = J * W
        q = tau + d[:, L.D_TAU] - torch.cross(W, JW, dim=-1)      # net torque before damping
        den_W = 1 + dt * c_W / J
        W_n = (W + dt * q / J) / den_W

        gp, gv, gRn, gWn = g_out[:, L.X_P], g_out[:, L.X_V], L.mat(g_out[:, L.X_R]), g_out[:, L.X_W]
        # p⁺ = p + dt v⁺, so v⁺ collects its own cotangent plus dt times p⁺'s
        gv_n = gv + dt * gp
        # R⁺ = R E(phi), phi = dt Ω⁺: dL/dR = G Eᵀ and dL/dE = Rᵀ G (G = dL/dR⁺)
        E, g_phi = exp_so3_and_vjp(dt * W_n, R.transpose(-1, -2) @ gRn)
        gR = gRn @ E.transpose(-1, -2)
        gW_n = gWn + dt * g_phi

        # v⁺ = v̄ / den_v with v̄ = v + dt (g e3 − f R e3/m + d_f/m) and den_v = 1 + dt c_v/m
        gv_bar = gv_n / den_v
        g_den_v = -(gv_n * v_n).sum(-1, keepdim=True) / den_v
        # v̄ reads R only through its third column R e3 (thrust axis); gR is a fresh tensor
        gR[:, :, 2] -= (dt / m) * f * gv_bar
        gf = -(dt / m) * (gv_bar * Re3).sum(-1, keepdim=True)
        # m enters v̄ as 1/m (thrust and disturbance accelerations) and den_v as c_v/m
        g_m = (dt / (m * m)) * ((gv_bar * (f * Re3 - d_f)).sum(-1, keepdim=True) - g_den_v * c_v)
        g_cv = (dt / m) * g_den_v

        # Ω⁺ = Ω̄ / den_W with Ω̄ = Ω + dt q / J and den_W = 1 + dt c_Ω / J (all elementwise)
        gW_bar = gW_n / den_W
        g_den_W = -gW_n * W_n / den_W
        g_cW = (g_den_W * dt / J).sum(-1, keepdim=True)
        # τ and d_τ enter Ω̄ identically, as dt J⁻¹ (·): h = dL/dq
        h = (dt / J) * gW_bar
        # d(Ω × JΩ) = −(JΩ)^ dΩ + Ω^ J dΩ, whose transpose maps h to JΩ × h − J (Ω × h)
        gW = gW_bar - torch.cross(JW, h, dim=-1) + J * torch.cross(W, h, dim=-1)
        # J: 1/J in Ω̄ and den_W, and J∘Ω in the gyroscopic term (−h·(Ω × (dJ∘Ω)) = dJ·(Ω∘(Ω × h)))
        g_J = -h * q / J - g_den_W * (dt * c_W) / (J * J) + W * torch.cross(W, h, dim=-1)

        # u_a⁺ = lerp(u_a, u_sat, a): its cotangent is the body's plus the state's own
        gu_a = torch.cat((gf, h), dim=-1) + g_out[:, L.X_U]
        gU = (1 - a) * gu_a
        g_a = (gu_a * (u_sat - U)).sum(-1, keepdim=True)
        # u_sat = A T_cmd, T_cmd = mix(u, T_max)
        gu, g_tmax = mix_quad_x_vjp(u, self.arm, self.k_yaw, t_max, (a * gu_a) @ self.allocation(x))

        # BUF⁺ slot 0 = measured_part(x) = (p, R, Ω); slot i = BUF slot i−1 (the last is dropped)
        g_buf = g_out[:, L.X_BUF]
        g0 = g_buf[:, :L.Y_DIM]
        gR = gR.reshape(-1, 9) + g0[:, L.Y_R]
        g_shift = torch.cat((g_buf[:, L.Y_DIM:], g_buf.new_zeros(g_buf.shape[0], L.Y_DIM)), dim=-1)

        # PAR⁺ = PAR, plus what each parameter did in the step
        g_par = torch.cat((g_m, g_J, g_cv, g_cW, g_a, g_tmax,
                           x.new_zeros(x.shape[0], L.MAX_DELAY + 1 + L.X_PX4_DIM)), dim=-1)
        g_par = g_par + g_out[:, L.X_PAR]
        gx = torch.cat((gp + g0[:, L.Y_P], gv_bar, gR, gW + g0[:, L.Y_W], gU, g_shift, g_par), dim=-1)
        gd = torch.cat(((dt / m) * gv_bar, h), dim=-1)
        return gx, gu, gd

"""The loop that flies on PX4 (rates mode), in the training model.

On PX4 (``px4_bridge``, ``backend.mode=rates``, SET_ATTITUDE_TARGET type_mask 128, the
default) the companion does not apply its torque: each control tick ``k`` it sends the
torque-equivalent body-rate setpoint and the normalised thrust (``px4_bridge/setpoints.py``
``rates_setpoint``), held by PX4 until the next one::

    Ω_sp,k = clamp(Ω̂_k + τ_k / K, ±max_rate_sp)        rad/s, body FRD
    K      = S ∘ P_rate                                 N·m/(rad/s), per axis
    S      = (2√2·arm·T_max, 2√2·arm·T_max, 4·Q_max)    N·m per unit of PX4's normalised torque

and PX4's rate controller, at its own rate (SIH: the gyro rate min(IMU_GYRO_RATEMAX,
IMU_INTEG_RATE) = min(400, 200) = 200 Hz, i.e. once per 5 ms control period; ``rate_hz``),
applies ``τ_n = P_rate ∘ (Ω_sp − Ω_f)`` (normalised; MC_*RATE_I = D = FF = 0 and K = 1 as the
bridge sets them, MC_YAW_TQ_CUTOFF = 0: no yaw torque filter) on its low-passed gyro ``Ω_f``
(IMU_GYRO_CUTOFF = 40 Hz, PX4's 2nd-order Butterworth ``math::LowPassFilter2p`` at the gyro
rate), then the control allocator with saturation. So the applied torque is::

    τ_applied = τ_k + K ∘ (Ω̂_k − Ω_f(t))

the companion's rate damping re-evaluated by PX4 on a fresher, filtered, noisy gyro.

How the training model carries it (:class:`PX4RatePlant`, a wrapper of the plant
``dynamics.QuadrotorDynamics``). The controller and the observer are *unchanged*: ``u_k =
(f_k, τ_k)`` stays the companion's wrench exactly as ``online.OnlineController`` computes it
in flight, and the ESO predicts with it, as it does in flight (``online.py`` and the C++
step generated from these modules, ``step_codegen.py``, need no change). What PX4 does between the companion's command and the
rotors is plant: ``PX4RatePlant.step(x, u, d, Ω̂, k_Ω, n_g)`` also reads the companion's side
of the link, the estimate's body rate ``Ω̂_k`` that the setpoint adds, the current ``k_Ω``
(from which PX4's gain is set at the first tick) and the gyro noise sample, so
``closed_loop.closed_loop_step`` hands it those (``link_inputs = True``). Chosen over
carrying ``K∘Ω_sp`` in the command's torque channel (and an ESO that subtracts ``K∘Ω̂``):
that needs ``K`` in the controller and the observer too, changes the meaning of ``u`` (its
effort weight, the logs' ``u``) and gives the same map.

Per control step of ``dt`` s, ``n = rate_hz · dt`` substeps of ``h = dt / n`` (PX4's rate loop
and the SIH physics share the gyro rate)::

    K      = K_x                     if the state's rate_set, else clamp(k_Ω, K_lo, K_hi)
    Ω_sp   = clamp(Ω̂ + τ / K, −max_rate_sp, max_rate_sp)
    s      = T_max / T_max,nom       (normalised actuators: PX4 scales its normalised wrench by
                                      the rotors it has; 1 with normalised_actuators=False)
    for i in 0..n−1:
        τ_i   = K ∘ (Ω_sp − Ω_f,i)
        body  = plant step of h with the command s·(f, τ_i)  (mixer + saturation, motor lag
                with a_h = 1 − (1 − a)^(1/n), drag, rigid body: dynamics.QuadrotorDynamics)
        Ω_f,i+1 = LPF2(Ω_body + n_g)                 (PX4's filter, one sample per substep)
    BUF⁺, PAR⁺ as the plant's; K⁺ = K, rate_set⁺ = 1

``K`` is what the bridge sets: ``MC_*RATE_P = clamp(k_Ω / S, PX4's range)`` from the first
gains it flies (``px4_bridge/backend.py`` ``_first_gains``: the artefact's gains, or for a
policy its output at the flight's first estimate), confirmed and then held for the whole flight
(in rates mode the bridge streams no gains): in the model, set from ``k_Ω`` at a task's first
step and held in the state (``layout.X_RATE_GAIN``), so a schedule's or a policy's later
``k_Ω`` changes the companion's torque but not PX4's gyro damping, as on PX4. The bridge sets it
once per flight from the first task; the model once per task.

Units and frames: body FRD, rad/s, N·m, N; ``n_g`` is the task noise sequence's rate channel
``n[k+1][N_W]`` (rad/s), which the ESO does not read (it is driven by the attitude
measurement; ``observer.py``) and the loss neither: it is PX4's gyro noise, drawn per axis by
:func:`px4_tasks` (SIH: 0.14 / 0.07 / 0.03 rad/s). The same sample is the measured rate ``y_Ω``
the policy's features read (detached); in flight ODOMETRY's rate is PX4's filtered gyro, whose
noise is ~0.6× the raw sample's at 40 Hz of 200 Hz. With substeps the control step's sample is
held over them (the noise then has the control period's correlation; n = 1 on SIH). The
estimate's age (``latency_ms``) is the delay line's (``layout.X_DELAY_W``, fractional
delays as a mixture of the two neighbouring whole steps): measured on PX4 SITL an estimate is
8 / 12 / 16 ms old (p5 / p50 / p95) when PX4 applies the command, of which the bridge
extrapolates the part since the sample's arrival at constant v, Ω
(``telemetry.StateSample.extrapolated``): uniform over the 8 ms ODOMETRY grid, 4 ms on
average, so the model's delay is the rest, 4–12 ms per task.

Not modelled: PX4's float32 parameter rounding, the bridge's thrust clamp to [0, 1]
(the mixer already bounds each rotor), a setpoint sent less often than every tick
(``offboard.setpoint_rate_hz`` below ``1/dt``), gyro notch filters (off by default),
the EKF's own filtering. The forward-sensitivity modes (``dt_*``, Gauss–Newton attenuation) read
the plant through ``sensitivity.step_jacobians``, which calls plants with three inputs: they
are refused with this option (``training/build.py``).
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace
from typing import Optional

import torch

from . import layout as L
from .dynamics import QuadrotorDynamics
from .measurement import measured_part, measured_part_vjp
from .vehicles import VehicleParams

# PX4 v1.16.0's ranges of MC_ROLLRATE_P, MC_PITCHRATE_P, MC_YAWRATE_P (px4_bridge/px4.py PARAMS)
P_RATE_LO = (0.01, 0.01, 0.0)
P_RATE_HI = (0.5, 0.6, 0.6)
# the training bounds' floor of P_rate where PX4's range starts at 0 (K divides the setpoint)
P_RATE_FLOOR = 0.01


def torque_scale(vehicle: VehicleParams) -> tuple:
    """``S`` (roll, pitch, yaw) in N·m per unit of PX4's normalised torque: PX4 normalises its
    quad-X mix to ±1/√2 per rotor in roll/pitch and ±1 in yaw, and SIH's rotor i gives
    ``u_i T_max`` N and ``u_i Q_max`` N·m (``px4_bridge/params.py`` derives it)."""
    s = 2.0 * math.sqrt(2.0) * vehicle.arm * vehicle.max_rotor_thrust
    return (s, s, 4.0 * vehicle.max_rotor_torque)


def _pair(name, value, lo_ok=0.0, hi_ok=None):
    try:
        lo, hi = (float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"inner_loop.{name} must be a pair [lo, hi], got {value!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and lo_ok <= lo <= hi and (hi_ok is None or hi <= hi_ok)):
        rng = f"[{lo_ok}, {hi_ok}]" if hi_ok is not None else f">= {lo_ok}"
        raise ValueError(f"inner_loop.{name} must be [lo, hi] with lo <= hi within {rng}, got {list(value)}")
    return lo, hi


def _triple(name, value, lo_ok=0.0):
    try:
        t = tuple(float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"inner_loop.{name} must be 3 numbers (roll, pitch, yaw), got {value!r}") from None
    if len(t) != 3 or not all(math.isfinite(v) and v >= lo_ok for v in t):
        raise ValueError(f"inner_loop.{name} must be 3 finite numbers >= {lo_ok} (roll, pitch, yaw), got {value!r}")
    return t


@dataclass(frozen=True)
class PX4RateLoop:
    """PX4's rate loop behind the companion (module docstring), as plain data with units.

    rate_hz           Hz, PX4's rate-loop (= SIH gyro and physics) rate; ``rate_hz · dt`` must be
                      a whole number >= 1 of substeps (SIH: 200 Hz, one per 5 ms step)
    gyro_cutoff_hz    Hz, IMU_GYRO_CUTOFF (2nd-order low-pass); 0 or >= rate_hz/2: no filter (PX4)
    max_rate_sp       rad/s, the bridge's clamp of each rate setpoint (``offboard.max_rate_sp``)
    p_rate_lo/hi      MC_ROLLRATE_P, MC_PITCHRATE_P, MC_YAWRATE_P ranges (PX4 v1.16.0)
    normalised_actuators  PX4 and SIH work in normalised thrust and torque: a task whose rotors
                      give ``T_max`` N instead of the nominal vehicle's gets the whole command
                      scaled by ``T_max / T_max,nom``
    latency_ms        per-task estimate delay after the bridge's extrapolation, uniform in
                      [lo, hi] ms, at most ``layout.MAX_DELAY`` steps (:func:`px4_tasks`)
    gyro_noise        rad/s, PX4's gyro noise std per axis (SIH v1.16.0: 0.14, 0.07, 0.03)
    gyro_noise_scale  per-task factor on ``gyro_noise``, uniform in [lo, hi]
    """

    rate_hz: float = 200.0
    gyro_cutoff_hz: float = 40.0
    max_rate_sp: float = 10.0
    p_rate_lo: tuple = P_RATE_LO
    p_rate_hi: tuple = P_RATE_HI
    normalised_actuators: bool = True
    latency_ms: tuple = (4.0, 12.0)
    gyro_noise: tuple = (0.14, 0.07, 0.03)
    gyro_noise_scale: tuple = (0.5, 1.5)

    def __post_init__(self):
        for name in ("rate_hz", "max_rate_sp"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v > 0):
                raise ValueError(f"inner_loop.{name} must be a finite number > 0, got {v!r}")
        c = self.gyro_cutoff_hz
        if isinstance(c, bool) or not isinstance(c, (int, float)) or not (math.isfinite(c) and c >= 0):
            raise ValueError(f"inner_loop.gyro_cutoff_hz must be a finite number >= 0 Hz (0: no filter), got {c!r}")
        if not isinstance(self.normalised_actuators, bool):
            raise ValueError(f"inner_loop.normalised_actuators must be true or false, "
                             f"got {self.normalised_actuators!r}")
        lo, hi = _triple("p_rate_lo", self.p_rate_lo), _triple("p_rate_hi", self.p_rate_hi)
        if not all(a < b for a, b in zip(lo, hi)) or not all(b > 0 for b in hi):
            raise ValueError(f"inner_loop.p_rate_lo must be < p_rate_hi per axis (and hi > 0), got {lo} and {hi}")
        object.__setattr__(self, "p_rate_lo", lo)
        object.__setattr__(self, "p_rate_hi", hi)
        object.__setattr__(self, "latency_ms", _pair("latency_ms", self.latency_ms))
        object.__setattr__(self, "gyro_noise", _triple("gyro_noise", self.gyro_noise))
        object.__setattr__(self, "gyro_noise_scale", _pair("gyro_noise_scale", self.gyro_noise_scale))

    @classmethod
    def from_dict(cls, d: dict) -> "PX4RateLoop":
        known = set(cls.__dataclass_fields__)
        bad = sorted(set(d) - known)
        if bad:
            raise ValueError(f"unknown inner_loop setting(s) {bad}; known: {sorted(known)}")
        return cls(**d)

    def to_dict(self) -> dict:
        """Plain data (lists for tuples), as an artefact's ``loop.px4_rate_loop`` holds it."""
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}

    def substeps(self, dt: float) -> int:
        """Rate-loop steps per control period ``dt`` s (ValueError unless a whole number >= 1)."""
        n = self.rate_hz * dt
        if not (n >= 1 - 1e-9 and abs(n - round(n)) < 1e-6):
            raise ValueError(f"inner_loop.rate_hz ({self.rate_hz} Hz) times the control period dt ({dt} s) must be "
                             f"a whole number >= 1 of rate-loop steps per control step, got {n:.6g}")
        return int(round(n))

    def rate_gain_bounds(self, vehicle: VehicleParams) -> tuple:
        """``(K_lo, K_hi)`` (3,) each, N·m/(rad/s): ``S ∘ [P_rate lo, hi]`` (what PX4 can hold)."""
        S = torque_scale(vehicle)
        return tuple(s * p for s, p in zip(S, self.p_rate_lo)), tuple(s * p for s, p in zip(S, self.p_rate_hi))


def lowpass2p_coefficients(sample_hz: float, cutoff_hz: float) -> Optional[tuple]:
    """PX4's ``math::LowPassFilter2p`` (Butterworth, bilinear transform) as ``(c, a1, a2, β0,
    β1, β2)`` with ``c = 1 + a1 + a2`` and ``β_i = b_i / c`` (so Σβ = 1: unit DC gain), or None
    where PX4 disables it (cutoff <= 0 or >= sample_hz / 2: output = input)."""
    if cutoff_hz <= 0 or cutoff_hz >= sample_hz / 2:
        return None
    fr = sample_hz / cutoff_hz
    ohm = math.tan(math.pi / fr)
    cc = 1.0 + 2.0 * math.cos(math.pi / 4.0) * ohm + ohm * ohm
    b0 = ohm * ohm / cc
    b1, b2 = 2.0 * b0, b0
    a1 = 2.0 * (ohm * ohm - 1.0) / cc
    a2 = (1.0 - 2.0 * math.cos(math.pi / 4.0) * ohm + ohm * ohm) / cc
    c = 1.0 + a1 + a2
    return c, a1, a2, b0 / c, b1 / c, b2 / c


def lowpass2p_step(coef, s1, s2, sample):
    """One filter sample: ``(out, s1⁺, s2⁺)`` with the delay elements scaled by ``c`` (rad/s;
    PX4's direct form II ``d0 = x − a1 d1 − a2 d2, out = b0 d0 + b1 d1 + b2 d2`` with
    ``s_i = c d_i``, so a filter at rest on ``x`` has ``s1 = s2 = out = x``)."""
    if coef is None:
        return sample, sample, sample
    c, a1, a2, q0, q1, q2 = coef
    s1n = c * sample - a1 * s1 - a2 * s2
    return q0 * s1n + q1 * s1 + q2 * s2, s1n, s1


def lowpass2p_step_vjp(coef, g_out, g_s1n, g_s2n):
    """Transposed Jacobian of :func:`lowpass2p_step`: ``(g_s1, g_s2, g_sample)``."""
    if coef is None:
        return torch.zeros_like(g_out), torch.zeros_like(g_out), g_out + g_s1n + g_s2n
    c, a1, a2, q0, q1, q2 = coef
    g1 = g_s1n + q0 * g_out            # total cotangent of s1⁺
    return -a1 * g1 + q1 * g_out + g_s2n, -a2 * g1 + q2 * g_out, c * g1


class PX4RatePlant:
    """Plant role with the companion's link: ``step(x, u, d, W_hat, k_W, n_g) -> x⁺``,
    ``(B,108), (B,4), (B,6), (B,3), (B,3), (B,3) -> (B,108)`` (module docstring).

    ``u`` the companion's wrench ``[f N, τ N·m body FRD]``; ``W_hat`` the estimate's body rate
    ``Ω̂_k`` (rad/s, body FRD) the rate setpoint is formed with; ``k_W`` the current gains'
    ``k_Ω`` (N·m/(rad/s)), from which PX4's ``K`` is set at a task's first step; ``n_g`` PX4's
    gyro noise (rad/s, body FRD) of the sample at the step's end. ``base``: the plant PX4 flies.
    """

    link_inputs = True

    def __init__(self, base: QuadrotorDynamics, cfg: PX4RateLoop = PX4RateLoop()):
        if not isinstance(base, QuadrotorDynamics):
            raise ValueError(f"PX4RatePlant wraps a dynamics.QuadrotorDynamics, got {type(base).__name__}")
        if not isinstance(cfg, PX4RateLoop):
            raise ValueError(f"PX4RatePlant needs a PX4RateLoop, got {type(cfg).__name__}")
        self.base, self.cfg = base, cfg
        self.vehicle, self.dt, self.motor_lag = base.vehicle, base.dt, base.motor_lag
        self.g, self.arm, self.k_yaw = base.g, base.arm, base.k_yaw
        self.n = cfg.substeps(base.dt)
        self.h = base.dt / self.n
        self.inner = base if self.n == 1 else QuadrotorDynamics(base.vehicle, self.h, base.motor_lag)
        self.k_lo, self.k_hi = cfg.rate_gain_bounds(base.vehicle)
        self.coef = lowpass2p_coefficients(cfg.rate_hz, cfg.gyro_cutoff_hz)
        self.t_nom = float(base.vehicle.max_rotor_thrust)
        self._cache = {}

    # the plant's helpers, for code that reads them off loop.dynamics
    def default_parameters(self, *a, **kw):
        return self.base.default_parameters(*a, **kw)

    def allocation(self, like):
        return self.base.allocation(like)

    def _bounds(self, like):
        key = (like.dtype, like.device)
        c = self._cache.get(key)
        if c is None or torch.compiler.is_compiling():
            with torch.inference_mode(False):
                c = (like.new_tensor(self.k_lo), like.new_tensor(self.k_hi))
            if not torch.compiler.is_compiling():
                self._cache[key] = c
        return c

    def _sub_lag(self, a):
        """Motor lag per substep ``a_h = 1 − (1 − a)^(1/n)`` (B,1) and ``da_h/da``; a = 1 (no lag) stays 1."""
        if self.n == 1:
            return a, torch.ones_like(a)
        lagged = a < 1
        om = torch.where(lagged, 1 - a, torch.ones_like(a))
        p = om ** (1.0 / self.n)
        return torch.where(lagged, 1 - p, torch.ones_like(a)), torch.where(lagged, p / (self.n * om),
                                                                           torch.zeros_like(a))

    def _forward(self, x, u, d, W_hat, k_W, n_g):
        """``x⁺`` and what :meth:`vjp` reuses."""
        lo, hi = self._bounds(x)
        latched = x[:, L.X_RATE_SET] > 0.5
        K = torch.where(latched, x[:, L.X_RATE_GAIN], k_W.clamp(lo, hi))
        tau = u[:, L.U_TAU]
        M = self.cfg.max_rate_sp
        pre = W_hat + tau / K
        W_sp = pre.clamp(-M, M)
        scale = x[:, L.X_TMAX] / self.t_nom if self.cfg.normalised_actuators else None
        a_h, da_h = self._sub_lag(x[:, L.X_LAG])
        nb = L.X_BUF.start                                  # body + actuated wrench: 22 entries
        if self.n == 1:
            rest = x[:, nb:]
        else:
            lag_i = L.X_LAG.start - nb
            r0 = x[:, nb:]
            rest = torch.cat((r0[:, :lag_i], a_h, r0[:, lag_i + 1:]), dim=-1)
        Wf, s1, s2 = x[:, L.X_GYRO_F], x[:, L.X_GYRO_S1], x[:, L.X_GYRO_S2]
        xi = x if self.n == 1 else torch.cat((x[:, :nb], rest), dim=-1)
        subs = []
        for i in range(self.n):
            e = W_sp - Wf
            tau_c = K * e
            ui = torch.cat((u[:, L.U_F], tau_c), dim=-1)
            if scale is not None:
                ui = ui * scale
            body = self.inner.step(xi, ui, d)[:, :nb]
            Wf_n, s1_n, s2_n = lowpass2p_step(self.coef, s1, s2, body[:, L.X_W] + n_g)
            subs.append((xi, ui, e, s1, s2))
            Wf, s1, s2 = Wf_n, s1_n, s2_n
            if i + 1 < self.n:
                xi = torch.cat((body, rest), dim=-1)
        buf = torch.cat((measured_part(x), x[:, L.X_BUF.start:L.X_BUF.stop - L.Y_DIM]), dim=-1)
        out = torch.cat((body, buf, x[:, L.X_PAR.start:L.X_PX4.start], K, torch.ones_like(K[:, :1]), Wf, s1, s2),
                        dim=-1)
        return out, (latched, K, pre, W_sp, scale, da_h, subs)

    def step(self, x, u, d, W_hat, k_W, n_g):
        return self._forward(x, u, d, W_hat, k_W, n_g)[0]

    def vjp(self, x, u, d, W_hat, k_W, n_g, g_out):
        """Transposed Jacobian of :meth:`step`: ``(gx, gu, gd, gW_hat, gk_W, gn_g)`` given
        ``g_out = dL/dx⁺``, in the layouts and units of the inputs (``L`` per unit). The rate
        gain ``K`` passes its gradient to ``k_Ω`` at the step that sets it (inside PX4's range;
        clamped, none), afterwards to the state's ``K``; a clamped rate setpoint passes none;
        ``rate_set`` has none (a switch). Analytic: the forward is recomputed, not taped."""
        lo, hi = self._bounds(x)
        _, (latched, K, pre, W_sp, scale, da_h, subs) = self._forward(x, u, d, W_hat, k_W, n_g)
        nb = L.X_BUF.start
        B = x.shape[0]
        g_body = g_out[:, :nb]
        g_Wf, g_s1, g_s2 = g_out[:, L.X_GYRO_F], g_out[:, L.X_GYRO_S1], g_out[:, L.X_GYRO_S2]
        g_K = g_out[:, L.X_RATE_GAIN]
        g_rest = x.new_zeros(B, x.shape[1] - nb)
        g_f = torch.zeros_like(u[:, L.U_F])
        g_Wsp = torch.zeros_like(W_sp)
        g_ng = torch.zeros_like(n_g)
        g_scale = None if scale is None else torch.zeros_like(scale)
        gd = torch.zeros_like(d)
        for xi, ui, e, s1, s2 in reversed(subs):
            g_s1, g_s2, g_sample = lowpass2p_step_vjp(self.coef, g_Wf, g_s1, g_s2)
            g_ng = g_ng + g_sample
            g_body = torch.cat((g_body[:, :L.X_W.start], g_body[:, L.X_W] + g_sample, g_body[:, L.X_W.stop:]), -1)
            gxi, gui, gdi = self.inner.vjp(xi, ui, d, torch.cat((g_body, x.new_zeros(B, x.shape[1] - nb)), -1))
            gd = gd + gdi
            g_body, g_rest = gxi[:, :nb], g_rest + gxi[:, nb:]
            if scale is not None:
                g_scale = g_scale + (gui * ui).sum(-1, keepdim=True) / scale
                gui = gui * scale
            g_f = g_f + gui[:, L.U_F]
            g_tc = gui[:, L.U_TAU]
            g_K = g_K + g_tc * e
            g_Wsp = g_Wsp + g_tc * K
            g_Wf = -g_tc * K
        # Ω_sp = clamp(Ω̂ + τ/K): the clamp passes the gradient where lo <= pre <= hi (as autograd)
        M = self.cfg.max_rate_sp
        g_pre = torch.where((pre >= -M) & (pre <= M), g_Wsp, torch.zeros_like(g_Wsp))
        tau = u[:, L.U_TAU]
        g_tau = g_pre / K
        g_K = g_K - g_pre * tau / (K * K)
        free = (~latched) & (k_W >= lo) & (k_W <= hi)
        g_kW = torch.where(free, g_K, torch.zeros_like(g_K))
        g_Kx = torch.where(latched, g_K, torch.zeros_like(g_K))
        # the state at the step's start: body (plus BUF⁺ slot 0 = its measured part), the delay
        # line's shift, the physical parameters (through every substep), PX4's block
        g_buf = g_out[:, L.X_BUF]
        gx_mp = measured_part_vjp(x[:, :L.X_BODY_DIM], g_buf[:, :L.Y_DIM])
        g_bodyx = g_body + torch.cat((gx_mp, x.new_zeros(B, nb - L.X_BODY_DIM)), -1)
        g_shift = torch.cat((g_buf[:, L.Y_DIM:], g_buf.new_zeros(B, L.Y_DIM)), dim=-1)
        g_sub = g_rest[:, L.X_PAR.start - nb:L.X_PX4.start - nb]   # through the substeps
        li, ti = L.X_LAG.start - L.X_PAR.start, L.X_TMAX.start - L.X_PAR.start
        if self.n > 1:  # the substeps read a_h(a)
            g_sub = torch.cat((g_sub[:, :li], g_sub[:, li:li + 1] * da_h, g_sub[:, li + 1:]), -1)
        g_phys = g_out[:, L.X_PAR.start:L.X_PX4.start] + g_sub
        if scale is not None:
            g_phys = torch.cat((g_phys[:, :ti], g_phys[:, ti:ti + 1] + g_scale / self.t_nom, g_phys[:, ti + 1:]), -1)
        g_px4 = torch.cat((g_Kx, torch.zeros_like(g_Kx[:, :1]), g_Wf, g_s1, g_s2), dim=-1)
        gx = torch.cat((g_bodyx, g_shift, g_phys, g_px4), dim=-1)
        gu = torch.cat((g_f, g_tau), dim=-1)
        return gx, gu, gd, g_pre, g_kW, g_ng


# -- tasks as PX4 delivers the estimate ------------------------------------------------------

def fractional_delay_weights(steps: torch.Tensor) -> torch.Tensor:
    """Delay weights (B, MAX_DELAY+1) for delays of ``steps`` (B,) control steps (real, in
    [0, MAX_DELAY]): the two neighbouring whole delays, weighted linearly."""
    s = steps.clamp(0, L.MAX_DELAY)
    k0 = s.floor().clamp(max=L.MAX_DELAY - 1).long()
    frac = (s - k0.to(s.dtype))[:, None]
    oh = torch.nn.functional.one_hot
    return (1 - frac) * oh(k0, L.MAX_DELAY + 1).to(s.dtype) + frac * oh(k0 + 1, L.MAX_DELAY + 1).to(s.dtype)


def px4_tasks(tasks, cfg: PX4RateLoop, seed: Optional[int] = None):
    """``tasks`` (a ``tasks.TaskBatch``) as flown on PX4: each task's estimate delay drawn from
    ``cfg.latency_ms`` (delay weights of its initial state) and PX4's gyro noise from
    ``cfg.gyro_noise × gyro_noise_scale`` in the noise sequence's rate channel (which only
    :class:`PX4RatePlant` reads), from a generator seeded by ``seed`` (default: the batch's)."""
    dt = tasks.dt
    hi_ms = L.MAX_DELAY * dt * 1e3
    if cfg.latency_ms[1] > hi_ms + 1e-9:
        raise ValueError(f"inner_loop.latency_ms must lie within [0, {hi_ms:g}] ms (layout.MAX_DELAY = "
                         f"{L.MAX_DELAY} steps of {dt} s), got {list(cfg.latency_ms)}")
    B, N = tasks.batch, tasks.n_steps
    g = torch.Generator().manual_seed(int(tasks.seed if seed is None else seed) * 104729 + 17)
    u = lambda r, *s: r[0] + (r[1] - r[0]) * torch.rand(B, *s, generator=g, dtype=torch.float64)  # noqa: E731
    steps = u(cfg.latency_ms) * 1e-3 / dt
    w = fractional_delay_weights(steps)
    std = torch.tensor(cfg.gyro_noise, dtype=torch.float64) * u(cfg.gyro_noise_scale)[:, None]
    n_g = torch.randn(B, N + 1, 3, generator=g, dtype=torch.float64) * std[:, None, :]
    x0, noise = tasks.x0.clone(), tasks.noise.clone()
    x0[:, L.X_DELAY_W] = w.to(x0)
    noise[:, :, L.N_W] = n_g.to(noise)
    return replace(tasks, x0=x0, noise=noise)


class PX4Tasks:
    """A task distribution (``tasks.TaskDistribution``) whose batches are flown on PX4
    (:func:`px4_tasks` applied to each); every other attribute is the distribution's."""

    def __init__(self, base, cfg: PX4RateLoop):
        self.base, self.cfg = base, cfg

    def sample(self, batch: int, seed: int, *args, **kw):
        return px4_tasks(self.base.sample(batch, seed, *args, **kw), self.cfg, seed)

    def __getattr__(self, name):
        return getattr(self.base, name)


def px4_gain_bounds(bounds, vehicle: VehicleParams, cfg: PX4RateLoop = PX4RateLoop()):
    """``bounds`` (a ``gains.GainBounds``) with ``k_Ω`` inside what PX4 can hold: ``S ∘ [P_rate
    lo, hi]`` (a lower bound of 0 raised to ``P_RATE_FLOOR · S``: K divides the setpoint). For
    the SIH quad-X: k_Ω,x ∈ [0.028, 1.41], k_Ω,y ∈ [0.028, 1.70], k_Ω,z ∈ [0.004, 0.24]."""
    from .gains import GainBounds
    S = torque_scale(vehicle)
    lo, hi = list(bounds.lo), list(bounds.hi)
    for i, j in enumerate(range(L.G_KW.start, L.G_KW.stop)):
        lo[j] = S[i] * max(cfg.p_rate_lo[i], P_RATE_FLOOR)
        hi[j] = S[i] * cfg.p_rate_hi[i]
    return GainBounds(tuple(lo), tuple(hi))

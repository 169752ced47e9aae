"""Higher-fidelity evaluation plant: quad-X rotors with motor lag, saturation, drag, delay.

This is *not* the training model (``dynamics.QuadrotorDynamics``): it adds what the
training model leaves out, so that evaluating on it measures a real sim-to-sim gap. It is
batched over B vehicles, runs under ``torch.no_grad`` and is never differentiated. The
defaults reproduce PX4's SIH quad-X (``vehicles.SIH_QUADX``; PX4 ``sih.cpp``).

Interface (also driven by the PX4 MAVLink peer; keep it stable)::

    plant = EvalPlant(vehicle, params: PlantParams, batch, dtype=torch.float64, device=None)
    plant.reset(x0)                      # x0 (B,18) in layout.py's layout; rotors at hover
    plant.step(cmd, dist, duration)      # cmd (B,4) wrench [f N, τ N·m body FRD],
                                         # dist (B,6) [d_f N world NED, d_τ N·m body FRD],
                                         # held for `duration` s (substeps inside)
    plant.state          -> (B,18)  true state p, v (world NED), R (body->world), Ω (body FRD)
    plant.measure(noise) -> (B,15)  y = [p, R, Ω] of the state `latency` s ago, noise (B,9)
    plant.rotor_thrust   -> (B,4)   N, actual per-rotor thrust (after lag and saturation)
    plant.time           -> float   s since reset
    plant.freeze(mask)   # (B,) bool: stop integrating those vehicles (crashed), keep them finite

Rotors (PX4 quad-X order and geometry, body FRD; ``a = vehicle.arm`` is the moment arm
about both the roll and the pitch axis, like SIH_L_ROLL / SIH_L_PITCH)::

    rotor 0 front-right (+a, +a) CCW    rotor 1 rear-left  (−a, −a) CCW
    rotor 2 front-left  (+a, −a) CW     rotor 3 rear-right (−a, +a) CW
    f   = T0 + T1 + T2 + T3
    τx  = a (−T0 + T1 + T2 − T3),   τy = a (T0 − T1 + T2 − T3),   τz = k (T0 + T1 − T2 − T3)

with ``k = max_rotor_torque / max_rotor_thrust`` (m; rotor drag torque ∝ thrust). Each
rotor follows its command with a first-order lag ``Ṫ = (T_cmd − T) / motor_tau`` (solved
exactly over a substep) and is limited to ``[0, max_rotor_thrust]``.

Mixer with saturation (``allocation.mix_quad_x``, the one copy the training model uses
too): the commanded wrench is inverted exactly when it fits. Otherwise priority is (1)
roll/pitch torque, (2) collective thrust, (3) yaw torque, as PX4's multicopter mixer does:
a roll/pitch demand wider than the rotor range is scaled down (direction kept); the
collective thrust is then moved by the least amount that keeps every rotor in range;
finally the yaw torque is clipped to the headroom left.

Rigid body, one substep of ``h ≤ physics_dt`` (semi-implicit Euler, drag and damping
implicit so any drag coefficient is stable, exact SO(3) update)::

    T̄   = mean rotor thrust over the substep (exact for the lag)  ->  f, τ
    v⁺  = (v + h (g e3 − f R e3 / m + d_f / m)) / (1 + h c_v / m)        c_v = drag, N/(m/s)
    p⁺  = p + h v⁺
    Ω⁺  = (Ω + h J⁻¹(τ + d_τ − Ω × JΩ)) / (1 + h c_Ω / J)             c_Ω = angular_damping
    R⁺  = R exp(h Ω⁺^)

``c_v`` acts on the velocity relative to the ground (SIH's ``−KDV v``): the wind is the
separate force ``d_f``. The number of substeps per ``step`` is ``ceil(duration/physics_dt)``.

Measurement latency: every substep's end state is kept with its time; ``measure`` reads the
newest state that is at least ``latency`` s old (sample-and-hold on the substep grid, so
``latency`` is rounded *up* to a whole substep; with the defaults, 5 ms = 5 substeps = one
5 ms control tick). Before ``latency`` s have passed it returns the reset state. The noise
model is ``measurement.measure_state``: ``y = [p + n_p, R exp(n_R^), Ω + n_Ω]``.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Optional

import torch

from .. import layout as L
# the mixer lives in allocation.py (one copy, shared with the training model); importable from here too
from ..allocation import allocation_matrix, mix_quad_x
from ..measurement import measure_state
from ..vehicles import SIH_QUADX, VehicleParams


@dataclass(frozen=True)
class PlantParams:
    """Settings of the evaluation plant that are not properties of the airframe.

    physics_dt       s      largest physics substep, in [1e-5, 0.05] (default 1 ms = 1 kHz; the
                            bounds keep a control tick's substeps, allocated at once, few)
    latency          s      age of the state a measurement reports, in [0, 1]
    motor_tau        s      override of ``vehicle.motor_tau`` (None: the vehicle's); 0 = no lag
    drag             N/(m/s)  override of ``vehicle.drag`` (None: the vehicle's)
    angular_damping  N·m/(rad/s)  override of ``vehicle.angular_damping`` (None: the vehicle's)
    saturate         bool   limit each rotor to [0, max_rotor_thrust] (False: ideal rotors,
                            any sign and size, so the commanded wrench is met exactly)
    """

    physics_dt: float = 0.001
    latency: float = 0.005
    motor_tau: Optional[float] = None
    drag: Optional[float] = None
    angular_damping: Optional[float] = None
    saturate: bool = True

    def __post_init__(self):
        _check("plant.physics_dt", self.physics_dt, strict=True)
        if not 1e-5 <= self.physics_dt <= 0.05:
            raise ValueError(f"plant.physics_dt must lie in [1e-05, 0.05] s, got {self.physics_dt!r}")
        _check("plant.latency", self.latency)
        if self.latency > 1.0:
            raise ValueError(f"plant.latency must lie in [0, 1] s, got {self.latency!r}")
        for name in ("motor_tau", "drag", "angular_damping"):
            if getattr(self, name) is not None:
                _check(f"plant.{name}", getattr(self, name))
        if not isinstance(self.saturate, bool):
            raise ValueError(f"plant.saturate must be a bool, got {self.saturate!r}")


def _check(name, v, strict=False):
    ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and (v > 0 if strict else v >= 0)
    if not ok:
        raise ValueError(f"{name} must be a finite number {'>' if strict else '>='} 0, got {v!r}")


def _rotate(R: torch.Tensor, phi: torch.Tensor) -> torch.Tensor:
    """``R exp(phi^)`` (B,3,3) by Rodrigues, exact and finite at ``phi = 0``, in few ops.

    ``exp(phi^) = I + A K + B K²`` with ``K = phi^``, ``A = sin θ/θ = sinc(θ/π)``,
    ``B = (1 − cos θ)/θ² = ½ sinc(θ/2π)²``; the rows of ``R K`` are ``r_i × phi``, so
    ``R exp(phi^) = R + A (R K) + B (R K) K`` needs two cross products and no matrix.
    """
    th = phi.norm(dim=-1)[:, None, None]
    A = torch.sinc(th * (1 / math.pi))
    B = 0.5 * torch.sinc(th * (0.5 / math.pi)) ** 2
    ph = phi[:, None, :].expand_as(R)
    RK = torch.cross(R, ph, dim=-1)
    return torch.addcmul(torch.addcmul(R, A, RK), B, torch.cross(RK, ph, dim=-1))


class EvalPlant:
    """B quad-X vehicles on the higher-fidelity model (see the module docstring)."""

    def __init__(self, vehicle: VehicleParams = SIH_QUADX, params: Optional[PlantParams] = None, batch: int = 1,
                 dtype=torch.float64, device=None):
        if isinstance(batch, bool) or not isinstance(batch, int) or batch < 1:
            raise ValueError(f"plant.batch must be an int >= 1, got {batch!r}")
        self.vehicle = vehicle
        self.params = params = PlantParams() if params is None else params
        self.B, self.dtype, self.device = batch, dtype, device
        self.motor_tau = vehicle.motor_tau if params.motor_tau is None else params.motor_tau
        self.drag = vehicle.drag if params.drag is None else params.drag
        self.ang_damp = vehicle.angular_damping if params.angular_damping is None else params.angular_damping
        self.k_yaw = vehicle.max_rotor_torque / vehicle.max_rotor_thrust
        self.t_max = vehicle.max_rotor_thrust if params.saturate else None
        kw = dict(dtype=dtype, device=device)
        self._A = allocation_matrix(vehicle.arm, self.k_yaw, **kw)
        self._J = torch.tensor(vehicle.inertia, **kw)
        self._ge3 = torch.tensor((0.0, 0.0, vehicle.gravity), **kw)
        self._x = None

    # -- state ---------------------------------------------------------------------------
    def reset(self, x0: torch.Tensor, rotor_thrust: Optional[torch.Tensor] = None):
        """Start from ``x0`` (B,18) at time 0, rotors at ``rotor_thrust`` (B,4) N or, if None,
        each at a quarter of the hover thrust ``m g / 4``; clears the latency buffer. A
        training-model state (B, L.X_DIM) is accepted too: its rigid-body part (the first
        ``L.X_BODY_DIM`` entries) is used; this plant keeps per-rotor thrusts instead of the
        lagged wrench, its own latency history instead of the delay line, and its own
        parameters instead of the PAR block."""
        if x0.dim() == 2 and x0.shape[1] == L.X_DIM:
            x0 = x0[:, :L.X_BODY_DIM]
        if tuple(x0.shape) != (self.B, L.X_BODY_DIM):
            raise ValueError(f"plant.reset: x0 must have shape ({self.B}, {L.X_BODY_DIM}), got {tuple(x0.shape)}")
        if not bool(torch.isfinite(x0).all()):
            raise ValueError("plant.reset: x0 contains NaN or inf")
        self._x = x0.to(dtype=self.dtype, device=self.device).clone()
        if rotor_thrust is None:
            self._T = torch.full((self.B, 4), self.vehicle.hover_thrust / 4, dtype=self.dtype, device=self.device)
        else:
            if tuple(rotor_thrust.shape) != (self.B, 4):
                raise ValueError(f"plant.reset: rotor_thrust must have shape ({self.B}, 4), got {tuple(rotor_thrust.shape)}")
            self._T = rotor_thrust.to(dtype=self.dtype, device=self.device).clone()
            if self.t_max is not None:
                self._T = self._T.clamp(0.0, self.t_max)
        self.t = 0.0
        self._frozen = torch.zeros(self.B, dtype=torch.bool, device=self.device)
        self.nonfinite = torch.zeros(self.B, dtype=torch.bool, device=self.device)
        self._hist = deque([(0.0, self._x)])

    @property
    def state(self) -> torch.Tensor:
        """True state (B,18), layout.py: p, v world NED (m, m/s), R body FRD -> world, Ω body (rad/s)."""
        self._need_reset()
        return self._x

    @property
    def rotor_thrust(self) -> torch.Tensor:
        """Actual thrust of each rotor (B,4), N, rotor order of the module docstring."""
        self._need_reset()
        return self._T

    @property
    def wrench(self) -> torch.Tensor:
        """Wrench the rotors produce now (B,4): [f N along −b3, τ N·m body FRD]."""
        return self.rotor_thrust @ self._A.T

    @property
    def time(self) -> float:
        """Simulated time since :meth:`reset`, s."""
        self._need_reset()
        return self.t

    def freeze(self, mask: torch.Tensor):
        """Stop integrating the vehicles where ``mask`` (B,) is True (e.g. crashed ones):
        their state and rotors are held, so they stay finite whatever they are commanded."""
        self._need_reset()
        self._frozen = self._frozen | mask.to(device=self._frozen.device, dtype=torch.bool)

    def _need_reset(self):
        if self._x is None:
            raise RuntimeError("EvalPlant: call reset(x0) first")

    # -- dynamics ------------------------------------------------------------------------
    def mix(self, cmd: torch.Tensor) -> torch.Tensor:
        """Rotor thrust commands (B,4) N for a wrench ``cmd`` (B,4), see :func:`mix_quad_x`."""
        return mix_quad_x(cmd, self.vehicle.arm, self.k_yaw, self.t_max)

    @torch.no_grad()
    def step(self, cmd: torch.Tensor, dist: torch.Tensor, duration: float):
        """Hold the wrench command ``cmd`` (B,4) and disturbance ``dist`` (B,6) for
        ``duration`` s, integrated in ``ceil(duration / physics_dt)`` equal substeps.

        A vehicle whose command is not finite is flagged in ``nonfinite`` and frozen."""
        self._need_reset()
        if tuple(cmd.shape) != (self.B, 4) or tuple(dist.shape) != (self.B, L.DIST_DIM):
            raise ValueError(f"plant.step: cmd must be ({self.B}, 4) and dist ({self.B}, {L.DIST_DIM}), "
                             f"got {tuple(cmd.shape)} and {tuple(dist.shape)}")
        if not (isinstance(duration, (int, float)) and math.isfinite(duration) and duration > 0):
            raise ValueError(f"plant.step: duration must be a finite number > 0 s, got {duration!r}")
        cmd = cmd.to(dtype=self.dtype, device=self.device)
        dist = dist.to(dtype=self.dtype, device=self.device)
        n = max(1, math.ceil(duration / self.params.physics_dt - 1e-9))
        h = duration / n
        T_cmd = self.mix(cmd)
        bad = ~torch.isfinite(T_cmd).all(-1)
        self.nonfinite |= bad & ~self._frozen
        self._frozen |= bad
        # a frozen vehicle is commanded to keep its rotors; its state is restored below
        T_cmd = torch.where(self._frozen[:, None], self._T, T_cmd)
        x0, T0 = self._x, self._T
        # The command is held over the step, so the lag has a closed form: after i substeps
        # T_i = T_c + (T_0 − T_c) aⁱ, and the mean over substep i (what the body feels) is
        # T_c + (T_0 − T_c) aⁱ (1 − a) τ / h. All n substep wrenches come from one product.
        if self.motor_tau > 0:
            a = math.exp(-h / self.motor_tau)
            w = (1 - a) * self.motor_tau / h
        else:
            a, w = 0.0, 0.0
        i = torch.arange(n + 1, dtype=self.dtype, device=self.device)
        decay = (a ** i)[:, None, None]                     # (n+1, 1, 1); 0**0 = 1
        T_end = T_cmd + (T0 - T_cmd) * decay[-1]
        wr = (T_cmd + (T0 - T_cmd) * (decay[:-1] * w)) @ self._A.T   # (n, B, 4)
        m, J = self.vehicle.mass, self._J
        # per-substep increments, formed for all substeps at once (the loop is op-bound)
        hf = (h / m) * wr[..., :1]                                   # h f / m, m/s
        hang = h * (wr[..., 1:] + dist[:, L.D_TAU]) / J              # h J⁻¹(τ + d_τ), rad/s
        hlin = h * (self._ge3 + dist[:, L.D_F] / m)                  # h (g e3 + d_f / m), m/s
        hJinv = h / J
        kv, kw = 1 / (1 + h * self.drag / m), 1 / (1 + h * self.ang_damp / J)
        p, v, R, W = x0[:, L.X_P], x0[:, L.X_V], L.mat(x0[:, L.X_R]), x0[:, L.X_W]
        for k in range(n):
            v = torch.addcmul(v + hlin, hf[k], R[:, :, 2], value=-1.0) * kv
            p = torch.add(p, v, alpha=h)
            W = torch.addcmul(W + hang[k], hJinv, torch.cross(W, J * W, dim=-1), value=-1.0) * kw
            R = _rotate(R, h * W)
            self.t += h
            if k < n - 1:
                self._hist.append((self.t, torch.cat((p, v, R.reshape(-1, 9), W), dim=-1)))
        x = torch.cat((p, v, R.reshape(-1, 9), W), dim=-1)
        # overflow in a wildly commanded vehicle: flag it and keep its last finite state
        blown = ~torch.isfinite(x).all(-1)
        self.nonfinite |= blown & ~self._frozen
        self._frozen |= blown
        hold = self._frozen[:, None]
        self._x = torch.where(hold, x0, x)
        self._T = torch.where(hold, T0, T_end)
        self._hist.append((self.t, self._x))
        self._trim_history()

    # -- measurement ---------------------------------------------------------------------
    def _trim_history(self):
        # keep the newest entry old enough for `latency` and everything after it
        cutoff = self.t - self.params.latency + 1e-9
        while len(self._hist) > 1 and self._hist[1][0] <= cutoff:
            self._hist.popleft()

    def delayed_state(self) -> torch.Tensor:
        """The true state (B,18) ``latency`` s ago (sample-and-hold on the substep grid)."""
        self._need_reset()
        cutoff = self.t - self.params.latency + 1e-9
        x = self._hist[0][1]
        for t, xs in self._hist:
            if t > cutoff:
                break
            x = xs
        return x

    def measure(self, noise: torch.Tensor) -> torch.Tensor:
        """Measurement ``y`` (B,15) = [p m, R, Ω rad/s] of the delayed state with sensor
        noise ``noise`` (B,9) = [n_p m, n_R rad (rotation vector), n_Ω rad/s]."""
        if tuple(noise.shape) != (self.B, L.NOISE_DIM):
            raise ValueError(f"plant.measure: noise must have shape ({self.B}, {L.NOISE_DIM}), got {tuple(noise.shape)}")
        return measure_state(self.delayed_state(), noise.to(dtype=self.dtype, device=self.device))

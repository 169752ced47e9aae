"""The tuned ESO + geometric controller as it runs on a vehicle or companion computer.

:class:`OnlineController` consumes one measurement per control tick and returns the
thrust/torque command, holding the observer state between calls; the gains come from an
artefact (a fixed schedule indexed by time, or the policy re-evaluated every
``period_steps`` ticks on live features, as in training). It is batched (B vehicles)
and non-differentiable, and calls the same observer and controller modules as the
training loop, so what is evaluated is what was trained.

Tick ``k`` with measurement ``y_k``: ``x̂_k = o(x̂_{k−1}, u_{k−1}, y_k; ψ)`` (skipped at the
first tick, where ``x̂_0`` comes from ``y_0``), then ``u_k = h(x̂_k, r_k; θ)``. The observer
and controller are built from the artefact's ``loop`` settings (controller limits, drag
feed-forward, the observer's motor-lag model, the policy's rate limit:
``closed_loop.flight_modules``), so they are the modules the artefact was trained with.

Divergence: a vehicle whose estimate ``x̂`` or command ``u`` stops being finite (an observer
that blew up, a plant far outside the model) is *diverged* (``diverged``, (B,) bool, sticky):
from that tick on its command is NaN, which every backend reports as a ``crash`` (the sim's
non-finite-command check, the PX4 bridge's ``Diverged``), and the other vehicles fly on. No
engine raises on it (a huge finite rate overflows ``(h Ω)²`` to inf, whose sin is NaN).

``engine``: ``"torch"`` steps those modules; ``"cpp"`` runs the same maps as C++ generated
from them (:mod:`.step_codegen`: the traced torch step written as scalar C++, built with g++
once and cached, called through ctypes; equal to round-off, several times cheaper per tick at
B = 1, where torch's per-op dispatch is nearly the whole cost; B > 1 loops over the vehicles
in C); ``"auto"`` (default) takes cpp where it applies (float64 on the CPU, the built-in
observer and controller, a C++ compiler on PATH). Either way ``xh``, ``u`` and ``gains`` are
torch tensors and the policy is the torch module. The cpp engine also keeps the desired
attitude of the last step (``desired``, (B,3,3) numpy, ``GeometricController.desired``), so an
attitude setpoint needs no second evaluation. In the C++ step a diverging estimate overflows
to inf and its sin/cos/sqrt give NaN (no exception, no trap, where Python's ``math.sin(inf)``
raised "math domain error"): the step reports the vehicle, its command is NaN, and a diverged
vehicle is not computed again (its estimate stays as it was when it diverged).
"""
from __future__ import annotations

from typing import Optional

import torch

from . import layout as L
from .artefact import Artefact
from .closed_loop import flight_modules
from .gain_sources import PolicyGains, rate_limit_steps, schedule_index
from .reference import initial_estimate
from .step_codegen import CONTROL, OBSERVE, FlownStep, builtin, compiler_available

ENGINES = ("auto", "torch", "cpp")


class OnlineController:
    """Companion-side loop for B vehicles; ``n_steps`` sets the span of a gain schedule."""

    def __init__(self, artefact: Artefact, batch: int = 1, n_steps: Optional[int] = None,
                 dtype=torch.float64, device=None, engine: str = "auto"):
        if engine not in ENGINES:
            raise ValueError(f"engine must be one of {ENGINES}, got {engine!r}")
        self.art, self.B = artefact, batch
        self.dtype, self.device = dtype, device
        self.observer, self.controller, rate_limit = flight_modules(artefact.vehicle, artefact.dt, artefact.eso,
                                                                    getattr(artefact, "loop", {}))
        cpp_ok = dtype == torch.float64 and torch.device(device or "cpu").type == "cpu"
        if engine == "cpp" and not cpp_ok:
            raise ValueError("engine='cpp' needs dtype float64 on the CPU")
        if engine == "auto":
            engine = "cpp" if cpp_ok and builtin(self.observer, self.controller) and compiler_available() else "torch"
        self.engine = engine
        self.cpp = None
        if engine == "cpp":  # a module the generator cannot express raises here, never flies on torch silently
            self.cpp = FlownStep.of(self.observer, self.controller, torch.float64)
        if artefact.policy is not None:
            self.policy = artefact.policy.to(dtype=dtype, device=device)
            self.source = PolicyGains(self.policy, artefact.features, artefact.period_steps,
                                      max_step=rate_limit_steps(self.policy.span.to(dtype), rate_limit))
        else:
            self.policy = None
            self.schedule = artefact.gains.to(dtype=dtype, device=device)
            J = self.schedule.shape[0]
            if J > 1 and n_steps is None:
                raise ValueError("n_steps is needed to apply a time-varying gain schedule")
            self.jidx = schedule_index(n_steps, J).tolist() if J > 1 else None
        self.reset()

    def reset(self, xh0: Optional[torch.Tensor] = None):
        self.k, self.xh, self.u, self.gains = 0, xh0, None, None
        self.diverged = torch.zeros(self.B, dtype=torch.bool)  # (B,) CPU: estimate or command went non-finite
        self._skip_observe = False
        self.desired = None  # cpp engine: R_d of the last step (GeometricController.desired), (B,3,3) numpy

    def resync(self, y: torch.Tensor, v: torch.Tensor):
        """Put the observer's kinematic states on the measurement ``y`` (B,15) and velocity
        ``v`` (B,3) m/s world NED, keeping its disturbance and wrench estimates; the next
        :meth:`step` then takes ``y`` as it is (no observer update, as at the first tick).

        For a measurement after a telemetry stall: the observer coasted on its model, and the
        gap between that prediction and the fresh sample is the coast's error, which the
        update would otherwise read as a disturbance (d̂ of several N) and act on."""
        if self.xh is None:
            raise ValueError("resync needs a running observer (call step first)")
        xh = self.xh.clone()
        xh[:, L.XH_P], xh[:, L.XH_R], xh[:, L.XH_W] = y[:, L.Y_P], y[:, L.Y_R], y[:, L.Y_W]
        xh[:, L.XH_V] = v
        self.xh, self._skip_observe = xh, True

    def initial_estimate(self, y: torch.Tensor, v0: Optional[torch.Tensor] = None,
                         a0: Optional[torch.Tensor] = None) -> torch.Tensor:
        """x̂_0 from the first measurement: measured pose and rate, velocity ``v0`` (or 0), no
        disturbance, and the wrench that holds acceleration ``a0`` (B,3) m/s² world (or hover)."""
        z = y.new_zeros(y.shape[0], 3)
        veh = self.art.vehicle
        return initial_estimate(y[:, L.Y_P], z if v0 is None else v0, y[:, L.Y_R], y[:, L.Y_W],
                                z if a0 is None else a0, veh.mass, veh.gravity)

    @torch.no_grad()
    def step(self, y: Optional[torch.Tensor], r: torch.Tensor, task_k: Optional[torch.Tensor] = None) -> torch.Tensor:
        """One tick: measurement ``y`` (B,15), reference sample ``r`` (B,25), task features
        ``task_k`` (B,15) -> command ``u = (f N, τ N·m)`` (B,4).

        ``y = None``: no usable measurement this tick (telemetry late or lost): the ESO
        *coasts* on its nominal model (``observer.predicted_measurement``) instead of being
        corrected towards a stale sample, which it would read as a disturbance."""
        if self.cpp is not None:
            return self._step_cpp(y, r, task_k)
        if y is None:
            if self.xh is None:
                raise ValueError("the first tick needs a measurement (y=None only after the observer started)")
            y = self.observer.predicted_measurement(self.xh)
        if self.xh is None:
            self.xh = self.initial_estimate(y, r[:, L.R_V], r[:, L.R_A])
        elif self.u is not None and not self._skip_observe:
            self.xh = self.observer.step(self.xh, self.u, y, self.gains[:, L.G_PSI])
        self._skip_observe = False
        self.gains = self._gains(y, r, task_k)
        u = self.controller.step(self.xh, r, self.gains[:, L.G_THETA])
        self.u = self._guard(torch.isfinite(self.xh).all(-1) & torch.isfinite(u).all(-1), u)
        self.k += 1
        return self.u

    def _guard(self, finite, u):
        """Mark the vehicles whose row of ``finite`` (B,) is False as diverged; NaN their command."""
        self.diverged |= ~torch.as_tensor(finite).cpu()
        if bool(self.diverged.any()):
            u = u.masked_fill(self.diverged.to(u.device)[:, None], float("nan"))
        return u

    def _step_cpp(self, y, r, task_k):
        """:meth:`step` with the generated C++ step (``step_codegen.FlownStep``) in place of the
        torch modules: the same order, one C call per tick (two at a policy update, whose
        features read the updated estimate between the observer and the controller). Fresh
        output arrays each tick (a caller may hold the last ``xh`` / ``u``), viewed as tensors."""
        B, cpp = self.B, self.cpp
        if y is None and self.xh is None:
            raise ValueError("the first tick needs a measurement (y=None only after the observer started)")
        flags = 0
        if self.xh is None:
            self.xh = self.initial_estimate(y, r[:, L.R_V], r[:, L.R_A])
        elif self.u is not None and not self._skip_observe:
            flags = OBSERVE
        self._skip_observe = False
        xh_t, p_xh, _ = cpp.rows(self.xh, L.XH_DIM, B, contiguous=True)
        _, p_u, _ = cpp.rows(self.u, L.U_DIM, B, contiguous=True)
        y, p_y, s_y = cpp.rows(y, L.Y_DIM, B)
        _, p_gp, s_gp = cpp.rows(self.gains, L.GAIN_DIM, B)
        r, p_r, s_r = cpp.rows(r, L.REF_DIM, B)
        f64 = torch.float64
        xh, u = torch.empty(B, L.XH_DIM, dtype=f64), torch.empty(B, L.U_DIM, dtype=f64)
        Rd = torch.empty(B, 3, 3, dtype=f64)
        y_out = torch.empty(B, L.Y_DIM, dtype=f64) if y is None else None
        p_yo = None if y_out is None else y_out.data_ptr()
        p_x, p_uo, p_Rd, p_div = xh.data_ptr(), u.data_ptr(), Rd.data_ptr(), self.diverged.data_ptr()
        if self.policy is not None and (self.k % self.art.period_steps == 0 or self.gains is None):
            # the policy's features read this tick's estimate: observer, policy, then controller
            cpp.call(B, p_xh, p_u, p_y, s_y, p_gp, s_gp, None, 0, None, 0, flags, p_x, None, None, p_yo, p_div)
            self.xh = xh
            gains, p_g, s_g = cpp.rows(self._gains(y_out if y is None else y, r, task_k), L.GAIN_DIM, B)
            cpp.call(B, p_x, None, None, 0, None, 0, p_r, s_r, p_g, s_g, CONTROL, p_x, p_uo, p_Rd, None, p_div)
        else:  # the gains do not depend on this tick's estimate (a schedule, or held)
            gains, p_g, s_g = cpp.rows(self._gains(y, r, task_k), L.GAIN_DIM, B)
            cpp.call(B, p_xh, p_u, p_y, s_y, p_gp, s_gp, p_r, s_r, p_g, s_g, flags | CONTROL, p_x, p_uo, p_Rd,
                     p_yo, p_div)
            self.xh = xh
        del xh_t  # (kept alive through the calls: it may be a converted copy of self.xh)
        self.gains, self.u, self.desired = gains, u, Rd.numpy()
        self.k += 1
        return self.u

    @torch.no_grad()
    def gains_only(self, y: torch.Tensor, xh: torch.Tensor, r: torch.Tensor,
                   task_k: Optional[torch.Tensor] = None) -> torch.Tensor:
        """The gains of this tick (B,18) for an estimate ``xh`` (B,28) and measurement ``y``
        (B,15) that a loop elsewhere computed (the PX4 module of onboard mode): a schedule's
        entry, or the policy re-evaluated every ``period_steps`` ticks on these features and
        rate-limited from the last gains, exactly as :meth:`step` chooses them; then the
        next tick. Nothing of the observer or controller runs here."""
        self.xh = xh
        self.gains = self._gains(y, r, task_k)
        self.k += 1
        return self.gains

    def _gains(self, y, r, task_k):
        k = self.k
        if self.policy is not None:
            if k % self.art.period_steps == 0 or self.gains is None:
                f = self.art.features(k * self.art.dt, y, self.xh, r, task_k).to(self.dtype)
                return self.source.next_gains(self.gains, f)
            return self.gains
        j = 0 if self.jidx is None else self.jidx[min(k, len(self.jidx) - 1)]
        return self.schedule[j].expand(self.B, -1)

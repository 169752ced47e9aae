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
engine raises on it: the one-vehicle float path, where a huge finite rate overflows
``(h Ω)²`` to inf and ``math.sin(inf)`` is a "math domain error", stops computing that
vehicle instead.

``engine``: ``"torch"`` steps those modules; ``"numpy"`` evaluates the same maps in float64
numpy (``online_fast.FastLoop``: equal to round-off, ~10x cheaper per tick at B = 1, where
torch's per-op dispatch is nearly the whole cost); ``"auto"`` (default) takes numpy where it
applies (float64 on the CPU, the built-in observer and controller). Either way ``xh``, ``u``
and ``gains`` are torch tensors (with numpy, CPU views of the arrays the step computed) and
the policy is the torch module.
"""
from __future__ import annotations

import math
from typing import Optional

import numpy as np
import torch

from . import layout as L
from .artefact import Artefact
from .closed_loop import flight_modules
from .gain_sources import PolicyGains, rate_limit_steps, schedule_index
from .online_fast import FastLoop, as_array, supported
from .reference import initial_estimate

ENGINES = ("auto", "torch", "numpy")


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
        fast_ok = dtype == torch.float64 and torch.device(device or "cpu").type == "cpu" and \
            supported(self.observer, self.controller)
        if engine == "numpy" and not fast_ok:
            raise ValueError("engine='numpy' needs dtype float64 on the CPU and the built-in observer/controller")
        self.engine = "numpy" if (engine == "numpy" or (engine == "auto" and fast_ok)) else "torch"
        self.fast = FastLoop(self.observer, self.controller) if self.engine == "numpy" else None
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
        self._diverged1 = False  # diverged[0] as a Python bool, for the one-vehicle float path
        self._skip_observe = False
        self.desired = None  # numpy engine: R_d of the last step (GeometricController.desired;
        #                      (B,3,3) array, or a row-major 9-list for one vehicle)
        self._lists = {}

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
        self._lists.pop("xh", None)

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
        if self.fast is not None:
            return self._step_fast(y, r, task_k)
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

    def _step_fast(self, y, r, task_k):
        """:meth:`step` with ``online_fast.FastLoop`` in place of the torch modules (plain
        floats for one vehicle, numpy arrays for B > 1)."""
        if self.B == 1 and (y is None or y.shape[0] == 1):
            return self._step_one(y, r, task_k)
        fast = self.fast
        if y is None:
            if self.xh is None:
                raise ValueError("the first tick needs a measurement (y=None only after the observer started)")
            y_np = fast.predicted_measurement(as_array(self.xh))
            y = torch.from_numpy(y_np)
        else:
            y_np = as_array(y)
        with np.errstate(all="ignore"):  # a diverged vehicle's inf/NaN is caught below, not warned about
            if self.xh is None:
                self.xh = self.initial_estimate(y, r[:, L.R_V], r[:, L.R_A])
            elif self.u is not None and not self._skip_observe:
                self.xh = torch.from_numpy(fast.observe(as_array(self.xh), as_array(self.u), y_np,
                                                        as_array(self.gains[:, L.G_PSI])))
            self._skip_observe = False
            self.gains = self._gains(y, r, task_k)
            u, self.desired = fast.control(as_array(self.xh), as_array(r), as_array(self.gains[:, L.G_THETA]))
            finite = np.isfinite(as_array(self.xh)).all(-1) & np.isfinite(u).all(-1)
        self.u = self._guard(torch.from_numpy(finite), torch.from_numpy(u))
        self.k += 1
        return self.u

    def _as_list(self, name, t):
        """``t[0]`` as a list of floats, cached while ``t`` is the tensor this step made."""
        c = self._lists.get(name)
        if c is not None and c[0] is t:
            return c[1]
        v = t[0].tolist()
        self._lists[name] = (t, v)
        return v

    def _step_one(self, y, r, task_k):
        if self._diverged1:  # nothing of a diverged estimate is worth computing
            self.k += 1
            return self.u
        try:
            return self._step_one_float(y, r, task_k)
        except (ArithmeticError, ValueError) as e:
            # overflow (float ** raises) or math.sin/cos/sqrt of an inf that a diverging
            # estimate reached; any other ValueError is a bug and keeps its traceback
            if isinstance(e, ValueError) and str(e) != "math domain error":
                raise
            return self._diverge_one()

    def _diverge_one(self):
        self.diverged[0] = self._diverged1 = True
        self.u = torch.full((1, 4), float("nan"), dtype=torch.float64)
        self._lists["u"] = (self.u, [float("nan")] * 4)
        self.k += 1
        return self.u

    def _step_one_float(self, y, r, task_k):
        fast = self.fast
        if y is None:
            if self.xh is None:
                raise ValueError("the first tick needs a measurement (y=None only after the observer started)")
            y1 = fast.predicted_measurement1(self._as_list("xh", self.xh))
            y = torch.tensor([y1], dtype=torch.float64)
        else:
            y1 = y[0].tolist()
        if self.xh is None:
            self.xh = self.initial_estimate(y, r[:, L.R_V], r[:, L.R_A])
        elif self.u is not None and not self._skip_observe:
            xh1 = fast.observe1(self._as_list("xh", self.xh), self._as_list("u", self.u), y1,
                                self._as_list("gains", self.gains)[12:18])
            self.xh = torch.tensor([xh1], dtype=torch.float64)
            self._lists["xh"] = (self.xh, xh1)
        self._skip_observe = False
        self.gains = self._gains(y, r, task_k)
        xh1 = self._as_list("xh", self.xh)
        u1, Rd = fast.control1(xh1, r[0].tolist(), self._as_list("gains", self.gains)[:12])
        if not math.isfinite(sum(xh1) + sum(u1)):  # inf − inf and NaN are NaN; a sum past 1e308 is inf
            return self._diverge_one()
        self.u = torch.tensor([u1], dtype=torch.float64)
        self._lists["u"] = (self.u, u1)
        self.desired = Rd
        self.k += 1
        return self.u

    def _gains(self, y, r, task_k):
        k = self.k
        if self.policy is not None:
            if k % self.art.period_steps == 0 or self.gains is None:
                f = self.art.features(k * self.art.dt, y, self.xh, r, task_k).to(self.dtype)
                return self.source.next_gains(self.gains, f)
            return self.gains
        j = 0 if self.jidx is None else self.jidx[min(k, len(self.jidx) - 1)]
        return self.schedule[j].expand(self.B, -1)

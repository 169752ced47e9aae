"""The embedded evaluation backend ``sim``: the artefact's ESO + controller on :class:`EvalPlant`.

``SimBackend.fly(artefact, tasks)`` flies all B tasks at once. Control tick ``k``
(period ``dt = tasks.dt = artefact.dt``)::

    x_k  = plant.state                      logged (ground truth), checked for a crash
    y_k  = plant.measure(noise_k)           latency and sensor noise of the plant
    u_k  = OnlineController.step(y_k, r_k)  ESO update, gains (schedule or policy), SE(3) control
    plant.step(u_k, d_k, dt)                mixer, motor lag, saturation, drag, 1 kHz physics

The task's disturbance ``d_k`` (wind force world NED, torque body FRD) is held over the
tick. The rotors start at the thrust the reference asks for at ``t = 0``,
``m |g e3 − a_d(0)| / 4`` each, as the vehicle starts on the reference with its velocity.

Crashes (``closed_loop.CrashCriteria``: non-finite state, tilt beyond ``max_tilt_deg``,
position error beyond ``max_pos_error`` m), or a non-finite command (among them every
command of a controller whose estimate diverged: ``OnlineController.diverged``, in either
engine), stop that vehicle: it is frozen in the plant (held, finite) and commanded hover thrust
from then on; the other vehicles of the batch fly on unaffected. ``crash_step`` is the first
flagged tick.

The log's ``pos``/``att`` are the plant's ground truth at the ticks, ``pos_est`` the ESO's
``p̂_k`` (the vehicle's own estimate), ``gains`` the gains in use; ``info`` adds velocity,
body rate, commands ``u`` and actual rotor thrusts (all (B, N, ·)) and the plant settings.
"""
from __future__ import annotations

import logging
import math
from dataclasses import asdict
from typing import Union

import torch

from .. import layout as L
from ..artefact import Artefact
from ..closed_loop import CrashCriteria
from ..online import OnlineController
from ..reference import flatness_thrust
from ..tasks import TaskBatch
from ..vehicles import SIH_QUADX, VehicleParams, get_vehicle
from .backend import FlightLog
from .plant import EvalPlant, PlantParams

log = logging.getLogger(__name__)

_DTYPES = {"float64": torch.float64, "float32": torch.float32}


def tick_crash_flags(crash: CrashCriteria, x: torch.Tensor, r: torch.Tensor) -> torch.Tensor:
    """``crash.flags`` for one tick: state ``x`` (B,18) against reference sample ``r`` (B,25) -> (B,) bool."""
    # flags() takes N+1 states against N reference samples; one state seen twice against
    # one sample is exactly the single-tick test
    return crash.flags(x[:, None].expand(-1, 2, -1), r[:, None]).any(-1)


class SimBackend:
    """Backend ``sim`` (see the module docstring); implements ``evaluation.backend.Backend``.

    plant_params  PlantParams (or a mapping of its fields)
    vehicle       the airframe the plant simulates (VehicleParams, a preset name or a mapping;
                  default SIH quad-X). The controller uses the artefact's own vehicle model,
                  so flying an artefact on another airframe is a model-mismatch test.
    crash         CrashCriteria (or a mapping of its fields)
    dtype, device of the simulation ("float64"/"float32" accepted)
    """

    name = "sim"

    def __init__(self, plant_params: Union[PlantParams, dict, None] = None,
                 vehicle: Union[VehicleParams, str, dict] = SIH_QUADX,
                 crash: Union[CrashCriteria, dict, None] = None, dtype=torch.float64, device=None):
        self.plant_params = _as(PlantParams, plant_params, "backend.plant_params")
        self.vehicle = get_vehicle(vehicle)
        self.crash = _as(CrashCriteria, crash, "backend.crash")
        if isinstance(dtype, str):
            if dtype not in _DTYPES:
                raise ValueError(f"backend.dtype must be one of {sorted(_DTYPES)}, got {dtype!r}")
            dtype = _DTYPES[dtype]
        self.dtype, self.device = dtype, device

    @torch.no_grad()
    def fly(self, artefact: Artefact, tasks: TaskBatch) -> FlightLog:
        if not math.isclose(tasks.dt, artefact.dt, rel_tol=0, abs_tol=1e-12):
            raise ValueError(f"tasks.dt ({tasks.dt} s) must equal the artefact's control period "
                             f"artefact.dt ({artefact.dt} s)")
        if artefact.vehicle != self.vehicle:
            log.debug("sim: artefact trained for %s, plant is %s (model mismatch by design)",
                      artefact.vehicle.name, self.vehicle.name)
        tasks = tasks.to(dtype=self.dtype, device=self.device)
        B, N, dt = tasks.batch, tasks.n_steps, tasks.dt
        plant = EvalPlant(self.vehicle, self.plant_params, B, self.dtype, self.device)
        ref = tasks.ref
        T0 = flatness_thrust(ref[:, 0, L.R_A], self.vehicle.mass, self.vehicle.gravity) / 4
        plant.reset(tasks.x0, T0.expand(B, 4))
        ctrl = OnlineController(artefact, B, n_steps=N, dtype=self.dtype, device=self.device)
        hover = ref.new_tensor((self.vehicle.hover_thrust, 0.0, 0.0, 0.0)).expand(B, 4)

        crashed = torch.zeros(B, dtype=torch.bool, device=ref.device)
        crash_step = torch.full((B,), N, dtype=torch.long, device=ref.device)
        xs, xh_p, gains, us, rotors = [], [], [], [], []
        for k in range(N):
            x = plant.state
            new = (tick_crash_flags(self.crash, x, ref[:, k]) | plant.nonfinite) & ~crashed
            crash_step = torch.where(new, k, crash_step)
            crashed = crashed | new
            plant.freeze(crashed)
            y = plant.measure(tasks.noise[:, k])
            u = ctrl.step(y, ref[:, k], tasks.task_features[:, k])
            bad_u = ~torch.isfinite(u).all(-1) & ~crashed
            crash_step = torch.where(bad_u, k, crash_step)
            crashed = crashed | bad_u
            u = torch.where(crashed[:, None], hover, u)
            xs.append(x), xh_p.append(ctrl.xh[:, L.XH_P]), gains.append(ctrl.gains), us.append(u)
            rotors.append(plant.rotor_thrust)
            plant.freeze(crashed)
            plant.step(u, tasks.dist[:, k], dt)
        # the state after the last tick counts too (its crash is dated to the last tick)
        new = (tick_crash_flags(self.crash, plant.state, ref[:, -1]) | plant.nonfinite) & ~crashed
        crash_step = torch.where(new, N - 1, crash_step)
        crashed = crashed | new

        X = torch.stack(xs, 1)
        n_crash = int(crashed.sum())
        if n_crash:
            log.info("sim: %d of %d flights crashed (%s)", n_crash, B, artefact.mode)
        return FlightLog(
            t=torch.arange(N, dtype=self.dtype, device=ref.device) * dt, pos=X[..., L.X_P], pos_ref=ref[..., L.R_P],
            att=X[..., L.X_R], crashed=crashed, crash_step=crash_step, pos_est=torch.stack(xh_p, 1),
            gains=torch.stack(gains, 1),
            info={"backend": self.name, "plant": asdict(self.plant_params), "vehicle": self.vehicle.to_dict(),
                  "crash": asdict(self.crash), "vel": X[..., L.X_V], "rate": X[..., L.X_W],
                  "u": torch.stack(us, 1), "rotor_thrust": torch.stack(rotors, 1),
                  "nonfinite": plant.nonfinite.clone()})


def _as(cls, value, field: str):
    if value is None:
        return cls()
    if isinstance(value, cls):
        return value
    try:
        return cls(**dict(value))
    except TypeError as e:
        raise ValueError(f"{field}: {e}") from None

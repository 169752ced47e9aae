"""The peer's physics: one vehicle on ``metatune_torch.evaluation.plant.EvalPlant`` plus ground.

A thin numpy facade (one vehicle, float64) over the evaluation plant's batched interface
(``reset / step(cmd wrench, dist, duration) / state / measure(noise)``), so the peer flies the
same higher-fidelity model as the ``sim`` backend (motor lag, rotor saturation and PX4's
mixer priorities, drag, measurement latency). The plant has no ground; this adds a flat one
at ``z = 0`` (NED, z down):

* resting contact: while the vehicle is on the ground and the commanded thrust does not
  lift it, nothing is integrated (it stays put, level, at rest; this also keeps an idle
  peer cheap);
* touchdown: a state below ground is put back on it, at rest and level with its heading; a
  touchdown faster than ``crash_speed`` m/s or more tilted than ``crash_tilt_deg`` counts
  as a crash (reported, the peer then disarms).
"""
from __future__ import annotations

import math

import numpy as np
import torch

from metatune_torch.evaluation.plant import EvalPlant, PlantParams

from ..convert import R_from_yaw, yaw_from_R


class GroundedPlant:
    def __init__(self, vehicle, params: PlantParams = None, *, crash_speed: float = 3.0, crash_tilt_deg: float = 60.0):
        self.vehicle = vehicle
        self.params = params or PlantParams(physics_dt=0.004, latency=0.008)
        self.plant = EvalPlant(vehicle, self.params, batch=1, dtype=torch.float64)
        self.crash_speed, self.cos_crash_tilt = crash_speed, math.cos(math.radians(crash_tilt_deg))
        self.on_ground, self.crashed, self.touchdowns = True, False, 0
        self._x = None

    def reset(self, x0: np.ndarray):
        x = np.asarray(x0, dtype=np.float64).copy()
        self.plant.reset(torch.as_tensor(x)[None], torch.zeros(1, 4, dtype=torch.float64))
        self._x = x
        self.on_ground = x[2] >= -1e-6
        self.crashed = False

    @property
    def state(self) -> np.ndarray:
        """True state (18,) in ``layout.py``'s layout (a copy)."""
        return self._x.copy()

    def step(self, wrench: np.ndarray, dist: np.ndarray, duration: float):
        """Hold ``wrench`` = [f N, τ N·m body FRD] and ``dist`` (6,) for ``duration`` s."""
        weight = self.vehicle.mass * self.vehicle.gravity
        if self.on_ground and wrench[0] <= weight + dist[2]:  # d_f,z > 0 pushes down (NED)
            return
        self.plant.step(torch.as_tensor(wrench, dtype=torch.float64)[None],
                        torch.as_tensor(dist, dtype=torch.float64)[None], duration)
        x = self.plant.state[0].numpy().astype(np.float64)
        if x[2] >= 0.0:
            speed = float(np.linalg.norm(x[3:6]))
            if not self.on_ground:
                self.touchdowns += 1
                if speed > self.crash_speed or x[14] < self.cos_crash_tilt:
                    self.crashed = True
            x = self._rest(x)
            self.plant.reset(torch.as_tensor(x)[None], self.plant.rotor_thrust.clone())
            self.on_ground = True
        else:
            self.on_ground = False
        self._x = x

    def _rest(self, x: np.ndarray) -> np.ndarray:
        x = x.copy()
        x[2], x[3:6], x[15:18] = 0.0, 0.0, 0.0
        x[6:15] = R_from_yaw(yaw_from_R(x[6:15])).reshape(9)
        return x

    def measure(self, noise: np.ndarray) -> np.ndarray:
        """``y`` (15,) = [p, R, Ω] of the latency-delayed state with sensor noise (9,)."""
        return self.plant.measure(torch.as_tensor(noise, dtype=torch.float64)[None])[0].numpy().astype(np.float64)

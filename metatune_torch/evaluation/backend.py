"""The small interface every evaluation backend implements.

A backend flies a batch of tasks with the gains/policy of an artefact and returns what
it logged. ``evaluate.py`` only talks to backends through this interface, so the
embedded simulator (``sim``) and PX4 over MAVLink (``px4``) are interchangeable::

    class Backend(Protocol):
        name: str
        def fly(self, artefact: Artefact, tasks: TaskBatch) -> FlightLog: ...

The backend runs the artefact's ESO + geometric controller (``online.OnlineController``)
against its own plant at the artefact's control period, tracking ``tasks.ref``.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Protocol

import torch

from ..artefact import Artefact
from ..tasks import TaskBatch


@dataclass
class FlightLog:
    """What one batch of flights recorded, at the control ticks ``t_k = k dt``.

    t         (N,)       s
    pos       (B, N, 3)  true position, world NED, m (ground truth of the plant)
    pos_ref   (B, N, 3)  reference position, m
    att       (B, N, 9)  true attitude, row-major R (body FRD -> world NED)
    pos_est   (B, N, 3)  the vehicle's own position estimate (PX4's EKF on the px4 backend,
                         the true position where the backend has no separate estimator) or None
    gains     (B, N, 18) gains in use at each tick (None if not recorded)
    crashed   (B,) bool;  crash_step (B,) long, first flagged tick (N if none)
    info      free-form per-backend notes (e.g. telemetry rates, dropped packets)
    """

    t: torch.Tensor
    pos: torch.Tensor
    pos_ref: torch.Tensor
    att: torch.Tensor
    crashed: torch.Tensor
    crash_step: torch.Tensor
    pos_est: Optional[torch.Tensor] = None
    gains: Optional[torch.Tensor] = None
    info: Optional[dict] = None


class Backend(Protocol):
    name: str

    def fly(self, artefact: Artefact, tasks: TaskBatch) -> FlightLog:
        ...

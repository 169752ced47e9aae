"""The small interface every evaluation backend implements.

A backend flies a batch of tasks with the gains/policy of an artefact and returns what
it logged. ``evaluate.py`` only talks to backends through this interface, so the
embedded simulator (``sim``) and PX4 over MAVLink (``px4``) are interchangeable::

    class Backend(Protocol):
        name: str
        def fly(self, artefact: Artefact, tasks: TaskBatch) -> FlightLog: ...

The backend runs the artefact's ESO + geometric controller (``online.OnlineController``)
against its own plant at the artefact's control period, tracking ``tasks.ref``.

Optional, used where a backend has them: ``set_run_dir(path)`` (where to keep files beside
the run, e.g. the PX4 bridge's parameter originals) and ``close()`` (give back what it
holds: ``evaluate.py`` calls it on every exit). A backend that cannot fly at all raises
:class:`BackendError` (a one-line, user-facing message); one that loses its vehicle part
way returns the flights it has, with ``FlightLog.halt`` set.

Flight status (``FlightLog.status``, per task): ``ok``; ``crash`` (the controller: the
flight diverged); ``aborted:<reason>`` (not the controller's doing: ``link`` lost,
``late_ticks`` the companion could not keep up, ``operator`` Ctrl-C, ``params`` PX4 did not
take the gains, ``left_offboard`` PX4 took over, ``not_flown`` an earlier abort ended the
flight). Aborted flights are neither averaged nor counted as crashes.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import List, Optional, Protocol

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
    status    per task "ok" | "crash" | "aborted:<reason>" (module docstring); None: from ``crashed``
    halt      None, or why the backend cannot fly any further batch (e.g. the link was lost)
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
    status: Optional[List[str]] = None
    halt: Optional[str] = None

    def statuses(self) -> List[str]:
        """Per-task status (``status``, or ``crash``/``ok`` from ``crashed``)."""
        if self.status is not None:
            return list(self.status)
        return ["crash" if bool(c) else "ok" for c in self.crashed]


class BackendError(RuntimeError):
    """The backend cannot fly (vehicle unreachable, link lost); the message is for the user."""


def is_aborted(status: str) -> bool:
    return status.startswith("aborted:")


class Backend(Protocol):
    name: str

    def fly(self, artefact: Artefact, tasks: TaskBatch) -> FlightLog:
        ...

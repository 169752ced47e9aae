"""The exported result of a training run, loaded by ``evaluate.py`` and ``px4_bridge``.

One file (``torch.save`` of a plain dict, written atomically)::

    format        "metatune-artefact/1"
    mode          training mode that produced it (adj_fixed, adj_adaptive, metatune, dt_*)
    gains         (J, 18) gain schedule (J = 1: fixed gains), or None for a policy
    policy        None, or {"state_dict", "in_features", "hidden", "bounds_lo", "bounds_hi",
                  "period_steps", "feature_scales"}
    vehicle       VehicleParams fields;  dt  control period, s;  eso  ESOShape fields
    config        the resolved training config (a plain dict), for provenance
"""
from __future__ import annotations

import os
import tempfile
from dataclasses import asdict, dataclass, field
from typing import Optional

import torch

from .gains import GainBounds
from .observer import ESOShape
from .policy import FeatureScales, GainPolicy, metatune_features
from .vehicles import VehicleParams

FORMAT = "metatune-artefact/1"


def atomic_save(obj, path: str):
    """``torch.save`` to a temporary file in the same folder, then rename over ``path``,
    so a crash mid-write never leaves a truncated file behind."""
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=".tmp-", suffix=".pt")
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(obj, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


@dataclass
class Artefact:
    """Tuned gains or a policy, with the vehicle and loop settings it was trained for."""

    mode: str
    vehicle: VehicleParams
    dt: float
    eso: ESOShape = field(default_factory=ESOShape)
    gains: Optional[torch.Tensor] = None          # (J, 18)
    policy: Optional[GainPolicy] = None
    period_steps: int = 10
    feature_scales: FeatureScales = field(default_factory=FeatureScales)
    config: dict = field(default_factory=dict)

    def __post_init__(self):
        if (self.gains is None) == (self.policy is None):
            raise ValueError("artefact: exactly one of gains and policy must be given")
        if self.gains is not None:
            g = torch.as_tensor(self.gains, dtype=torch.float64)
            if g.dim() == 1:
                g = g[None]
            if g.dim() != 2 or g.shape[1] != 18:
                raise ValueError(f"artefact.gains must have shape (J, 18), got {tuple(g.shape)}")
            self.gains = g

    @property
    def is_policy(self) -> bool:
        return self.policy is not None

    def features(self, t, y, xh, r, task_k):
        return metatune_features(t, y, xh, r, task_k, self.feature_scales)

    def save(self, path: str):
        pol = None
        if self.policy is not None:
            pol = {"state_dict": {k: v.detach().cpu() for k, v in self.policy.state_dict().items()},
                   "in_features": self.policy.net[0].in_features, "hidden": self.policy.net[0].out_features,
                   "bounds_lo": list(self.policy.bounds.lo), "bounds_hi": list(self.policy.bounds.hi),
                   "period_steps": self.period_steps, "feature_scales": asdict(self.feature_scales)}
        atomic_save({"format": FORMAT, "mode": self.mode, "gains": None if self.gains is None else self.gains.cpu(),
                     "policy": pol, "vehicle": self.vehicle.to_dict(), "dt": self.dt, "eso": asdict(self.eso),
                     "config": self.config}, path)


def load_artefact(path: str) -> Artefact:
    """Read an artefact written by :meth:`Artefact.save` (raises ValueError on a foreign file)."""
    if not os.path.isfile(path):
        raise ValueError(f"artefact: no such file {path!r}")
    d = torch.load(path, map_location="cpu", weights_only=False)
    if not isinstance(d, dict) or d.get("format") != FORMAT:
        raise ValueError(f"artefact: {path!r} is not a {FORMAT} file")
    policy, period, scales = None, 10, FeatureScales()
    if d["policy"] is not None:
        p = d["policy"]
        policy = GainPolicy(p["in_features"], GainBounds(tuple(p["bounds_lo"]), tuple(p["bounds_hi"])), p["hidden"])
        policy.load_state_dict(p["state_dict"])
        policy = policy.double().eval()
        period, scales = int(p["period_steps"]), FeatureScales(**p["feature_scales"])
    return Artefact(mode=d["mode"], vehicle=VehicleParams(**d["vehicle"]), dt=float(d["dt"]), eso=ESOShape(**d["eso"]),
                    gains=d["gains"], policy=policy, period_steps=period, feature_scales=scales,
                    config=d.get("config", {}))

"""The exported result of a training run, loaded by ``evaluate.py`` and ``px4_bridge``.

One file, ``torch.save`` of plain data only (tensors, numbers, strings, None, lists and
dicts), written atomically and read back with ``torch.load(weights_only=True)``, so a
shared artefact can never run code: a file holding anything else (a class, a function, a
``__reduce__`` payload) is refused before any of it is built. Format ``metatune-artefact/2``::

    format        "metatune-artefact/2"
    mode          training mode that produced it (adj_fixed, adj_adaptive, metatune, dt_*)
    dt            control period, s (finite, > 0)
    period_steps  control steps per gain interval / policy update (int >= 1)
    feature_scales  policy.FeatureScales fields (finite, > 0)
    vehicle       VehicleParams fields;  eso  ESOShape fields
    bounds        {"lo": [18], "hi": [18]} the gain bounds the gains / policy live in
    gains         (J, 18) float tensor, a gain schedule (J = 1: fixed gains), or None
    policy        None, or {"state_dict": {name: tensor}, "in_features": int, "hidden": int}
    loop          the loop-model options the flown controller must reproduce
                  (``closed_loop.loop_settings``): str keys, values bool/int/float/str/None
                  or nested lists/dicts of those, floats finite; stored, never interpreted here
    config        the resolved training config (plain data), for provenance

:func:`load_artefact` validates every value (finite, gains inside ``bounds``, dt > 0,
shapes) and names the caller's label (``baseline`` / ``policy``), the file and the field
in its ``ValueError``. ``metatune-artefact/1`` files (no ``loop``) are refused: re-export
them from their run's ``checkpoint.pt``.
"""
from __future__ import annotations

import math
import os
import re
import tempfile
from dataclasses import asdict, dataclass, field, fields
from typing import Optional

import torch

from .gains import GAIN_NAMES, GainBounds
from .observer import ESOShape
from .policy import FeatureScales, GainPolicy, metatune_features
from .vehicles import VehicleParams

FORMAT = "metatune-artefact/2"
TMP_PREFIX, TMP_SUFFIX = ".tmp-", ".pt"   # atomic_save's temporary files (removed on the next start)
KEYS = ("format", "mode", "dt", "period_steps", "feature_scales", "vehicle", "eso", "bounds", "gains", "policy",
        "loop", "config")


def atomic_save(obj, path: str):
    """``torch.save`` to a temporary file in the same folder, then rename over ``path``,
    so a crash mid-write never leaves a truncated file behind (a kill can leave the
    temporary ``.tmp-*.pt``; ``training.checkpoint.clean_temp_files`` removes those)."""
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=TMP_PREFIX, suffix=TMP_SUFFIX)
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


def safe_load(path: str, what: str):
    """``torch.load(path, weights_only=True)``: plain data only. Anything else in the file
    (classes, functions, a pickle payload) and any truncated/corrupt file raise a
    one-line ``ValueError`` naming ``what`` and the file; nothing in it is executed."""
    if not os.path.isfile(path):
        raise ValueError(f"{what}: no such file {path!r}")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - every failure here is a bad file, reported as such
        msg = str(e)
        glob = re.search(r"Unsupported global: GLOBAL (\S+)", msg)
        other = re.search(r"WeightsUnpickler error:\s*([^\n]+)", msg)
        if glob or "Weights only load failed" in msg:
            which = f" ({glob.group(1).rstrip(',')})" if glob else (f" ({other.group(1).strip()[:80]})" if other
                                                                     else "")
            raise ValueError(f"{what}: {path!r} holds objects other than plain data{which}; refused, "
                             "nothing in it was run") from None
        first = msg.strip().splitlines()[0][:160] if msg.strip() else type(e).__name__
        raise ValueError(f"{what}: {path!r} is not a readable file (truncated or corrupt: {first})") from None


def check_plain(value, name: str, finite: bool = True, depth: int = 0):
    """Raise ``ValueError`` unless ``value`` is plain data: None, bool, int, float (finite
    if ``finite``), str, or lists/dicts (str keys) of those."""
    if depth > 32:
        raise ValueError(f"{name} is nested too deeply")
    if value is None or isinstance(value, (bool, int, str)):
        return
    if isinstance(value, float):
        if finite and not math.isfinite(value):
            raise ValueError(f"{name} must be finite, got {value}")
        return
    if isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            check_plain(v, f"{name}[{i}]", finite, depth + 1)
        return
    if isinstance(value, dict):
        for k, v in value.items():
            if not isinstance(k, str):
                raise ValueError(f"{name}: keys must be strings, got {k!r}")
            check_plain(v, f"{name}.{k}", finite, depth + 1)
        return
    raise ValueError(f"{name} must be plain data (bool, int, float, str, None, lists, dicts), "
                     f"got {type(value).__name__}")


def _real(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


@dataclass
class Artefact:
    """Tuned gains or a policy, with the vehicle and loop settings it was trained for.

    ``bounds``: the gain bounds of a gains artefact (None: ``GainBounds.default()``); a
    policy carries its own (``policy.bounds``). ``loop``: plain-data loop-model options
    (``closed_loop.loop_settings``), see the module docstring."""

    mode: str
    vehicle: VehicleParams
    dt: float
    eso: ESOShape = field(default_factory=ESOShape)
    gains: Optional[torch.Tensor] = None          # (J, 18)
    policy: Optional[GainPolicy] = None
    period_steps: int = 10
    feature_scales: FeatureScales = field(default_factory=FeatureScales)
    config: dict = field(default_factory=dict)
    loop: dict = field(default_factory=dict)
    bounds: Optional[GainBounds] = None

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
        self.loop = {} if self.loop is None else self.loop
        self.config = {} if self.config is None else self.config

    @property
    def is_policy(self) -> bool:
        return self.policy is not None

    @property
    def gain_bounds(self) -> GainBounds:
        """The bounds the gains (or the policy's outputs) live in."""
        if self.policy is not None:
            return self.policy.bounds
        return self.bounds if self.bounds is not None else GainBounds.default()

    def features(self, t, y, xh, r, task_k):
        return metatune_features(t, y, xh, r, task_k, self.feature_scales)

    # -- validation ---------------------------------------------------------------------------
    def validate(self, label: str = "artefact", where: str = "") -> "Artefact":
        """Check every value (module docstring); raise ``ValueError`` "<label>: [<where>: ]<field> ..."."""
        pre = f"{label}: {where + ': ' if where else ''}"
        try:
            self._validate()
        except ValueError as e:
            raise ValueError(pre + str(e)) from None
        return self

    def _validate(self):
        if not isinstance(self.mode, str) or not self.mode:
            raise ValueError(f"mode must be a non-empty string, got {self.mode!r}")
        if not (_real(self.dt) and math.isfinite(self.dt) and self.dt > 0):
            raise ValueError(f"dt must be a finite number > 0 s, got {self.dt!r}")
        if isinstance(self.period_steps, bool) or not isinstance(self.period_steps, int) or self.period_steps < 1:
            raise ValueError(f"period_steps must be an integer >= 1, got {self.period_steps!r}")
        for f in fields(self.feature_scales):
            v = getattr(self.feature_scales, f.name)
            if not (_real(v) and math.isfinite(v) and v > 0):
                raise ValueError(f"feature_scales.{f.name} must be a finite number > 0, got {v!r}")
        for f in fields(self.eso):
            v = getattr(self.eso, f.name)
            if not (_real(v) and math.isfinite(v)):
                raise ValueError(f"eso.{f.name} must be a finite number, got {v!r}")
        if not isinstance(self.vehicle, VehicleParams):
            raise ValueError(f"vehicle must be VehicleParams, got {type(self.vehicle).__name__}")
        if not isinstance(self.loop, dict):
            raise ValueError(f"loop must be a dict, got {type(self.loop).__name__}")
        check_plain(self.loop, "loop", finite=True)
        if not isinstance(self.config, dict):
            raise ValueError(f"config must be a dict, got {type(self.config).__name__}")
        check_plain(self.config, "config", finite=False)
        bounds = self.gain_bounds
        if self.gains is not None:
            g = self.gains
            if g.dim() != 2 or g.shape[0] < 1 or g.shape[1] != len(GAIN_NAMES):
                raise ValueError(f"gains must have shape (J >= 1, 18), got {tuple(g.shape)}")
            bad = ~torch.isfinite(g)
            if bool(bad.any()):
                i = int(bad.any(0).nonzero()[0])
                raise ValueError(f"gains[{GAIN_NAMES[i]}] must be finite, got {g[:, i].tolist()[:4]}")
            bounds.check(g, field="gains")
        else:
            p = self.policy
            for name, t in p.state_dict().items():
                if not bool(torch.isfinite(t).all()):
                    raise ValueError(f"policy.state_dict[{name!r}] holds non-finite values")
            lo = torch.tensor(bounds.lo, dtype=torch.float32)
            hi = torch.tensor(bounds.hi, dtype=torch.float32)
            if not (torch.allclose(p.lo.float().cpu(), lo, rtol=1e-6, atol=0)
                    and torch.allclose(p.span.float().cpu(), hi - lo, rtol=1e-5, atol=0)):
                raise ValueError("policy: its output range (lo, span) does not match the stored bounds")

    # -- file -----------------------------------------------------------------------------------
    def to_dict(self) -> dict:
        b = self.gain_bounds
        pol = None
        if self.policy is not None:
            pol = {"state_dict": {k: v.detach().cpu().clone() for k, v in self.policy.state_dict().items()},
                   "in_features": int(self.policy.net[0].in_features), "hidden": int(self.policy.net[0].out_features)}
        return {"format": FORMAT, "mode": self.mode, "dt": float(self.dt), "period_steps": int(self.period_steps),
                "feature_scales": asdict(self.feature_scales), "vehicle": _plain_vehicle(self.vehicle),
                "eso": asdict(self.eso), "bounds": {"lo": list(b.lo), "hi": list(b.hi)},
                "gains": None if self.gains is None else self.gains.detach().cpu().clone(), "policy": pol,
                "loop": self.loop, "config": self.config}

    def save(self, path: str, label: str = "artefact"):
        """Validate, then write atomically (plain data only, see the module docstring)."""
        self.validate(label)
        atomic_save(self.to_dict(), path)


def _plain_vehicle(v: VehicleParams) -> dict:
    d = v.to_dict()
    d["inertia"] = list(d["inertia"])
    return d


def _sub(cls, d, name: str):
    if not isinstance(d, dict):
        raise ValueError(f"{name} must be a dict of {cls.__name__} fields, got {type(d).__name__}")
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(d) - known)
    if unknown:
        raise ValueError(f"{name}: unknown field(s) {unknown}")
    try:
        return cls(**d)
    except (TypeError, ValueError) as e:
        msg = str(e)
        raise ValueError(msg if msg.startswith(name) else f"{name}: {msg}") from None


def from_dict(d) -> Artefact:
    """An :class:`Artefact` from the plain data of a file (structure checked; values by ``validate``)."""
    if not isinstance(d, dict):
        raise ValueError(f"not a {FORMAT} file (top level is {type(d).__name__}, not a dict)")
    fmt = d.get("format")
    if fmt != FORMAT:
        if isinstance(fmt, str) and fmt.startswith("metatune-artefact/"):
            raise ValueError(f"format is {fmt!r}, this version reads {FORMAT!r}: export it again from its "
                             "run (trainer.resume=<run dir>)")
        raise ValueError(f"not a {FORMAT} file (format={fmt!r})")
    unknown, missing = sorted(set(d) - set(KEYS)), [k for k in KEYS if k not in d]
    if unknown:
        raise ValueError(f"unknown field(s) {unknown}")
    if missing:
        raise ValueError(f"missing field(s) {missing}")
    if not _real(d["dt"]):
        raise ValueError(f"dt must be a number of seconds, got {d['dt']!r}")
    vehicle = _sub(VehicleParams, d["vehicle"], "vehicle")
    eso = _sub(ESOShape, d["eso"], "eso")
    scales = _sub(FeatureScales, d["feature_scales"], "feature_scales")
    b = d["bounds"]
    if not isinstance(b, dict) or set(b) != {"lo", "hi"}:
        raise ValueError("bounds must be {'lo': [18 numbers], 'hi': [18 numbers]}")
    for k in ("lo", "hi"):
        if not isinstance(b[k], (list, tuple)) or not all(_real(v) for v in b[k]):
            raise ValueError(f"bounds.{k} must be a list of 18 numbers")
    try:
        bounds = GainBounds(tuple(b["lo"]), tuple(b["hi"]))
    except ValueError as e:
        raise ValueError(f"bounds: {e}") from None
    gains, policy = d["gains"], None
    if gains is not None:
        if not isinstance(gains, torch.Tensor) or not gains.is_floating_point():
            raise ValueError(f"gains must be a float tensor (J, 18), got {type(gains).__name__}")
        if gains.dim() != 2 or gains.shape[0] < 1 or gains.shape[1] != len(GAIN_NAMES):
            raise ValueError(f"gains must have shape (J >= 1, 18), got {tuple(gains.shape)}")
    p = d["policy"]
    if p is not None:
        if not isinstance(p, dict) or set(p) != {"state_dict", "in_features", "hidden"}:
            raise ValueError("policy must be {'state_dict', 'in_features', 'hidden'}")
        for k in ("in_features", "hidden"):
            v = p[k]
            if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= 1_000_000:
                raise ValueError(f"policy.{k} must be an integer >= 1, got {v!r}")
        sd = p["state_dict"]
        if not isinstance(sd, dict) or not all(isinstance(k, str) and isinstance(v, torch.Tensor)
                                               for k, v in sd.items()):
            raise ValueError("policy.state_dict must map names to tensors")
        policy = GainPolicy(p["in_features"], bounds, p["hidden"])
        try:
            policy.load_state_dict(sd, strict=True)
        except RuntimeError as e:
            raise ValueError(f"policy.state_dict does not fit a GainPolicy({p['in_features']}, hidden="
                             f"{p['hidden']}): {str(e).splitlines()[0]}") from None
        policy = policy.double().eval()
    if (gains is None) == (policy is None):
        raise ValueError("exactly one of gains and policy must be given")
    if not isinstance(d["loop"], dict):
        raise ValueError(f"loop must be a dict, got {type(d['loop']).__name__}")
    if not isinstance(d["config"], dict):
        raise ValueError(f"config must be a dict, got {type(d['config']).__name__}")
    return Artefact(mode=d["mode"], vehicle=vehicle, dt=d["dt"], eso=eso,
                    gains=None if gains is None else gains.to(torch.float64), policy=policy,
                    period_steps=d["period_steps"], feature_scales=scales, config=d["config"], loop=d["loop"],
                    bounds=None if policy is not None else bounds)


def load_artefact(path: str, label: str = "artefact") -> Artefact:
    """Read and validate an artefact written by :meth:`Artefact.save`. Every problem
    (missing, unreadable, not plain data, a foreign or older format, a bad value) raises
    a one-line ``ValueError`` starting with ``label`` and naming the file and the field."""
    d = safe_load(path, label)
    try:
        art = from_dict(d)
    except ValueError as e:
        raise ValueError(f"{label}: {path!r}: {e}") from None
    return art.validate(label, repr(path))

"""The exported result of a training run, loaded by ``evaluate.py`` and ``px4_bridge``.

One file, ``torch.save`` of plain data only (tensors, numbers, strings, None, lists and
dicts), written atomically and read back with ``torch.load(weights_only=True)``, so a
shared artefact can never run code: a file holding anything else (a class, a function, a
``__reduce__`` payload) is refused before any of it is built. Format ``metatune-artefact/2``::

    format        "metatune-artefact/2"
    mode          training mode that produced it (``MODES``: metatune holds a policy, the others
                  gains; adj_fixed, dt_base and dt_fixed one gain vector, J = 1)
    dt            control period, s, in ``DT_RANGE`` = [1e-4, 0.05] (10 kHz to 20 Hz)
    period_steps  control steps per gain interval / policy update, int in [1, MAX_PERIOD_STEPS]
    feature_scales  policy.FeatureScales fields (finite, > 0)
    vehicle       VehicleParams fields;  eso  ESOShape fields (each validated by its class)
    bounds        {"lo": [18], "hi": [18]} the gain bounds the gains / policy live in
    gains         (J, 18) float tensor, a gain schedule (J = 1: fixed gains), or None
    policy        None, or {"state_dict": {name: tensor}, "in_features": int, "hidden": int}:
                  in_features = policy.N_FEATURES (the features the flown loop computes), hidden in
                  [1, MAX_HIDDEN], every tensor of GainPolicy's shape for them (checked before
                  any module is built, so a declared size costs nothing)
    loop          the loop-model options the flown controller must reproduce
                  (``closed_loop.loop_settings`` / ``flight_modules``; the keys loop_settings writes,
                  each optional): ``limits`` None or a dict of ``controller.ControllerLimits`` fields
                  (in their ranges), ``motor_lag`` and ``eso_saturation`` bools, ``rate_limit`` a
                  number in [0, 1] (fraction of a gain's span per policy update)
    config        the resolved training config (plain data), for provenance

:func:`load_artefact` validates every value (the ranges above, finite, gains inside ``bounds``,
shapes; a file larger than ``MAX_FILE_BYTES`` is not read) and names the caller's label
(``baseline`` / ``policy``), the file and the field in its one-line ``ValueError``.
``metatune-artefact/1`` files (no ``loop``) are refused: re-export them from their run's
``checkpoint.pt``.
"""
from __future__ import annotations

import functools
import io
import math
import os
import re
import tempfile
from dataclasses import asdict, dataclass, field, fields
from typing import Optional

import torch

from .controller import ControllerLimits
from .gains import GAIN_NAMES, GainBounds
from .observer import ESOShape
from .policy import N_FEATURES, FeatureScales, GainPolicy, metatune_features
from .vehicles import VehicleParams

FORMAT = "metatune-artefact/2"
TMP_PREFIX, TMP_SUFFIX = ".tmp-", ".pt"   # atomic_save's temporary files (removed on the next start)
KEYS = ("format", "mode", "dt", "period_steps", "feature_scales", "vehicle", "eso", "bounds", "gains", "policy",
        "loop", "config")
# the modes train.py exports (training.trainer.MODES; tests/test_trust_eval_cli.py checks they agree)
POLICY_MODES = ("metatune",)
FIXED_MODES = ("adj_fixed", "dt_base", "dt_fixed")                        # one gain vector, J = 1
SCHEDULE_MODES = ("adj_adaptive", "dt_adaptive_history", "dt_adaptive_ctg")  # J >= 1 intervals
MODES = POLICY_MODES + FIXED_MODES + SCHEDULE_MODES
DT_RANGE = (1e-4, 0.05)        # s: 10 kHz to 20 Hz (the policy's own rate: no attitude loop runs slower)
MAX_PERIOD_STEPS = 10_000
MAX_HIDDEN = 4096              # policy hidden units (the paper's 128; 4096 is 0.3 M weights)
MAX_FILE_BYTES = 256 << 20     # a 4096-unit policy is ~1.3 MB; anything this large is not an artefact
_POLICY_SHAPES = {"lo": lambda i, h: (18,), "span": lambda i, h: (18,), "net.0.weight": lambda i, h: (h, i),
                  "net.0.bias": lambda i, h: (h,), "net.2.weight": lambda i, h: (18, h),
                  "net.2.bias": lambda i, h: (18,)}


def atomic_save(obj, path: str):
    """``torch.save`` ``obj`` to ``path`` whole or not at all (:func:`write_atomic`). Serialised in
    memory first, so a write that fails (disk full, file size limit) is an ``OSError`` naming
    ``path`` and its errno (torch.save streaming into a file reports it as an opaque
    ``RuntimeError``)."""
    buf = io.BytesIO()
    torch.save(obj, buf)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    write_atomic(path, buf.getbuffer())


def write_atomic(path: str, data) -> None:
    """``data`` (bytes) to a temporary file beside ``path``, fsync, rename over ``path``, with the
    permissions an ``open()`` would give it (a kill can leave the temporary ``.tmp-*.pt``;
    ``training.checkpoint.clean_temp_files`` removes those). An ``OSError`` names ``path``, not
    the temporary file."""
    folder = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=TMP_PREFIX, suffix=TMP_SUFFIX)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        umask = os.umask(0o22)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes it private
        os.replace(tmp, path)
    except OSError as e:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise OSError(e.errno, e.strerror, path) from None
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def safe_load(path: str, what: str, max_bytes: Optional[int] = None):
    """``torch.load(path, weights_only=True)``: plain data only. Anything else in the file
    (classes, functions, a pickle payload), any truncated/corrupt file and (``max_bytes``) a file
    larger than that raise a one-line ``ValueError`` naming ``what`` and the file; nothing in it
    is executed."""
    if not os.path.isfile(path):
        raise ValueError(f"{what}: no such file {path!r}")
    if max_bytes is not None and os.path.getsize(path) > max_bytes:
        raise ValueError(f"{what}: {path!r} is {os.path.getsize(path)} bytes, more than the {max_bytes} a file of "
                         "this kind can be; refused unread")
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


def _int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


@functools.lru_cache(maxsize=1)
def loop_keys() -> tuple:
    """The keys of an artefact's ``loop``: what ``closed_loop.loop_settings`` writes (asked of
    the default loop, so the two never drift apart)."""
    from .closed_loop import ClosedLoop, loop_settings
    return tuple(loop_settings(ClosedLoop.default()))


def check_loop(loop, vehicle: VehicleParams, dt: float, eso: ESOShape) -> None:
    """Raise ``ValueError`` "loop...." unless ``loop`` is what ``closed_loop.flight_modules``
    builds the flown modules from: keys of :func:`loop_keys` (each optional), ``limits`` None or
    ``ControllerLimits`` fields in their ranges, ``motor_lag`` / ``eso_saturation`` bools,
    ``rate_limit`` in [0, 1], and whatever else ``flight_modules`` checks (it is called)."""
    if not isinstance(loop, dict):
        raise ValueError(f"loop must be a dict with keys from {list(loop_keys())}, got {type(loop).__name__}")
    check_plain(loop, "loop", finite=True)
    unknown = sorted(set(loop) - set(loop_keys()))
    if unknown:
        raise ValueError(f"loop: unknown field(s) {unknown} (known: {list(loop_keys())})")
    known = [f.name for f in fields(ControllerLimits)]
    lim = loop.get("limits")
    if lim is not None:
        if not isinstance(lim, dict):
            raise ValueError(f"loop.limits must be null (no limits) or a dict of ControllerLimits fields {known}, "
                             f"got {type(lim).__name__} {lim!r}"[:300])
        bad = sorted(set(lim) - set(known))
        if bad:
            raise ValueError(f"loop.limits: unknown field(s) {bad} (known: {known})")
        try:
            ControllerLimits(**lim)
        except (TypeError, ValueError) as e:
            msg = str(e)
            raise ValueError(msg.replace("controller.", "loop.limits.", 1) if msg.startswith("controller.")
                             else f"loop.limits: {msg}") from None
    for k in ("motor_lag", "eso_saturation"):
        if k in loop and not isinstance(loop[k], bool):
            raise ValueError(f"loop.{k} must be true or false, got {loop[k]!r}")
    rl = loop.get("rate_limit", 0.0)
    if not (_real(rl) and 0 <= rl <= 1):
        raise ValueError(f"loop.rate_limit must be a number in [0, 1] (fraction of a gain's span per policy "
                         f"update; 0 = none), got {rl!r}")
    from .closed_loop import flight_modules
    try:  # the flown modules themselves (and any setting checked only there)
        flight_modules(vehicle, dt, eso, loop)
    except (TypeError, ValueError) as e:
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise ValueError(msg if msg.startswith("loop") else f"loop: {msg}") from None


def check_mode(mode, is_policy: Optional[bool] = None, intervals: int = 1) -> None:
    """Raise ``ValueError`` unless ``mode`` is one of ``MODES`` and (``is_policy`` given) fits what
    the file holds: a policy for ``POLICY_MODES``, gains otherwise, ``intervals`` = J = 1 for
    ``FIXED_MODES``."""
    if not isinstance(mode, str) or mode not in MODES:
        raise ValueError(f"mode must be one of {list(MODES)} (the train.py modes), got {mode!r}")
    if is_policy is None:
        return
    if is_policy != (mode in POLICY_MODES):
        what = "a policy" if is_policy else "gains"
        raise ValueError(f"mode {mode!r} exports {'a policy' if mode in POLICY_MODES else 'gains'}, but the "
                         f"file holds {what}")
    if mode in FIXED_MODES and intervals != 1:
        raise ValueError(f"mode {mode!r} exports one gain vector (J = 1), got a schedule of J = {intervals}")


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
        lo, hi = DT_RANGE
        if not lo <= self.dt <= hi:
            raise ValueError(f"dt must lie in [{lo:g}, {hi:g}] s (a control rate of {1 / hi:g} to {1 / lo:g} Hz), "
                             f"got {self.dt!r}")
        if not (_int(self.period_steps) and 1 <= self.period_steps <= MAX_PERIOD_STEPS):
            raise ValueError(f"period_steps must be an integer in [1, {MAX_PERIOD_STEPS}] (control steps per gain "
                             f"interval), got {self.period_steps!r}")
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
        check_loop(self.loop, self.vehicle, self.dt, self.eso)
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
        """Validate (as :func:`load_artefact` will, the mode too), then write atomically (plain
        data only, see the module docstring)."""
        self.validate(label)
        try:
            check_mode(self.mode, self.is_policy, 0 if self.gains is None else self.gains.shape[0])
        except ValueError as e:
            raise ValueError(f"{label}: {e}") from None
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
    for f in fields(cls):  # the type of each value, from its default, before the class sees it
        if f.name not in d or not isinstance(f.default, (int, float, str, tuple)):
            continue
        v, ok = d[f.name], True
        if isinstance(f.default, bool):
            ok = isinstance(v, bool)
        elif isinstance(f.default, (int, float)):
            ok = _real(v) and math.isfinite(v)
        elif isinstance(f.default, str):
            ok = isinstance(v, str)
        elif isinstance(f.default, tuple):
            ok = isinstance(v, (list, tuple)) and len(v) == len(f.default) and all(
                _real(x) and math.isfinite(x) for x in v)
        if not ok:
            if isinstance(f.default, bool):
                want = "true or false"
            elif isinstance(f.default, str):
                want = "a string"
            elif isinstance(f.default, tuple):
                want = f"a list of {len(f.default)} finite numbers"
            else:
                want = "a finite number"
            raise ValueError(f"{name}.{f.name} must be {want}, got {v!r}"[:300])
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
    check_mode(d["mode"])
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
        n_in, hidden = p["in_features"], p["hidden"]
        if not (_int(n_in) and n_in == N_FEATURES):
            raise ValueError(f"policy.in_features must be {N_FEATURES} (policy.N_FEATURES, the features the flown "
                             f"loop computes), got {n_in!r}")
        if not (_int(hidden) and 1 <= hidden <= MAX_HIDDEN):
            raise ValueError(f"policy.hidden must be an integer in [1, {MAX_HIDDEN}], got {hidden!r}")
        sd = p["state_dict"]
        if not isinstance(sd, dict) or not all(isinstance(k, str) and isinstance(v, torch.Tensor)
                                               for k, v in sd.items()):
            raise ValueError("policy.state_dict must map names to tensors")
        # every tensor against the declared sizes before any module is built (a declared size
        # alone must not cost memory)
        missing, unknown = sorted(set(_POLICY_SHAPES) - set(sd)), sorted(set(sd) - set(_POLICY_SHAPES))
        if missing or unknown:
            raise ValueError(f"policy.state_dict must hold exactly {sorted(_POLICY_SHAPES)}; missing {missing}, "
                             f"unknown {unknown}"[:300])
        for k, shape in _POLICY_SHAPES.items():
            want = shape(n_in, hidden)
            if not sd[k].is_floating_point() or tuple(sd[k].shape) != want:
                raise ValueError(f"policy.state_dict[{k!r}] must be a float tensor of shape {want} for "
                                 f"in_features={n_in}, hidden={hidden}, got {str(sd[k].dtype)[6:]} "
                                 f"{tuple(sd[k].shape)}")
        # built at the bounds' centre (its weights are the file's next): the default gains need not
        # lie inside a policy's bounds (PX4's k_Ω range excludes them)
        policy = GainPolicy(n_in, bounds, hidden, init_gains=tuple(0.5 * (a + b) for a, b in zip(bounds.lo, bounds.hi)))
        try:
            policy.load_state_dict(sd, strict=True)
        except RuntimeError as e:
            raise ValueError(f"policy.state_dict does not fit a GainPolicy({p['in_features']}, hidden="
                             f"{p['hidden']}): {str(e).splitlines()[0]}") from None
        policy = policy.double().eval()
    if (gains is None) == (policy is None):
        raise ValueError("exactly one of gains and policy must be given")
    check_mode(d["mode"], policy is not None, 0 if gains is None else gains.shape[0])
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
    d = safe_load(path, label, max_bytes=MAX_FILE_BYTES)
    try:
        art = from_dict(d)
    except ValueError as e:
        raise ValueError(f"{label}: {path!r}: {e}") from None
    return art.validate(label, repr(path))

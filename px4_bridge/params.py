"""PX4 parameters: confirmed, paced, restored until read back; and the k_R, k_Ω -> MC_* mapping.

:class:`ParamClient` sets parameters the way MAVProxy does: one PARAM_SET at a time,
spaced by ``1 / rate_hz``, each confirmed by the PARAM_VALUE PX4 answers with (same name,
value equal to the float32 that was sent) and resent on a timeout or a mismatch. It only
sets the parameters the bridge owns (:data:`OWNED`: the MC_* gains and what the setpoint
modes depend on), finite and inside PX4's ranges. A value PX4 already holds (read, or
confirmed earlier) is not sent again; a PARAM_SET that was not confirmed makes the value
unknown (it may have reached the vehicle). Writes go out in short bursts with quiet gaps
between them, so that none arrives while PX4 saves its parameters (``param_pacing.py``).

Originals: before a parameter is first changed its current value is read and remembered in
an :class:`OriginalsStore`, which writes it, with the vehicle's identity
(``vehicle_identity.py``), to a small JSON file *before* the PARAM_SET goes out (so a bridge
killed with -9 leaves the originals on disk: ``python -m px4_bridge.restore <file>`` writes
them back). :meth:`ParamClient.restore` (also on ``with`` exit) trusts nothing it cached: it
reads every remembered parameter back from the vehicle, writes back those that differ and
reads them again, until the vehicle's value equals the original; it logs each one, and
removes the file only once every one is confirmed back (the rest are logged by name,
vehicle value and original, and stay in the file). A store shared by several clients (one
per flight) keeps the *first* original of each name, so a flight that starts while an
earlier one's changes are still on the vehicle never takes those changes for originals. A
file left by an earlier session is used only on the vehicle it was written for
(:class:`OriginalsRefused` otherwise, before anything is sent).

Gain mapping (derivation; frames body FRD, gains per axis). PX4's inner loops are

    attitude:  Ω_sp = P_att ∘ e_q,           e_q = 2 Im(q⁻¹ q_d) ≈ −e_R (Lee's e_R, small angles)
    rate:      τ_n  = K (P_rate ∘ (Ω_sp − Ω) + I + D Ω̇)   (normalised torque, −1..1)
    mixer:     τ    = S ∘ τ_n                 (N·m, PX4's normalised quad-X allocation)

and the companion's geometric controller is ``τ = −k_R ∘ e_R − k_Ω ∘ (Ω − Ω_c) + (feed-forward
and −d̂_τ)``. Writing it as a cascade, ``τ = k_Ω ∘ (Ω_sp − Ω) + …`` with
``Ω_sp = Ω_c − (k_R / k_Ω) ∘ e_R``, and matching term by term (K = 1, I = D = 0)::

    MC_ROLL_P  = k_R,x / k_Ω,x     MC_PITCH_P = k_R,y / k_Ω,y     MC_YAW_P = k_R,z / k_Ω,z
    MC_ROLLRATE_P = k_Ω,x / S_x    MC_PITCHRATE_P = k_Ω,y / S_y   MC_YAWRATE_P = k_Ω,z / S_z

each clamped to its PX4 range (``px4.PARAMS``). ``S`` is the torque a normalised command of 1
produces. PX4 normalises the roll/pitch columns of its quad-X mix to ±1/√2 per rotor and
the yaw column to ±1, and SIH (like ``EvalPlant``) models rotor i's thrust as
``u_i · max_rotor_thrust``, its roll/pitch lever as ``arm`` and its drag torque as
``u_i · max_rotor_torque``, so::

    S_x = S_y = 4 · arm · max_rotor_thrust / √2 = 2√2 · arm · T_max   (2.83 N·m for the SIH quad-X)
    S_z = 4 · max_rotor_torque                                        (0.40 N·m)

Assumptions: a symmetric quad-X with PX4's default (normalised) allocation, linear thrust
(``THR_MDL_FAC = 0``, as in SIH), small attitude errors (``e_q ≈ −e_R``; ``2 sin(θ/2)`` vs
``sin θ`` beyond), ``MC_*RATE_K = 1``. What PX4 cannot express is lost in attitude mode: the
feed-forward ``Ω_c`` (PX4 adds only a yaw rate), the gyroscopic and ``J Ω̇_d`` terms and the
torque-disturbance compensation ``−d̂_τ``; PX4's own rate integrator (left at its value in
attitude mode) takes over the last one. In rates mode the bridge sends the torque-equivalent
rate ``Ω_sp = Ω̂ + τ / (S ∘ P_rate)`` (``setpoints.py``), which makes PX4's rate P loop
reproduce the controller's full torque, so there ``I`` and ``D`` are set to 0 (an integrator
would fight the ESO's ``d̂_τ``) and a clamped ``P_rate`` changes nothing but the fast gyro
damping. Example, SIH with k_R = (4, 4, 2), k_Ω = (0.8, 0.8, 0.5) (``gains.DEFAULT_GAINS`` when
this was written): MC_ROLL_P = MC_PITCH_P = 5.0, MC_YAW_P = 4.0, MC_ROLLRATE_P = 0.283,
MC_YAWRATE_P = 0.6 (1.25 clamped), next to PX4's stock 6.5 / 2.8 / 0.15 / 0.2.

PX4's ranges by construction (:func:`mc_gain_bounds`): the MC_* ranges of ``px4.PARAMS``
pulled back through the mapping give per-axis bounds on the gains, ``k_Ω ∈ S ∘ [P_rate,lo,
P_rate,hi]`` and, in attitude mode, ``k_R ≤ P_att,hi ∘ k_Ω`` (``k_R/k_Ω ≤ MC_*_P``'s max).
:func:`mc_gains` maps gains inside them to values inside PX4's ranges; gains outside
are first put on the nearest bound (:meth:`McGainBounds.project`) and each one is reported
(logged, ``FlightLog.info["mc_clamped"]``) with what it does: in rates mode the companion's
torque is unchanged (the rate setpoint divides by the confirmed ``P_rate``), only PX4's own
gyro damping on that axis is the bound instead of ``k_Ω``; in attitude mode PX4 flies the
projected gains. For the SIH quad-X: k_Ω,x ∈ [0.028, 1.41], k_Ω,y ∈ [0.028, 1.70],
k_Ω,z ∈ (0, 0.24] N·m·s/rad (training's default bounds allow up to 2.0 on every axis).

Parameters each mode depends on (:func:`mode_params`), owned by the bridge like the gains
(read, originals on disk, set, confirmed, restored): in rates mode ``MC_YAW_TQ_CUTOFF = 0``
(PX4 low-passes the rate controller's yaw torque output at 2 Hz by default, in every mode:
``MulticopterRateControl::Run``, v1.16.0 line 223; behind the companion's yaw loop that 80 ms
lag made the yaw rate oscillate at 1.25 Hz on PX4 SITL with the motors saturated in 62-69 %
of the samples; with 0 it was 4-10 %) and ``MC_BAT_SCALE_EN = 0`` (battery scaling would
rescale the torque and thrust the setpoint was computed for). In attitude mode PX4 closes
the yaw loop itself and keeps its filter.

Thrust: ``u = f / (4 · max_rotor_thrust)`` (PX4's collective thrust 0..1; hover 9.81/20 = 0.49
for SIH, which DESIGN §8 measured to within 2 %).
"""
from __future__ import annotations

import collections
import itertools
import json
import logging
import math
import os
import struct
import tempfile
import threading
import time
import weakref
from typing import Dict, Optional, Union

import numpy as np

from . import px4
from .link import M, LinkError, LinkTimeout, MavLink
from .param_pacing import BURST_S, QUIET_S, PacingStalled, WritePacer
from .vehicle_identity import VehicleIdentity, identify

log = logging.getLogger(__name__)

ATT_P = ("MC_ROLL_P", "MC_PITCH_P", "MC_YAW_P")
RATE_P = ("MC_ROLLRATE_P", "MC_PITCHRATE_P", "MC_YAWRATE_P")
RATE_I = ("MC_ROLLRATE_I", "MC_PITCHRATE_I", "MC_YAWRATE_I")
RATE_D = ("MC_ROLLRATE_D", "MC_PITCHRATE_D", "MC_YAWRATE_D")
RATE_FF = ("MC_ROLLRATE_FF", "MC_PITCHRATE_FF", "MC_YAWRATE_FF")
RATE_K = ("MC_ROLLRATE_K", "MC_PITCHRATE_K", "MC_YAWRATE_K")


class ParamError(RuntimeError):
    pass


def torque_scale(vehicle) -> np.ndarray:
    """``S`` (3,) N·m per unit of PX4's normalised torque (roll, pitch, yaw), see the module docstring."""
    s = 2.0 * math.sqrt(2.0) * vehicle.arm * vehicle.max_rotor_thrust
    return np.array([s, s, 4.0 * vehicle.max_rotor_torque])


def thrust_to_normalised(f: float, vehicle) -> float:
    """Collective thrust ``f`` (N) -> PX4's normalised thrust in [0, 1]."""
    return min(max(float(f) / (4.0 * vehicle.max_rotor_thrust), 0.0), 1.0)


def normalised_to_thrust(u: float, vehicle) -> float:
    return float(u) * 4.0 * vehicle.max_rotor_thrust


# what each setpoint mode needs PX4 to hold besides the gains (module docstring)
MODE_PARAMS = {"rates": {"MC_YAW_TQ_CUTOFF": 0.0, "MC_BAT_SCALE_EN": 0.0}, "attitude": {}}
_AXES = ("x", "y", "z")


def mode_params(mode: str) -> Dict[str, float]:
    """PX4 parameters the setpoint ``mode`` depends on, with the values the bridge sets."""
    if mode not in MODE_PARAMS:
        raise ValueError(f"mode must be one of {sorted(MODE_PARAMS)}, got {mode!r}")
    return dict(MODE_PARAMS[mode])


class McGainBounds:
    """Per-axis bounds on ``k_R`` and ``k_Ω`` (3,) inside which :func:`mc_gains` gives MC_*
    values inside PX4's ranges; ``kR_per_kW_hi`` (attitude mode) bounds ``k_R / k_Ω``."""

    def __init__(self, kW_lo, kW_hi, kR_per_kW_hi=None):
        self.kW_lo, self.kW_hi = np.asarray(kW_lo, dtype=np.float64), np.asarray(kW_hi, dtype=np.float64)
        self.kR_per_kW_hi = None if kR_per_kW_hi is None else np.asarray(kR_per_kW_hi, dtype=np.float64)

    def kR_hi(self, kW) -> np.ndarray:
        """Largest ``k_R`` per axis for this ``k_Ω`` (inf in rates mode)."""
        if self.kR_per_kW_hi is None:
            return np.full(3, np.inf)
        return self.kR_per_kW_hi * np.asarray(kW, dtype=np.float64)

    def project(self, kR, kW) -> tuple:
        """``(k_R, k_Ω, notes)``: the gains put on the nearest bound per axis (k_Ω first,
        then k_R for that k_Ω), and one note per gain that moved."""
        kR, kW = np.asarray(kR, dtype=np.float64).copy(), np.asarray(kW, dtype=np.float64).copy()
        notes = []
        for i, a in enumerate(_AXES):
            w = min(max(kW[i], self.kW_lo[i]), self.kW_hi[i])
            if not math.isclose(w, kW[i], rel_tol=1e-9, abs_tol=1e-12):
                notes.append(f"k_Ω,{a} {kW[i]:.4g} outside [{self.kW_lo[i]:.4g}, {self.kW_hi[i]:.4g}] -> {w:.4g}")
                kW[i] = w
        hi = self.kR_hi(kW)
        for i, a in enumerate(_AXES):
            r = min(max(kR[i], 0.0), hi[i])
            if not math.isclose(r, kR[i], rel_tol=1e-9, abs_tol=1e-12):
                notes.append(f"k_R,{a} {kR[i]:.4g} outside [0, {hi[i]:.4g}] -> {r:.4g}")
                kR[i] = r
        return kR, kW, notes


def mc_gain_bounds(vehicle, mode: str = "rates") -> McGainBounds:
    """The gains for which every MC_* value :func:`mc_gains` sets lies in PX4's range
    (``px4.PARAMS``): ``k_Ω ∈ S ∘ [MC_*RATE_P lo, hi]`` and, in attitude mode,
    ``k_R ≤ MC_*_P hi ∘ k_Ω``. A lower bound of 0 is kept as 0 (``k_Ω > 0`` is required anyway)."""
    if mode not in ("attitude", "rates"):
        raise ValueError(f"mode must be 'attitude' or 'rates', got {mode!r}")
    S = torque_scale(vehicle)
    lo = np.array([px4.PARAMS[n].lo or 0.0 for n in RATE_P]) * S
    hi = np.array([np.inf if px4.PARAMS[n].hi is None else px4.PARAMS[n].hi for n in RATE_P]) * S
    ratio = None
    if mode == "attitude":
        ratio = np.array([np.inf if px4.PARAMS[n].hi is None else px4.PARAMS[n].hi for n in ATT_P])
    return McGainBounds(lo, hi, ratio)


def mc_gains(kR, kW, vehicle, mode: str = "rates") -> tuple:
    """MC_* values for controller gains ``k_R`` (N·m/rad) and ``k_Ω`` (N·m/(rad/s)), each (3,)
    body FRD, and ``"NAME wanted -> set"`` for each value the gains asked for outside PX4's
    range (the gains are projected into :func:`mc_gain_bounds` first, so every value set is
    inside PX4's range by construction).

    ``mode`` "attitude": attitude P and rate P (I, D, FF left as they are);
    "rates": rate P with I = D = FF = 0 (see the module docstring). K = 1 in both."""
    if mode not in ("attitude", "rates"):
        raise ValueError(f"mode must be 'attitude' or 'rates', got {mode!r}")
    kR, kW = np.asarray(kR, dtype=np.float64).reshape(3), np.asarray(kW, dtype=np.float64).reshape(3)
    if not (np.all(np.isfinite(kR)) and np.all(np.isfinite(kW)) and np.all(kW > 0) and np.all(kR >= 0)):
        raise ValueError(f"gains must be finite with k_R >= 0 and k_Ω > 0, got k_R={kR.tolist()} k_Ω={kW.tolist()}")
    kRp, kWp, _ = mc_gain_bounds(vehicle, mode).project(kR, kW)  # in PX4's ranges by construction
    wanted, out = _mc_raw(kR, kW, vehicle, mode), _mc_raw(kRp, kWp, vehicle, mode)
    clamped = []
    for name, v in out.items():
        out[name] = px4.PARAMS[name].clamp(v)  # round-off only: the projection put v in range
        if not math.isclose(out[name], wanted[name], rel_tol=1e-9, abs_tol=1e-12):
            clamped.append(f"{name} {wanted[name]:.4g} -> {out[name]:.4g}")
    return out, clamped


def _mc_raw(kR, kW, vehicle, mode: str) -> dict:
    raw = dict(zip(RATE_P, kW / torque_scale(vehicle)))
    raw.update(dict.fromkeys(RATE_K, 1.0))
    if mode == "attitude":
        raw.update(dict(zip(ATT_P, kR / kW)))
    else:
        raw.update(dict.fromkeys(RATE_I + RATE_D + RATE_FF, 0.0))
    return raw


def _f32(v: float) -> float:
    return struct.unpack("<f", struct.pack("<f", float(v)))[0]


def _equal(got: float, want: float) -> bool:
    """Whether PX4 holds ``want``: equal as the float32 PX4 stores (integers exactly)."""
    return _f32(got) == _f32(want)


# Every parameter the bridge may change, and so the only ones an originals file may name:
# the MC_* gains :func:`mc_gains` maps to (either mode) and what each mode depends on
# (:func:`mode_params`). ``ParamClient.set`` refuses any other name, and so do the
# originals files (``read_originals``, ``python -m px4_bridge.restore``).
OWNED = frozenset(ATT_P + RATE_P + RATE_I + RATE_D + RATE_FF + RATE_K + px4.MOCAP_PARAMS) | frozenset(
    n for values in MODE_PARAMS.values() for n in values)
assert OWNED <= set(px4.PARAMS), sorted(OWNED - set(px4.PARAMS))


class OriginalsRefused(ParamError, ValueError):
    """An originals file (or a value) the bridge must not apply: written for another vehicle,
    naming parameters the bridge does not own, or holding values PX4 would not take; the
    message is one line naming the file and what is wrong."""


def value_problem(name: str, value) -> Optional[str]:
    """Why ``value`` may not be written to ``name`` (None: it may): not a parameter the
    bridge owns (:data:`OWNED`), not a finite number, outside PX4's range (``px4.PARAMS``),
    or not an integer for an integer parameter."""
    if name not in OWNED:
        return f"{name} is not a parameter the bridge owns"
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)) \
            or not math.isfinite(float(value)):
        return f"{name} must be a finite number, got {value!r}"
    spec, v = px4.PARAMS[name], float(value)
    if (spec.lo is not None and v < spec.lo) or (spec.hi is not None and v > spec.hi):
        lo = "-inf" if spec.lo is None else f"{spec.lo:g}"
        hi = "inf" if spec.hi is None else f"{spec.hi:g}"
        return f"{name}={v:g} is outside PX4's range [{lo}, {hi}]"
    if spec.is_int and v != round(v):
        return f"{name}={v:g} must be an integer"
    return None


ORIGINALS_FORMAT = "px4-bridge-originals/2"
READABLE_FORMATS = ("px4-bridge-originals/1", ORIGINALS_FORMAT)  # /1: no autopilot type or uid recorded
_STORE_IDS = itertools.count()


class OriginalsStore:
    """The original values of the parameters changed on one vehicle, mirrored to ``path``.

    The file (JSON, written atomically: temporary file, fsync, rename) holds ``format``,
    ``url``, the vehicle's identity (``system``, ``component``, ``autopilot``,
    ``vehicle_type``, ``uid``: ``vehicle_identity.VehicleIdentity``), ``pid``, ``time`` and
    ``params`` {name: value}; it exists exactly while some parameter may be changed and is
    not confirmed back. An existing file at an explicit ``path`` is loaded on creation (a
    previous session that did not finish): it must pass :func:`read_originals` and every
    value PX4's range (else :class:`OriginalsRefused`), and its values stay the originals,
    but only once :meth:`check` found the connected vehicle to be the one it was written
    for. ``path`` None: a fresh file name in the temporary folder.

    ``pacer``: the ``param_pacing.WritePacer`` every ``ParamClient`` on this store shares
    (one vehicle, one autosave schedule), made by the first client. ``force`` (``python -m
    px4_bridge.restore --force``): values outside PX4's ranges and an identity that does not
    match are warned about instead of refused. Thread-safe."""

    def __init__(self, path: Optional[str] = None, force: bool = False):
        if path is None:  # a fresh name: a default store never takes another session's file for its own
            path = os.path.join(tempfile.gettempdir(), f"px4_bridge-originals-{os.getpid()}-{next(_STORE_IDS)}-"
                                f"{int(time.time() * 1e3)}.json")
        self.path = os.path.abspath(path)
        self.url: Optional[str] = None
        self.identity: Optional[VehicleIdentity] = None   # the vehicle the originals were read from
        self.values: Dict[str, float] = {}
        self.loaded = False                               # the values came from an existing file
        self.refused: Optional[str] = None                # why this store refuses the connected vehicle
        self.pacer = None
        self._checked = None                              # (weakref to the link, system, component) checked
        self.force = bool(force)
        self._lock = threading.RLock()
        if os.path.exists(self.path):
            data = read_originals(self.path)
            bad = [p for p in (value_problem(k, v) for k, v in sorted(data["params"].items())) if p]
            if bad and force:
                log.warning("%s: %s; applying it anyway (--force)", self.path, "; ".join(bad))
            elif bad:
                raise OriginalsRefused(f"{self.path}: {'; '.join(bad)}; nothing was changed (python -m "
                                       f"px4_bridge.restore --force {self.path} applies the values anyway)")
            self.values, self.url, self.loaded = dict(data["params"]), data.get("url"), True
            self.identity = VehicleIdentity.from_dict(data)
            if self.values:
                log.warning("px4: %s holds the originals of %d parameter(s) a previous session left changed on %s "
                            "(%s); once the vehicle is checked to be that one, they are kept as the originals and "
                            "restored at the end", self.path, len(self.values), self.identity.describe(),
                            ", ".join(sorted(self.values)))

    def __contains__(self, name) -> bool:
        return name in self.values

    def __len__(self) -> int:
        return len(self.values)

    def snapshot(self) -> Dict[str, float]:
        with self._lock:
            return dict(self.values)

    def checked(self, link) -> bool:
        c = self._checked
        return c is not None and c[0]() is link and c[1:] == (link.target_system, link.target_component)

    def check(self, connected: VehicleIdentity, link=None, force: Optional[bool] = None):
        """Raise :class:`OriginalsRefused` unless the originals held were recorded on
        ``connected`` (nothing held or recorded yet: nothing to check). A refusal empties
        the store in memory only (nothing of it is ever written to this vehicle) and keeps
        the file for the vehicle it belongs to; ``force`` (default: the store's) logs a
        warning and goes on."""
        force = self.force if force is None else force
        with self._lock:
            if self.refused is not None:
                raise OriginalsRefused(self.refused)
            rec = self.identity
            if self.values and rec is not None and not rec.matches(connected):
                msg = f"{self.path} was written for {rec.describe()}, but the autopilot connected is " \
                      f"{connected.describe()}"
                if not force:
                    self.refused = (f"{msg}; nothing was changed and the file is kept (python -m px4_bridge.restore "
                                    f"--force {self.path} applies it to this one)")
                    self.values = {}
                    raise OriginalsRefused(self.refused)
                log.warning("%s; applying it anyway (--force)", msg)
            elif self.values and rec is None:
                if not force:
                    self.refused = (f"{self.path} records no vehicle identity; nothing was changed and the file is "
                                    f"kept (python -m px4_bridge.restore --force {self.path} applies it)")
                    self.values = {}
                    raise OriginalsRefused(self.refused)
                log.warning("%s records no vehicle identity; applying it anyway (--force)", self.path)
            if link is not None:
                self._checked = (weakref.ref(link), link.target_system, link.target_component)

    def remember(self, name: str, value: float, identity: Optional[VehicleIdentity] = None,
                 url: Optional[str] = None):
        """Record ``name``'s original (unless one is recorded) and write the file; returns
        only once the file is on disk."""
        self.remember_many({name: value}, identity, url)

    def remember_many(self, values: Dict[str, float], identity: Optional[VehicleIdentity] = None,
                      url: Optional[str] = None):
        """:meth:`remember` for several names, one file write. ``identity`` / ``url``: the
        vehicle they were read from (recorded with the first originals)."""
        with self._lock:
            if self.refused is not None:
                raise OriginalsRefused(self.refused)
            new = {k: float(v) for k, v in values.items() if k not in self.values}
            if not new:
                return
            first = not self.values
            if self.identity is None and identity is not None:
                self.identity, self.url = identity, url
            self.values.update(new)
            self._write()
        if first:
            log.info("px4: originals of the parameters changed are kept in %s (after a crash: python -m "
                     "px4_bridge.restore %s)", self.path, self.path)

    def forget(self, name: str):
        with self._lock:
            if self.values.pop(name, None) is not None:
                self._write()

    def _write(self):
        if not self.values:
            try:
                os.unlink(self.path)
            except FileNotFoundError:
                pass
            return
        folder = os.path.dirname(self.path)
        os.makedirs(folder, exist_ok=True)
        ident = (self.identity or VehicleIdentity()).to_dict()
        data = {"format": ORIGINALS_FORMAT, "url": self.url, **ident, "pid": os.getpid(), "time": time.time(),
                "params": self.values}
        fd, tmp = tempfile.mkstemp(dir=folder, prefix=".tmp-originals-", suffix=".json")
        try:
            with os.fdopen(fd, "w") as f:
                json.dump(data, f, indent=1, sort_keys=True)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, self.path)
        except BaseException:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise


def read_originals(path: str) -> dict:
    """Read and check an originals file: its format, ``params`` mapping only names the bridge
    owns (:data:`OWNED`) to finite numbers, identity fields of the right types. Raises
    :class:`OriginalsRefused` (a ``ValueError``) naming the file on any problem. PX4's ranges
    are checked by the caller (:func:`value_problem`)."""
    try:
        with open(path) as f:
            data = json.load(f)
    except (OSError, ValueError) as e:
        raise OriginalsRefused(f"{path}: not a readable originals file ({e})") from None
    if not isinstance(data, dict) or data.get("format") not in READABLE_FORMATS:
        raise OriginalsRefused(f"{path}: not a {ORIGINALS_FORMAT} file")
    params = data.get("params")
    if not isinstance(params, dict) or not all(isinstance(k, str) and isinstance(v, (int, float))
                                               and not isinstance(v, bool) and math.isfinite(v)
                                               for k, v in params.items()):
        raise OriginalsRefused(f"{path}: params must map names to finite numbers")
    foreign = sorted(k for k in params if k not in OWNED)
    if foreign:
        raise OriginalsRefused(f"{path}: names parameters the bridge does not own: {', '.join(foreign)}; nothing was "
                               f"changed (the bridge only ever changes {', '.join(sorted(OWNED))})")
    try:
        VehicleIdentity.from_dict(data)
    except ValueError as e:
        raise OriginalsRefused(f"{path}: {e}") from None
    return data


class ParamClient:
    """Set/get PX4 parameters over ``link`` (module docstring). Thread-safe.

    ``originals``: an :class:`OriginalsStore`, a file path for one, or None (a store in the
    temporary folder); a store loaded from a file that was written for another vehicle is
    refused here (:class:`OriginalsRefused`, before anything is sent). ``original`` is a
    snapshot of the values waiting to be restored.

    Every PARAM_SET goes out through the store's ``param_pacing.WritePacer`` (bursts of
    ``burst_s`` at most, ``quiet_s`` from one burst's first write to the next write: PX4's
    autosave runs 0.3-2 s after a change and must not meet a write; see ``param_pacing``),
    on ``clock`` (``now()`` in vehicle s; default the link's clock, i.e. the bridge's
    ``time_scale``); ``pacer`` gives one explicitly. The first client of a store makes its
    pacer. Reads are only rate-limited (``rate_hz``), like every message."""

    def __init__(self, link: MavLink, *, rate_hz: float = 20.0, timeout: float = 0.5, retries: int = 5,
                 originals: Union[OriginalsStore, str, None] = None, clock=None, burst_s: float = BURST_S,
                 quiet_s: float = QUIET_S, pacer: Optional[WritePacer] = None):
        if not rate_hz > 0:
            raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
        if not timeout > 0 or isinstance(retries, bool) or not isinstance(retries, int) or retries < 0:
            raise ValueError(f"timeout must be > 0 s and retries an integer >= 0, got {timeout}, {retries!r}")
        self.link, self.period, self.timeout, self.retries = link, 1.0 / rate_hz, timeout, retries
        self.store = originals if isinstance(originals, OriginalsStore) else OriginalsStore(originals)
        if pacer is None:
            with self.store._lock:
                if self.store.pacer is None:
                    self.store.pacer = WritePacer(clock or link.clock, burst_s, quiet_s, sleep=link.clock.sleep)
                pacer = self.store.pacer
        self.pacer = pacer
        self.current: Dict[str, float] = {}   # what the vehicle last said it holds (cleared by an unconfirmed write)
        self.not_restored: Dict[str, tuple] = {}  # after restore(): name -> (vehicle's value or None, original)
        self.identity: Optional[VehicleIdentity] = None
        self._asked_uid = False
        self.sent = self.resent = self.skipped = 0
        self._lock = threading.RLock()
        self._last_send = -math.inf
        self._rtts = collections.deque(maxlen=8)  # s, round trips of the last answered requests (bridge clock)
        if link.target_system is not None:
            self._check_vehicle()

    @property
    def original(self) -> Dict[str, float]:
        return self.store.snapshot()

    # -- the vehicle ---------------------------------------------------------------------------
    def _identity(self, want_uid: bool) -> VehicleIdentity:
        if self.identity is None or (want_uid and not self._asked_uid):
            self.identity = identify(self.link, want_uid=want_uid, timeout=self.timeout)
            self._asked_uid |= want_uid
        return self.identity

    def _check_vehicle(self):
        """Refuse (:class:`OriginalsRefused`) a store whose originals belong to another vehicle."""
        store = self.store
        if store.checked(self.link) or (not len(store) and store.refused is None):
            return
        rec = store.identity
        store.check(self._identity(want_uid=rec is not None and rec.uid is not None), self.link)

    def wait_disarmed(self, timeout: float = 30.0) -> None:
        """Block until a HEARTBEAT that arrived after this call says disarmed (its base_mode's
        MAV_MODE_FLAG_SAFETY_ARMED clear; an acked DISARM alone is not enough); raises
        ``link.LinkTimeout`` after ``timeout`` vehicle s. (After a write made while armed, the
        pacer itself keeps the quiet gap before the first write once disarmed: a board that
        saves to flash saves then.)"""
        link = self.link
        with link._cv:
            n0 = link.counts.get("HEARTBEAT", 0)

        def disarmed():
            hb = link._last.get("HEARTBEAT")
            return link.counts.get("HEARTBEAT", 0) > n0 and hb is not None and \
                not hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
        link.wait_for(disarmed, timeout, "a HEARTBEAT saying disarmed")

    # -- messages ------------------------------------------------------------------------------
    def _pace(self):
        clock = self.link.clock
        clock.sleep(self._last_send + self.period - clock.now())
        self._last_send = clock.now()

    def _wait_value(self, name: str, seq0: int) -> Optional[float]:
        def got():
            e = self.link.params.get(name)
            return e if e is not None and e[2] > seq0 else None
        try:
            v = self.link.wait_for(got, self.timeout, f"PARAM_VALUE {name}")[0]
        except LinkTimeout:
            return None
        self._rtts.append(self.link.clock.now() - self._last_send)
        return v

    def _read_once(self, name: str) -> tuple:
        """One PARAM_REQUEST_READ: ``(value or None, whether anything at all came from the
        vehicle meanwhile)``."""
        self._pace()
        seq0 = self.link._seq
        self.link.send("param_request_read", self.link.target_system, self.link.target_component, name.encode(), -1)
        v = self._wait_value(name, seq0)
        if v is not None:
            self.current[name] = v
        return v, v is not None or self.link._seq != seq0

    def get(self, name: str) -> float:
        """Read ``name`` (PARAM_REQUEST_READ, retried); raises :class:`ParamError`."""
        with self._lock:
            for _ in range(self.retries + 1):
                v, _ = self._read_once(name)
                if v is not None:
                    return v
            raise ParamError(f"no PARAM_VALUE for {name} after {self.retries + 1} requests")

    @staticmethod
    def _wire(name: str, value: float) -> tuple:
        spec = px4.PARAMS.get(name)
        is_int = spec is not None and spec.is_int
        return is_int, (float(round(value)) if is_int else _f32(value))

    def _send_set(self, name: str, want: float, is_int: bool) -> int:
        """One PARAM_SET, when the pacer lets it go; returns the link's message count before it."""
        self._pace()
        try:
            self.pacer.before_write(armed=bool(self.link.armed), lead=max(self._rtts, default=0.0))
        except PacingStalled as e:
            raise ParamError(f"{name} not sent: {e}") from None
        seq0 = self.link._seq
        if is_int:
            wire, ptype = struct.unpack("<f", struct.pack("<i", int(want)))[0], M.MAV_PARAM_TYPE_INT32
        else:
            wire, ptype = want, M.MAV_PARAM_TYPE_REAL32
        self.link.send("param_set", self.link.target_system, self.link.target_component, name.encode(), wire, ptype)
        self._last_send = self.link.clock.now()
        self.sent += 1
        return seq0

    # -- setting ---------------------------------------------------------------------------------
    def set(self, name: str, value: float) -> float:
        """Set ``name`` and return the confirmed value (see :meth:`set_many`)."""
        return self.set_many({name: value})[name]

    def set_many(self, values: Dict[str, float]) -> Dict[str, float]:
        """Set each parameter and return the confirmed values. Only names the bridge owns
        (:data:`OWNED`), finite and inside PX4's range (else :class:`ParamError`, nothing
        sent). Every value not known is read first; a value PX4 already holds is not sent;
        the originals of the others are on disk before the first PARAM_SET; then the writes,
        each confirmed (PARAM_VALUE, resent on a timeout or a mismatch), in bursts."""
        wants = {}
        for name, value in values.items():
            problem = value_problem(name, value)
            if problem:
                raise ParamError(f"not set: {problem}")
            wants[name] = self._wire(name, float(value))
        with self._lock:
            self._check_vehicle()
            held = {n: self.current[n] if n in self.current else self.get(n) for n in wants}
            todo = [n for n in wants if not _equal(held[n], wants[n][1])]
            for n in wants:
                if n not in todo:
                    self.skipped += 1
                    log.debug("PARAM %s already %g: not sent", n, wants[n][1])
            if todo:
                ident = self._identity(want_uid=True) if self.store.identity is None else None
                self.store.remember_many({n: held[n] for n in todo}, ident, self.link.url)  # on disk first
            return {n: self._write(n, wants[n][1], wants[n][0]) if n in todo else held[n] for n in wants}

    def _write(self, name: str, want: float, is_int: bool) -> float:
        self.current.pop(name, None)  # the PARAM_SET may reach the vehicle unconfirmed: unknown until it says
        for attempt in range(self.retries + 1):
            seq0 = self._send_set(name, want, is_int)
            self.resent += attempt > 0
            got = self._wait_value(name, seq0)
            if got is not None:
                self.current[name] = got
                if _equal(got, want):
                    return got
            log.debug("PARAM_SET %s=%g: %s (try %d)", name, want,
                      "no answer" if got is None else f"vehicle has {got:g}", attempt + 1)
        raise ParamError(f"could not set {name} to {want:g}: not confirmed after {self.retries + 1} tries")

    # -- restoring -------------------------------------------------------------------------------
    def restore(self) -> list:
        """Give the vehicle back every remembered original; returns the names that are not
        back (each logged with the vehicle's value and the original, and kept in the file).

        Nothing the bridge believes is trusted (a PARAM_SET whose PARAM_VALUE was lost may
        have changed the vehicle): each parameter is read (PARAM_REQUEST_READ), written back
        where the vehicle's value differs from the original (paced, as every write), and read
        again, until the read-back equals the original as PX4 stores it (float32); only then
        is it forgotten (the file goes with the last one). ``retries`` + 1 writes per
        parameter at most; a read that gets nothing at all from the vehicle (no message of
        any type within ``timeout``) ends it. (It does not wait for the quiet gap after its
        last burst: this bridge's next write waits for it anyway; :meth:`settle` before handing
        the vehicle to another tool.)"""
        with self._lock:
            originals = self.store.snapshot()
            if not originals:
                self.not_restored = {}
                return []
            try:
                self._check_vehicle()
            except OriginalsRefused as e:
                log.error("px4: %s", e)
                self.not_restored = {n: (None, v) for n, v in originals.items()}
                return sorted(originals)
            wants = {n: self._wire(n, v) for n, v in originals.items()}
            pending, seen, v0, done, dead = set(originals), {}, {}, [], None
            try:
                for attempt in range(self.retries + 2):
                    for name in sorted(pending):
                        v, alive = self._read_once(name)
                        if not alive:
                            dead = f"nothing came from the vehicle for {self.timeout:g} s"
                            break
                        if v is None:
                            continue
                        seen[name] = v
                        if _equal(v, wants[name][1]):
                            pending.discard(name)
                            self.store.forget(name)
                            if attempt:
                                done.append(f"{name}={wants[name][1]:g} (was {v0[name]:g})" if name in v0
                                            else f"{name}={wants[name][1]:g}")
                    if attempt == 0:
                        v0 = dict(seen)
                    if dead or not pending or attempt == self.retries + 1:
                        break
                    for name in sorted(pending):
                        if name in seen:  # known to differ; unknown ones are read again first
                            seq0 = self._send_set(name, wants[name][1], wants[name][0])
                            got = self._wait_value(name, seq0)
                            if got is not None:
                                self.current[name] = got
            except (ParamError, LinkError, OSError) as e:
                dead = str(e)
            self.not_restored = {n: (seen.get(n), originals[n]) for n in pending}
        if done:
            log.info("px4: parameters restored (read back): %s", ", ".join(done))
        for name in sorted(pending):
            got = seen.get(name)
            log.error("px4: %s NOT back: the vehicle has %s, its original is %g", name,
                      "an unknown value (no answer)" if got is None else f"{got:g}", originals[name])
        if pending:
            log.error("px4: %d parameter(s) NOT restored%s; their originals are in %s (python -m px4_bridge.restore "
                      "%s)", len(pending), f" ({dead})" if dead else "", self.store.path, self.store.path)
        else:
            log.info("px4: every changed parameter is back to its original (read back from the vehicle)")
        return sorted(pending)

    def settle(self):
        """Wait (bounded) until the quiet gap after the last burst has passed, so that whatever
        writes next (another tool, a next session) cannot meet the save it started."""
        try:
            self.pacer.settle()
        except PacingStalled as e:
            log.warning("px4: %s", e)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.restore()
        self.settle()


class GainStreamer:
    """Keeps PX4's MC_* gains following a changing target (a policy's k_R, k_Ω) from a thread.

    ``update(kR, kW)`` is cheap (called at the policy's 20 Hz); the thread sends only the
    parameters whose mapped value moved by more than ``deadband`` (relative), through the
    confirming, rate-limited, paced :class:`ParamClient`, so PX4 lags the policy by the time a
    confirmed set takes (≈ 6 parameters / ``rate_hz`` within one burst) and, when the last
    burst is younger than ``quiet_s`` (2.5 s: PX4's autosave, ``param_pacing``), by up to that
    gap: PX4 follows a policy at most one burst per 2.5 s.
    """

    def __init__(self, client: ParamClient, vehicle, mode: str, deadband: float = 0.05):
        self.client, self.vehicle, self.mode, self.deadband = client, vehicle, mode, deadband
        self._target = None
        self._cv = threading.Condition()
        self._stop = False
        self._thread = threading.Thread(target=self._run, name="gain-streamer", daemon=True)
        self.updates = 0
        self.errors = []

    def start(self) -> "GainStreamer":
        self._thread.start()
        return self

    def update(self, kR, kW):
        with self._cv:
            self._target = (np.array(kR, dtype=np.float64), np.array(kW, dtype=np.float64))
            self._cv.notify()

    def _run(self):
        while True:
            with self._cv:
                while self._target is None and not self._stop:
                    self._cv.wait(0.2)
                if self._stop:
                    return
                kR, kW = self._target
                self._target = None
            want, _ = mc_gains(kR, kW, self.vehicle, self.mode)
            for name, v in want.items():
                if self._stop:  # a paced write may wait seconds: never write after stop() (restore follows)
                    return
                cur = self.client.current.get(name)
                if cur is not None and abs(v - cur) <= self.deadband * max(abs(cur), 1e-6):
                    continue
                try:
                    self.client.set(name, v)
                    self.updates += 1
                except (ParamError, OSError, RuntimeError) as e:
                    self.errors.append(str(e))
                    log.warning("gain streaming: %s", e)

    def stop(self):
        with self._cv:
            self._stop = True
            self._cv.notify()
        self._thread.join(timeout=5.0)

"""PX4 parameters: confirmed, rate-limited, restored; and the k_R, k_Ω -> MC_* mapping.

:class:`ParamClient` sets parameters the way MAVProxy does: one PARAM_SET at a time,
spaced by ``1 / rate_hz``, each confirmed by the PARAM_VALUE PX4 answers with (same name,
value equal to the float32 that was sent) and resent on a timeout or a mismatch. A value
PX4 already holds (read, or confirmed earlier) is not sent again. Before a parameter is
first changed its current value is read and remembered in an :class:`OriginalsStore`,
which writes it to a small JSON file *before* the PARAM_SET goes out (so a bridge killed
with -9 leaves the originals on disk: ``python -m px4_bridge.restore <file>`` writes them
back); :meth:`ParamClient.restore` writes every remembered value back (also on ``with``
exit), logs each one, and removes the file once nothing is left to restore. A store shared
by several clients (one per flight) keeps the *first* original of each name, so a flight
that starts while an earlier one's changes are still on the vehicle never takes those
changes for originals.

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

import itertools
import json
import logging
import math
import os
import struct
import tempfile
import threading
import time
from typing import Dict, Optional, Union

import numpy as np

from . import px4
from .link import M, LinkTimeout, MavLink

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


ORIGINALS_FORMAT = "px4-bridge-originals/1"
_STORE_IDS = itertools.count()


class OriginalsStore:
    """The original values of the parameters changed on one vehicle, mirrored to ``path``.

    The file (JSON, written atomically: temporary file, fsync, rename) holds ``format``,
    ``url``, ``system``/``component`` of the autopilot, ``pid`` and ``params`` {name: value};
    it exists exactly while some parameter is changed and not yet restored. An existing
    file at an explicit ``path`` is loaded on creation (a previous session that did not
    finish): its values stay the originals. ``path`` None: a fresh file name in the
    temporary folder. Thread-safe."""

    def __init__(self, path: Optional[str] = None):
        if path is None:  # a fresh name: a default store never takes another session's file for its own
            path = os.path.join(tempfile.gettempdir(), f"px4_bridge-originals-{os.getpid()}-{next(_STORE_IDS)}-"
                                f"{int(time.time() * 1e3)}.json")
        self.path = os.path.abspath(path)
        self.meta = {}
        self.values: Dict[str, float] = {}
        self._lock = threading.RLock()
        if os.path.exists(self.path):
            data = read_originals(self.path)
            self.values, self.meta = dict(data["params"]), {k: data.get(k) for k in ("url", "system", "component")}
            if self.values:
                log.warning("px4: %s holds the originals of %d parameter(s) a previous session left changed (%s); "
                            "they are kept as the originals and restored at the end", self.path, len(self.values),
                            ", ".join(sorted(self.values)))

    def __contains__(self, name) -> bool:
        return name in self.values

    def __len__(self) -> int:
        return len(self.values)

    def snapshot(self) -> Dict[str, float]:
        with self._lock:
            return dict(self.values)

    def remember(self, name: str, value: float, link=None):
        """Record ``name``'s original (unless one is recorded) and write the file; returns
        only once the file is on disk."""
        with self._lock:
            if name in self.values:
                return
            self.values[name] = float(value)
            if link is not None and not self.meta.get("url"):
                self.meta = {"url": link.url, "system": link.target_system, "component": link.target_component}
            first = len(self.values) == 1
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
        data = {"format": ORIGINALS_FORMAT, "url": self.meta.get("url"), "system": self.meta.get("system"),
                "component": self.meta.get("component"), "pid": os.getpid(), "time": time.time(),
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
    """Read and check an originals file; ``ValueError`` naming the file on any problem."""
    try:
        with open(path) as f:
            data = json.load(f)
    except (OSError, ValueError) as e:
        raise ValueError(f"{path}: not a readable originals file ({e})") from None
    if not isinstance(data, dict) or data.get("format") != ORIGINALS_FORMAT:
        raise ValueError(f"{path}: not a {ORIGINALS_FORMAT} file")
    params = data.get("params")
    if not isinstance(params, dict) or not all(isinstance(k, str) and isinstance(v, (int, float))
                                               and not isinstance(v, bool) and math.isfinite(v)
                                               for k, v in params.items()):
        raise ValueError(f"{path}: params must map names to finite numbers")
    return data


class ParamClient:
    """Set/get PX4 parameters over ``link`` (module docstring). Thread-safe.

    ``originals``: an :class:`OriginalsStore`, a file path for one, or None (a store in the
    temporary folder). ``original`` is a snapshot of the values waiting to be restored."""

    def __init__(self, link: MavLink, *, rate_hz: float = 20.0, timeout: float = 0.5, retries: int = 5,
                 originals: Union[OriginalsStore, str, None] = None):
        if not rate_hz > 0:
            raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
        self.link, self.period, self.timeout, self.retries = link, 1.0 / rate_hz, timeout, retries
        self.store = originals if isinstance(originals, OriginalsStore) else OriginalsStore(originals)
        self.current: Dict[str, float] = {}
        self.sent = self.resent = self.skipped = 0
        self._lock = threading.RLock()
        self._last_send = -math.inf

    @property
    def original(self) -> Dict[str, float]:
        return self.store.snapshot()

    def _pace(self):
        clock = self.link.clock
        clock.sleep(self._last_send + self.period - clock.now())
        self._last_send = clock.now()

    def _wait_value(self, name: str, seq0: int) -> Optional[float]:
        def got():
            e = self.link.params.get(name)
            return e if e is not None and e[2] > seq0 else None
        try:
            return self.link.wait_for(got, self.timeout, f"PARAM_VALUE {name}")[0]
        except LinkTimeout:
            return None

    def get(self, name: str) -> float:
        """Read ``name`` (PARAM_REQUEST_READ, retried); raises :class:`ParamError`."""
        with self._lock:
            for _ in range(self.retries + 1):
                self._pace()
                seq0 = self.link._seq
                self.link.send("param_request_read", self.link.target_system, self.link.target_component,
                               name.encode(), -1)
                v = self._wait_value(name, seq0)
                if v is not None:
                    self.current[name] = v
                    return v
            raise ParamError(f"no PARAM_VALUE for {name} after {self.retries + 1} requests")

    @staticmethod
    def _wire(name: str, value: float) -> tuple:
        spec = px4.PARAMS.get(name)
        is_int = spec is not None and spec.is_int
        return is_int, (float(round(value)) if is_int else _f32(value))

    @staticmethod
    def _same(got: float, want: float) -> bool:
        return math.isclose(got, want, rel_tol=1e-6, abs_tol=1e-9)

    def set(self, name: str, value: float) -> float:
        """Set ``name`` and return the confirmed value. A value PX4 already holds is not sent;
        before the first change the original is read and stored (on disk) first."""
        is_int, want = self._wire(name, value)
        with self._lock:
            held = self.current.get(name)
            if held is None:
                held = self.get(name)
            if self._same(held, want):
                self.skipped += 1
                log.debug("PARAM %s already %g: not sent", name, want)
                return held
            self.store.remember(name, held, self.link)  # on disk before the PARAM_SET (no-op if recorded)
            return self._write(name, want, is_int)

    def _write(self, name: str, want: float, is_int: bool) -> float:
        for attempt in range(self.retries + 1):
            self._pace()
            seq0 = self.link._seq
            if is_int:
                wire, ptype = struct.unpack("<f", struct.pack("<i", int(want)))[0], M.MAV_PARAM_TYPE_INT32
            else:
                wire, ptype = want, M.MAV_PARAM_TYPE_REAL32
            self.link.send("param_set", self.link.target_system, self.link.target_component, name.encode(),
                           wire, ptype)
            self.sent += 1
            self.resent += attempt > 0
            got = self._wait_value(name, seq0)
            if got is not None and self._same(got, want):
                self.current[name] = got
                return got
            log.debug("PARAM_SET %s=%g: %s (try %d)", name, want,
                      "no answer" if got is None else f"vehicle has {got:g}", attempt + 1)
        raise ParamError(f"could not set {name} to {want:g}: not confirmed after {self.retries + 1} tries")

    def set_many(self, values: Dict[str, float]) -> Dict[str, float]:
        return {k: self.set(k, v) for k, v in values.items()}

    def restore(self) -> list:
        """Write back every remembered original (each logged); returns the names that failed
        (logged too, with the file that still holds them)."""
        failed, done = [], []
        with self._lock:
            for name, v in sorted(self.store.snapshot().items()):
                is_int, want = self._wire(name, v)
                held = self.current.get(name)
                if held is not None and self._same(held, want):
                    self.store.forget(name)
                    continue
                if failed and self.link.estimate_age() > 1.0:  # the link is down: do not wait out every name
                    failed.append(name)
                    continue
                try:
                    self._write(name, want, is_int)
                    self.store.forget(name)
                    done.append(f"{name}={want:g}" + ("" if held is None else f" (was {held:g})"))
                except (ParamError, OSError, RuntimeError) as e:
                    log.error("could not restore %s to %g: %s", name, v, e)
                    failed.append(name)
        if done:
            log.info("px4: parameters restored: %s", ", ".join(done))
        if failed:
            log.error("px4: parameters NOT restored: %s; their originals are in %s (python -m px4_bridge.restore %s)",
                      ", ".join(failed), self.store.path, self.store.path)
        elif done:
            log.info("px4: every changed parameter is back to its original")
        return failed

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.restore()


class GainStreamer:
    """Keeps PX4's MC_* gains following a changing target (a policy's k_R, k_Ω) from a thread.

    ``update(kR, kW)`` is cheap (called at the policy's 20 Hz); the thread sends only the
    parameters whose mapped value moved by more than ``deadband`` (relative), through the
    confirming, rate-limited :class:`ParamClient`, so PX4 lags the policy by the time a
    confirmed set takes (≈ 6 parameters / ``rate_hz``).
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

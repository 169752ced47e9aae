"""The ``metatune_onboard`` PX4 module, emulated for the test peer (issue 23).

:class:`OnboardModule` is ``onboard_px4/src/metatune_onboard/MetatuneOnboard.cpp`` in Python,
one method per C++ method and in the same order inside a tick, so that the peer behaves as a
PX4 SITL built with the module: the states IDLE / READY / ENGAGED / FALLBACK / DIVERGED /
REFUSED and their transitions (``Run()``), the reference ring (``take_ref``, ``ref_at``: the
newest sample at most half a period ahead of now, none if older than ``REF_TIMEOUT_S``), the
pending gains applied at their time (``apply_pending_gains``), a policy's gains going stale,
the digest check, ``mt_stop``, the fall-backs (AUTO.LOITER, or AUTO.LAND when diverged or with
``land_on_fallback``), the setpoints normalised and clamped as PX4's, one ``mt_state`` per
tick. The maths is *not* re-written here: it is the C++ of ``metatune_torch.step_codegen``
(``mt_initial_f64`` / ``mt_step_f64``, the double-precision entry points a SITL build uses),
built by :class:`~metatune_torch.step_codegen.FlownStep` and called through ctypes.

What stands in for PX4's uORB:

* the module's input topic ``metatune_in`` (16 deep) is :meth:`OnboardModule.receive`'s
  queue; a 17th message waiting in it pushes out the oldest, as a queued uORB topic does;
* ``vehicle_local_position`` / ``vehicle_attitude`` / ``vehicle_angular_velocity`` are the
  peer's "EKF" estimate (:class:`Measured`), in float32 as those topics hold it (the attitude as
  a float32 quaternion, R computed from it as ``measure()`` does);
* ``vehicle_control_mode`` is :class:`ControlMode`, which the peer derives from its mode,
  arming and whoever published ``offboard_control_mode`` last;
* the module's publications are :class:`TickResult`: the offboard signal, the normalised
  thrust / torque setpoints (float32, clamped, body FRD), a DO_SET_MODE command, and the
  ``mt_state`` snapshot :meth:`OnboardModule.state_message` encodes.

Times are µs of PX4's boot clock (``hrt_absolute_time``), which on the peer is its vehicle
clock: the peer stamps its telemetry (ODOMETRY's ``time_usec`` included) with the same clock.
Frames and units: world NED, body FRD, SI (N, N·m, rad/s), as PX4 and ``layout.py``.
"""
from __future__ import annotations

import ctypes
import logging
import math
from collections import deque
from dataclasses import dataclass, field
from typing import NamedTuple, Optional

import numpy as np
import torch

from metatune_torch import layout as L
from metatune_torch.closed_loop import flight_modules
from metatune_torch.step_codegen import CONTROL, OBSERVE, FlownStep

from .. import onboard_protocol as proto
from .. import px4
from ..convert import R_to_quat
from ..onboard_build import ESTIMATE_TIMEOUT_S, REF_TIMEOUT_S, digest_of
from ..params import torque_scale

log = logging.getLogger(__name__)

RING = 64          # reference samples held (MetatuneOnboard.hpp)
PENDING = 4        # gain sets waiting for their time
IN_QUEUE = 16      # metatune_in's ORB_QUEUE_LENGTH (px4-v1.16.0-metatune-in.patch)
_P = ctypes.c_void_p


class Measured(NamedTuple):
    """PX4's estimate as the module reads it: published at ``t_us`` (µs, PX4 clock), position
    ``p`` (3,) m world NED, attitude ``R`` (3, 3) body FRD -> world NED, body rate ``W`` (3,)
    rad/s body FRD."""

    t_us: int
    p: np.ndarray
    R: np.ndarray
    W: np.ndarray


class ControlMode(NamedTuple):
    """The ``vehicle_control_mode`` flags the module reads."""

    armed: bool
    offboard_enabled: bool
    rates_enabled: bool
    allocation_enabled: bool = True


class Setpoint(NamedTuple):
    """``vehicle_thrust_setpoint`` / ``vehicle_torque_setpoint``, normalised as PX4's: collective
    thrust in [0, 1] along -b3 (PX4's ``xyz[2]`` is its negative), torque (3,) in [-1, 1] body
    FRD; both float32 values, as the topics hold them."""

    thrust: float
    torque: np.ndarray


class TickResult(NamedTuple):
    """What one tick published: its state, the setpoint (None: none published), whether it
    published ``offboard_control_mode`` (thrust_and_torque), and a DO_SET_MODE ``(main, sub)``
    (PX4 custom modes) it commanded, or None."""

    state: str
    setpoint: Optional[Setpoint]
    offboard: bool
    mode_command: Optional[tuple]


@dataclass
class _Pending:
    t: int = 0
    rx: int = 0           # µs, when PX4 received it
    seq: int = 0
    valid: bool = False
    stream: bool = False
    timeout: int = 0
    g: np.ndarray = field(default_factory=lambda: np.zeros(L.GAIN_DIM))


def measurement(est: Measured) -> np.ndarray:
    """``y`` (15,) as ``MetatuneOnboard::measure`` builds it from PX4's float32 topics: the
    position rounded to float32, R from the float32 quaternion (not renormalised, as PX4), the
    rate rounded to float32; computed in float64 (the SITL build's ``real``)."""
    y = np.empty(L.Y_DIM)
    y[L.Y_P] = np.asarray(est.p, dtype=np.float32)
    w, a, b, c = (float(v) for v in np.asarray(R_to_quat(est.R), dtype=np.float32))
    y[L.Y_R] = (w * w + a * a - b * b - c * c, 2 * (a * b - w * c), 2 * (a * c + w * b),
                2 * (a * b + w * c), w * w - a * a + b * b - c * c, 2 * (b * c - w * a),
                2 * (a * c - w * b), 2 * (b * c + w * a), w * w - a * a - b * b + c * c)
    y[L.Y_W] = np.asarray(est.W, dtype=np.float32)
    return y


def _small_int(v: float, hi: int) -> int:
    """The C++'s ``small_int``: ``(int)v`` inside [0, hi], else -1 (no undefined cast)."""
    return int(v) if (math.isfinite(v) and 0.0 <= v <= hi) else -1


def _digest_ok(d: float, digest: int) -> bool:
    # the C++'s range check before its cast: 24 bits
    return math.isfinite(d) and 0.0 <= d < 2.0 ** 24 and int(d) == digest


class _Step:
    """``mt_initial_f64`` / ``mt_step_f64`` of the artefact's generated step (own prototypes:
    the shared library's attributes are left as :class:`FlownStep` set them)."""

    def __init__(self, lib):
        self.initial = ctypes.CFUNCTYPE(None, _P, _P, _P)(("mt_initial_f64", lib))
        self.step = ctypes.CFUNCTYPE(ctypes.c_int, *([_P] * 6), ctypes.c_int, *([_P] * 4))(("mt_step_f64", lib))


def _ptr(a: np.ndarray, offset: int = 0) -> int:
    return a.ctypes.data + offset * a.itemsize


class OnboardModule:
    """MetatuneOnboard for the artefact ``art`` (module docstring). ``land_on_fallback``: the
    module's ``-l`` option (AUTO.LAND, not AUTO.LOITER, on a stale stream); ``digest``: the
    build's digest (None: ``onboard_build.digest_of(art)``, which traces the step once, seconds);
    ``step``: a built :class:`FlownStep` of the artefact's modules (None: ``FlownStep.of``)."""

    def __init__(self, art, *, land_on_fallback: bool = False, digest: Optional[int] = None,
                 step: Optional[FlownStep] = None):
        dt_us = round(art.dt * 1e6)
        if dt_us <= 0 or abs(dt_us - art.dt * 1e6) > 1e-6:
            raise ValueError(f"artefact dt must be a whole number of microseconds, got {art.dt} s")
        self.art, self.dt_us, self.land_on_fallback = art, dt_us, bool(land_on_fallback)
        if step is None:
            observer, controller, _ = flight_modules(art.vehicle, art.dt, art.eso, getattr(art, "loop", {}))
            step = FlownStep.of(observer, controller, torch.float64)
        self._c = _Step(step.lib)
        if digest is None:
            digest = digest_of(art)  # what a SITL (float64) build of this loop carries
        self.digest = int(digest)
        # metatune_onboard_config.h
        self.thrust_norm = 4.0 * art.vehicle.max_rotor_thrust
        self.torque_scale = np.asarray(torque_scale(art.vehicle), dtype=np.float64)
        self.ref_timeout_us = round(REF_TIMEOUT_S * 1e6)
        self.estimate_timeout_us = round(ESTIMATE_TIMEOUT_S * 1e6)
        self._in = deque(maxlen=IN_QUEUE)
        self.lost_in = 0           # messages pushed out of the full input queue
        self.refused = 0           # messages of another digest (the C++'s perf counter)
        self.late_ref = 0          # engaged ticks without a fresh sample
        self.events = []           # (µs, what): state changes, fall-backs, mode commands
        self._fallbacks = 0
        self._xh, self._u = np.zeros(L.XH_DIM), np.zeros(L.U_DIM)
        self._ring_t = [0] * RING  # PX4 µs of each ring slot's sample (0: empty)
        self._ring_r = np.zeros((RING, L.REF_DIM))
        self._pending = [_Pending() for _ in range(PENDING)]
        self._gains, self._gains_prev = np.zeros(L.GAIN_DIM), np.zeros(L.GAIN_DIM)
        self._gains_since, self._gains_timeout = 0, 0
        self.published: Optional[proto.ModuleState] = None  # the last tick's mt_state contents (float64)
        self.y = np.full(L.Y_DIM, np.nan)   # the measurement of the last tick
        self.state = "IDLE"
        self._reset()
        log.info("metatune_onboard (emulated): digest %d, dt %d us, %s on fall-back", self.digest, self.dt_us,
                 "AUTO.LAND" if self.land_on_fallback else "AUTO.LOITER")

    # -- uORB metatune_in ----------------------------------------------------------------------
    def receive(self, msg, t_us: int = 0) -> None:
        """Queue a DEBUG_FLOAT_ARRAY named ``mt_*`` as PX4's MAVLink receiver publishes it on
        ``metatune_in`` (data as float32, received at PX4 time ``t_us``); the next :meth:`tick`
        handles it."""
        name = proto.name_of(msg)
        if not name.startswith("mt_"):
            return
        if len(self._in) == IN_QUEUE:
            self.lost_in += 1
            log.debug("metatune_in full: the oldest message is lost (%d so far)", self.lost_in)
        self._in.append((int(msg.time_usec), name, np.asarray(msg.data, dtype=np.float32).astype(np.float64),
                         int(t_us), int(msg.array_id)))

    # -- MetatuneOnboard's methods ---------------------------------------------------------------
    def _reset(self):
        self._set_state("IDLE", None)
        self._xh, self._u = np.full(L.XH_DIM, np.nan), np.full(L.U_DIM, np.nan)  # forgotten until a flight
        self._started = False
        self._have_gains = False
        self._gains_stream = False
        self._gains_latency_ms, self._gains_seq = math.nan, 0
        self.ticks = 0
        self._ring_t = [0] * RING
        for p in self._pending:
            p.valid = False

    def _set_state(self, state: str, now: Optional[int]):
        if state != self.state:
            if now is not None:
                self.events.append((now, state))
            log.info("metatune_onboard: %s -> %s", self.state, state)
        self.state = state

    def _take_ref(self, t: int, r: np.ndarray):
        i = (t // self.dt_us) % RING
        self._ring_t[i] = t
        self._ring_r[i] = r

    def _ref_at(self, now: int) -> Optional[int]:
        """Ring slot of the newest sample at most half a period ahead of ``now`` (µs), None if
        there is none or it is older than the reference timeout."""
        best = None
        for i, t in enumerate(self._ring_t):
            if t != 0 and t <= now + self.dt_us // 2 and (best is None or t > self._ring_t[best]):
                best = i
        if best is None or now > self._ring_t[best] + self.ref_timeout_us:
            return None
        return best

    def _newest_ref(self) -> int:
        return max(self._ring_t)

    def handle(self, time_usec: int, name: str, data: np.ndarray, rx: int, seq: int, now: int, commands: list):
        """One ``metatune_in`` message (``data`` float32 values, received at ``rx``, its
        ``array_id`` ``seq``) at PX4 time ``now`` (µs); a fall-back's mode command goes into
        ``commands``."""
        if name == proto.NAME_STOP:
            # the companion hands over itself: no mode command, no fall-back counted
            self._reset()
            self.events.append((now, "mt_stop"))
            return
        ref, gains = name == proto.NAME_REF, name == proto.NAME_GAINS
        if not ref and not gains:
            return
        if not _digest_ok(float(data[proto.REF_DIGEST if ref else proto.GAINS_DIGEST]), self.digest):
            self.refused += 1
            # a stream for another build never flies; one stray message does not stop a flight
            if self.state in ("IDLE", "READY"):
                self._set_state("REFUSED", now)
            return
        if ref:
            for i in range(max(_small_int(data[proto.REF_N], 2), 0)):
                r = data[(proto.REF_S0, proto.REF_S1)[i]]
                if np.isfinite(r).all():
                    self._take_ref(time_usec + i * self.dt_us, r)
                else:
                    self.refused += 1
            return
        flags, timeout_ms = _small_int(data[proto.GAINS_FLAGS], 255), float(data[proto.GAINS_TIMEOUT_MS])
        if flags < 0 or not (0.0 <= timeout_ms <= 10000.0) or not np.isfinite(data[proto.GAINS_G]).all():
            self.refused += 1  # not a message of this protocol
            return
        # gains: wait for their time in a free (or the oldest) slot
        slot = self._pending[0]
        for p in self._pending:
            if not p.valid:
                slot = p
                break
            if p.t < slot.t:
                slot = p
        slot.valid, slot.t, slot.rx, slot.seq = True, time_usec, rx, seq
        slot.stream = (flags & proto.GAINS_STREAM) != 0
        slot.timeout = int(float(np.float32(timeout_ms) * np.float32(1000.0)))  # (hrt_abstime)(ms * 1000.f)
        slot.g = data[proto.GAINS_G].copy()

    def _apply_pending_gains(self, now: int):
        use = None
        for p in self._pending:
            if p.valid and p.t <= now and (use is None or p.t >= use.t):
                use = p
        if use is None:
            return
        for p in self._pending:
            if p.valid and p.t <= use.t:
                p.valid = False
        self._gains = use.g.copy()
        if not self._have_gains:
            self._gains_prev = self._gains.copy()
        self._have_gains = True
        self._gains_stream, self._gains_timeout, self._gains_since = use.stream, use.timeout, now
        self._gains_latency_ms = math.nan if use.t == 0 else (use.rx - use.t) * 1e-3
        self._gains_seq = use.seq

    def _fall_back(self, why: str, now: int) -> tuple:
        """Hand over to PX4 (DO_SET_MODE AUTO.LOITER, or AUTO.LAND when diverged or with the
        land option); returns the ``(main, sub)`` commanded."""
        sub = px4.SUB_AUTO_LAND if (why == "DIVERGED" or self.land_on_fallback) else px4.SUB_AUTO_LOITER
        self._set_state(why, now)
        self._fallbacks += 1
        what = px4.mode_name(px4.MAIN_AUTO, sub)
        self.events.append((now, f"fall back: {what}"))
        log.warning("metatune_onboard: %s after %d ticks: %s", "diverged" if why == "DIVERGED" else "stale stream",
                    self.ticks, what)
        return px4.MAIN_AUTO, sub

    def _setpoint(self, u: np.ndarray) -> Setpoint:
        f32 = np.float32
        thrust = float(np.clip(f32(u[0] / self.thrust_norm), f32(0), f32(1)))
        torque = np.clip((u[1:4] / self.torque_scale).astype(np.float32), f32(-1), f32(1)).astype(np.float64)
        return Setpoint(thrust, torque)

    def _measure(self, est: Optional[Measured], now: int) -> tuple:
        """``(y, measured)``: y NaN without an estimate; measured: valid and not older than the
        estimate timeout."""
        if est is None:
            return np.full(L.Y_DIM, np.nan), False
        return measurement(est), now < est.t_us + self.estimate_timeout_us

    def tick(self, now: int, est: Optional[Measured], vcm: ControlMode) -> TickResult:
        """One ``Run()`` at PX4 time ``now`` (µs): the queued messages, the pending gains, the
        state machine, the step while engaged, the ``mt_state`` snapshot (:attr:`published`)."""
        commands = []
        while self._in:
            self.handle(*self._in.popleft(), now, commands)
        self._apply_pending_gains(now)
        y, measured = self._measure(est, now)
        ref = self._ref_at(now)
        if ref is None and self.state == "ENGAGED":
            self.late_ref += 1
        gains_fresh = self._have_gains and not (self._gains_stream and now > self._gains_since + self._gains_timeout)
        flying_ours = vcm.armed and vcm.offboard_enabled and not vcm.rates_enabled and vcm.allocation_enabled

        if self.state in ("IDLE", "READY"):
            self._set_state("READY" if (measured and ref is not None and gains_fresh) else "IDLE", now)
            if self.state == "READY" and flying_ours:
                self._set_state("ENGAGED", now)
                self._started, self.ticks = False, 0
        elif self.state == "ENGAGED":
            if not flying_ours:
                # PX4 left OFFBOARD or disarmed: it is in charge; the next entry starts a fresh estimate
                self._set_state("IDLE", now)
                self._started = False
            elif not gains_fresh or ref is None or not measured:
                commands.append(self._fall_back("FALLBACK", now))
        # FALLBACK, DIVERGED, REFUSED: latched until mt_stop

        offboard = self.state in ("READY", "ENGAGED")
        setpoint = None
        if self.state == "ENGAGED":
            setpoint = self._engaged_step(y, self._ring_r[ref], now, commands)
        self.y = y
        self._publish_state(now, y)
        return TickResult(self.state, setpoint, offboard, commands[-1] if commands else None)

    def _engaged_step(self, y: np.ndarray, r: np.ndarray, now: int, commands: list) -> Optional[Setpoint]:
        """The C++'s engaged branch: the ESO starts from ``mt_initial`` on the first tick (no
        observer update), then ``mt_step`` observes with the previous tick's psi and controls
        with this tick's theta; returns the setpoint, None when the step diverged."""
        y, r = np.ascontiguousarray(y), np.ascontiguousarray(r)
        flags = CONTROL
        if not self._started:
            self._c.initial(_ptr(y), _ptr(r), _ptr(self._xh))
            self._started = True
        else:
            flags |= OBSERVE
        diverged = self._c.step(_ptr(self._xh), _ptr(self._u), _ptr(y), _ptr(self._gains_prev, L.G_PSI.start),
                                _ptr(r), _ptr(self._gains, L.G_THETA.start), flags, _ptr(self._xh), _ptr(self._u),
                                None, None)
        sp = None
        if diverged:
            commands.append(self._fall_back("DIVERGED", now))
        else:
            sp = self._setpoint(self._u)
            self.ticks += 1
        self._gains_prev = self._gains.copy()
        return sp

    def _publish_state(self, now: int, y: np.ndarray):
        newest = self._newest_ref()
        self.published = proto.ModuleState(
            now, self.state, self._xh.copy(), self._u.copy(), self.ticks,
            math.nan if newest == 0 else (newest - now) * 1e-3,
            (now - self._gains_since) * 1e-3 if self._have_gains else math.nan,
            self.digest, self._fallbacks, y.copy(), self._gains_latency_ms, self._gains_seq)

    # -- debug_array -> DEBUG_FLOAT_ARRAY ----------------------------------------------------------
    @property
    def fallbacks(self) -> int:
        return self._fallbacks

    def state_message(self, mav):
        """The last tick's ``mt_state`` as a pymavlink message of encoder ``mav`` (None before
        the first tick)."""
        s = self.published
        if s is None:
            return None
        return proto.state_message(mav, s.t_us, s.state, s.xh, s.u, s.ticks, s.ref_ahead_ms, s.gains_age_ms,
                                   s.digest, s.fallbacks, s.y, s.gains_latency_ms, s.gains_seq)

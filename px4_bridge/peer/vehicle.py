"""A MAVLink peer that behaves like PX4 v1.16 SITL (SIH quad-X) for tests and demos.

It speaks the subset of DESIGN.md §8 over real UDP on 127.0.0.1 only (``link.py``):

* HEARTBEAT 1 Hz with PX4's custom modes (starts in AUTO.LOITER, "Hold"), arming,
  COMMAND_LONG / COMMAND_ACK (DO_SET_MODE, COMPONENT_ARM_DISARM, NAV_LAND,
  SET_MESSAGE_INTERVAL, REQUEST_MESSAGE);
* the parameter protocol (PARAM_REQUEST_LIST / _READ, PARAM_SET answered by PARAM_VALUE,
  integers encoded bytewise) with the MC_* / MPC_* / COM_* names, defaults and ranges of
  ``px4.PARAMS`` (PX4 stores what it is sent; the ranges are not enforced), and PX4's
  parameter autosave (``src/lib/parameters/autosave.cpp``, v1.16): a change schedules a save
  300 ms later, at most one save per 2 s, each lasting ``autosave_s``; a PARAM_SET that
  arrives during a save makes it fail (PX4 retries it; on a lockstep SITL that retry hung the
  simulator): logged as a warning and kept in ``save_conflicts``, the saves in ``saves``;
* AUTOPILOT_VERSION on MAV_CMD_REQUEST_MESSAGE, with the board's ``uid``;
* SET_ATTITUDE_TARGET with PX4's type_mask semantics (attitude unless bit 128; body rates
  only if neither bit 1 nor bit 2; thrust unless bit 64; a thrust-only message updates the
  thrust of the current setpoint) and SET_POSITION_TARGET_LOCAL_NED (MAV_FRAME_LOCAL_NED);
  setpoints act only in OFFBOARD, which is refused (TEMPORARILY_REJECTED) unless setpoints
  arrived within COM_OF_LOSS_T; in OFFBOARD a silence longer than COM_OF_LOSS_T (1 s)
  triggers the offboard-loss failsafe (COM_OBL_RC_ACT: 4 land, 7 disarm, else hold =
  AUTO.LOITER, as PX4 without RC);
* telemetry at PX4's default rates (ATTITUDE 100 Hz, ATTITUDE_QUATERNION 50 Hz,
  LOCAL_POSITION_NED and ODOMETRY 30 Hz, EXTENDED_SYS_STATE 5 Hz, ATTITUDE_TARGET 10 Hz,
  HEARTBEAT 1 Hz), each changeable with SET_MESSAGE_INTERVAL (ODOMETRY at most 125 Hz: the
  EKF's 8 ms output period); HIL_STATE_QUATERNION (ground truth) on request; and, unless
  ``px4_streams=False``, the other ~19 streams PX4's onboard-mode link sends by default
  (GPS_GLOBAL_ORIGIN 1 Hz among them), zero-filled, so the companion gets PX4's ~520
  messages/s of ~29 types (``telemetry.PX4_STREAMS``);
* PX4's yaw-torque low-pass (``MC_YAW_TQ_CUTOFF``, 2 Hz by default) on the rate
  controller's output (``control.RateControl``), in every mode;
* PX4's takeoff handling in AUTO.LOITER / AUTO.LAND: landed, the vehicle stays on the ground
  at idle thrust (MPC_THR_MIN) unless the hold point is over 20 cm above it;
* optionally (``onboard=<Artefact>``, ``--onboard``) PX4 built with the ``metatune_onboard``
  module (issue 23, ``onboard.OnboardModule``): DEBUG_FLOAT_ARRAY named ``mt_*`` goes to the
  module, which ticks at the artefact's ``dt`` on the vehicle clock; while it is READY or
  ENGAGED it publishes ``offboard_control_mode`` (thrust_and_torque), an offboard signal like
  a setpoint; armed in OFFBOARD with the module as the last publisher of that signal, the
  rate and attitude loops stand aside and the allocation turns the module's normalised thrust
  and torque into the wrench (as the rate loop's output, ``params.torque_scale``, no yaw
  low-pass: that filter is the rate controller's); a SET_ATTITUDE_TARGET or
  SET_POSITION_TARGET_LOCAL_NED makes the peer's loops fly again (the last
  ``offboard_control_mode`` wins, as in PX4: the module then sees its control mode go and
  drops to IDLE); its fall-back is a DO_SET_MODE through the commander; its ``mt_state``
  goes out as DEBUG_FLOAT_ARRAY, the latest state each time, at 10 Hz (PX4 v1.16's
  onboard-mode default for that stream, ``mavlink_main.cpp``, which sends only once a module
  publishes ``debug_array``) or the rate SET_MESSAGE_INTERVAL(350) asks for;
* optionally the clock stops of a lockstep SITL starved of CPU (``clock_stops``: at each
  given vehicle time the whole vehicle, its clock and its telemetry stand still for the given
  seconds of the peer's ``Clock`` (wall seconds at time scale 1), as PX4 SITL SIH did for
  70–110 ms at a time on a 2-core host);

Messages are built in ``telemetry.py``. The vehicle: ``plant.GroundedPlant`` (the
evaluation plant on a flat ground) flown by
PX4-like loops (``control.py``) driven by the MC_* / MPC_* parameters; normalised torque
and thrust become a wrench with PX4's allocation scale (``params.torque_scale``). The
"EKF" output is the plant's latency-delayed measurement with noise (and an optional
constant position bias) at 125 Hz. Physics, control and I/O run in one thread at
``rate_hz`` of vehicle time, paced by a ``Clock`` with ``time_scale`` (vehicle s per wall s;
the bridge must use the same scale).

Run it: ``python -m px4_bridge.peer --remote-port 14540 --local-port 14580``.
"""
from __future__ import annotations

import logging
import math
import struct
import threading
from typing import Optional

import numpy as np

from metatune_torch.vehicles import SIH_QUADX

from .. import px4
from ..clock import Clock
from ..convert import LocalProjection, R_from_yaw, R_to_quat, yaw_from_R
from ..params import normalised_to_thrust, torque_scale
from .control import AttitudeControl, PositionControl, RateControl
from .link import PeerEndpoint, mavlink as M
from .onboard import ControlMode, Measured, OnboardModule
from .plant import GroundedPlant
from .telemetry import MAX_RATES, MSG_NAMES, default_rates, emit

log = logging.getLogger(__name__)

SIH_HOME = (47.397742, 8.545594, 489.4)  # SIH_LOC_LAT0 / LON0 (deg), SIH_LOC_H0 (m AMSL)
EST_PERIOD = 0.008  # s, EKF2 output period
TAKEOFF_MIN_ALT = 0.2  # m: PX4 takes off from the ground only for a position setpoint this far above
DEFAULT_UID = 0x5058_3450_4545_5201  # the peer's board uid (AUTOPILOT_VERSION.uid); any fixed value
# PX4's parameter autosave (src/lib/parameters/autosave.cpp, v1.16): first change -> save 300 ms
# later, rate-limited to one save per 2 s; AUTOSAVE_S is how long one save takes here
AUTOSAVE_DELAY, AUTOSAVE_RATE_LIMIT, AUTOSAVE_S = 0.3, 2.0, 0.05
# PX4 v1.16's DEBUG_FLOAT_ARRAY rate on its onboard-mode link (mavlink_main.cpp, MAVLINK_MODE_ONBOARD)
ONBOARD_STATE_HZ = 10.0


class Px4Peer:
    """See the module docstring. ``start()`` binds and runs it in a thread; ``run()`` blocks."""

    def __init__(self, remote_port: int = 14540, local_port: int = 14580, *, vehicle=SIH_QUADX,
                 time_scale: float = 1.0, rate_hz: float = 250.0, loss: float = 0.0, delay: float = 0.0,
                 jitter: float = 0.0, seed: int = 0, boot_delay: float = 0.0, start_position=(0.0, 0.0, 0.0),
                 start_yaw: float = 0.0, home=SIH_HOME, est_noise=(0.01, 0.002, 0.005, 0.01), est_bias=(0.0, 0.0, 0.0),
                 gyro_noise: float = 0.003, params: Optional[dict] = None, plant_params=None,
                 duration: Optional[float] = None, px4_streams: bool = True, clock_stops=(),
                 uid: int = DEFAULT_UID, autosave_s: float = AUTOSAVE_S, drops=(), onboard=None,
                 onboard_land: bool = False):
        """See the module docstring. ``onboard``: an artefact (``metatune_torch.artefact.Artefact``)
        whose loop PX4's ``metatune_onboard`` module flies (built here, seconds), an
        ``onboard.OnboardModule`` already built (its own options apply), or None (a PX4 without
        the module); ``onboard_land``: the module's ``-l`` option (AUTO.LAND on a stale stream)."""
        if not (isinstance(uid, int) and 0 <= uid < 2 ** 64):
            raise ValueError(f"uid must be an integer in [0, 2^64), got {uid!r}")
        if not 0 < autosave_s < 2.0:
            raise ValueError(f"autosave_s must be in (0, 2) s, got {autosave_s}")
        self.uid, self.autosave_s = uid, float(autosave_s)
        self.drops = list(drops)  # link.PeerEndpoint.drop_spec strings, applied when the endpoint opens
        for spec in self.drops:  # checked now: a bad spec is a constructor error, not a failure later
            PeerEndpoint.check_drop_spec(spec)
        if not 20.0 <= rate_hz <= 2000.0:
            raise ValueError(f"rate_hz must be in [20, 2000] Hz, got {rate_hz}")
        if start_position[2] != 0.0:
            raise ValueError("start_position must be on the ground (z = 0, NED)")
        self.remote_port, self.local_port = remote_port, local_port
        self.vehicle, self.dt, self.clock = vehicle, 1.0 / rate_hz, Clock(time_scale)
        self.faults = dict(loss=loss, delay=delay, jitter=jitter, seed=seed)
        self.boot_delay, self.duration = boot_delay, duration
        self.clock_stops = sorted((float(t), float(d)) for t, d in clock_stops)
        if any(t < 0 or not 0 < d <= 5.0 for t, d in self.clock_stops):
            raise ValueError(f"clock_stops: (vehicle time >= 0 s, duration in (0, 5] s) pairs, got {clock_stops}")
        self.px4_streams = bool(px4_streams)
        self.start_position, self.start_yaw = np.asarray(start_position, dtype=np.float64), float(start_yaw)
        self.home = LocalProjection(*home)
        self.est_noise = np.repeat(np.asarray(est_noise[:3], dtype=np.float64), 3)
        self.vel_noise, self.est_bias, self.gyro_noise = float(est_noise[3]), np.asarray(est_bias, float), gyro_noise
        self.rng = np.random.default_rng(seed)
        self.params = {k: float(s.default) for k, s in px4.PARAMS.items()}
        for k, v in (params or {}).items():
            if k not in self.params:
                raise ValueError(f"unknown parameter {k!r} (known: {sorted(self.params)})")
            self.params[k] = float(v)
        self._pnames = sorted(self.params)
        self.S = torque_scale(vehicle)
        self.plant_params = plant_params
        self.att_ctl, self.rate_ctl, self.pos_ctl = (AttitudeControl(self.params), RateControl(self.params),
                                                     PositionControl(self.params))
        self.onboard = self._onboard_module(onboard, onboard_land)
        self.ep = None
        self._stop = threading.Event()
        self._thread = None
        self._reset_vehicle()

    def _reset_vehicle(self):
        self.t = 0.0
        self.armed, self.mode = False, (px4.MAIN_AUTO, px4.SUB_AUTO_LOITER)
        self.sp, self.sp_time = None, -math.inf
        self.hold = (self.start_position.copy(), self.start_yaw)
        self.ground_time, self.airborne_since_arm, self.arm_time = 0.0, False, 0.0
        self.landed = True
        self.target = (np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(3), 0.0, 0)
        self.events, self.overruns = [], 0
        self.history = []        # (t, what): first setpoint, mode changes, arming, in order
        self.gcs_heartbeats = 0
        self.type_masks = {}     # SET_ATTITUDE_TARGET type_mask -> messages received
        self.param_sets = {}     # parameter name -> PARAM_SETs received
        self.saves = []          # vehicle times at which a parameter autosave started
        self.save_conflicts = [] # (t, name): PARAM_SETs that arrived during a save (the save failed)
        self._save_at, self._saving_until, self._last_save, self._save_failed = None, -math.inf, -math.inf, False
        self.telemetry_enabled = True
        self.rates = default_rates(self.px4_streams)
        if self.onboard is not None:  # debug_array has a publisher: PX4's onboard link streams it
            self.rates["DEBUG_FLOAT_ARRAY"] = ONBOARD_STATE_HZ
        self.defaults = dict(self.rates)
        self._next = {k: 0.0 for k in self.rates}
        self._param_queue = []
        self.est = None
        self._est_pub_us = 0     # vehicle µs at which self.est was published (vehicle_local_position.timestamp)
        # the onboard module: who published offboard_control_mode last ("mavlink": a setpoint
        # message, "module"), the control mode of this cycle, the allocator's latest normalised
        # (thrust, torque) setpoint (PX4's allocation keeps the last one it got), the module's next tick
        self._ocm_src, self._vcm, self._alloc_sp = None, None, None
        self._onboard_next_us, self._state_sent_us, self._module_flew = 0, None, False

    def _onboard_module(self, onboard, land: bool) -> Optional[OnboardModule]:
        if onboard is None or isinstance(onboard, OnboardModule):
            if onboard is None and land:
                raise ValueError("onboard_land needs onboard (an artefact)")
            if onboard is not None and land and not onboard.land_on_fallback:
                raise ValueError("onboard_land: build the OnboardModule with land_on_fallback=True")
            module = onboard
        else:
            module = OnboardModule(onboard, land_on_fallback=land)
        if module is not None:
            per = module.dt_us * 1e-6 / self.dt  # module ticks per peer step
            if per < 1 - 1e-9 or abs(per - round(per)) > 1e-6:
                # each peer step holds the newest setpoint: the module's commands are resampled
                log.warning("peer at %.0f Hz, onboard module at %.0f Hz: not a whole number of peer steps per "
                            "tick (fly the peer at a multiple of the module's rate for a faithful loop)",
                            1 / self.dt, 1e6 / module.dt_us)
        return module

    # -- lifecycle ---------------------------------------------------------------------------
    def start(self) -> "Px4Peer":
        self._open()
        self._thread = threading.Thread(target=self._loop, name="px4-peer", daemon=True)
        self._thread.start()
        return self

    def _open(self):
        self.ep = PeerEndpoint(self.remote_port, self.local_port, sysid=px4.PX4_SYSID, compid=px4.PX4_COMPID,
                               **self.faults)
        for spec in self.drops:
            self.ep.drop_spec(spec)
        self.plant = GroundedPlant(self.vehicle, self.plant_params)
        x0 = np.zeros(18)
        x0[0:3], x0[6:15] = self.start_position, R_from_yaw(self.start_yaw).reshape(9)
        self.plant.reset(x0)
        log.info("PX4 peer on 127.0.0.1:%d -> 127.0.0.1:%d (%.0f Hz, time scale %g)", self.ep.port,
                 self.remote_port, 1 / self.dt, self.clock.time_scale)

    def run(self):
        """Open and run in the calling thread until :meth:`stop` or ``duration``."""
        self._open()
        self._loop()

    def stop(self):
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    @property
    def port(self) -> int:
        return self.ep.port

    @property
    def mode_name(self) -> str:
        return px4.mode_name(*self.mode)

    def drop(self, direction: str, msg_type: str, count: int = 1, skip: int = 0, **fields):
        """Test hook: drop chosen messages exactly (``link.PeerEndpoint.drop``); call after ``start``."""
        self.ep.drop(direction, msg_type, count, skip, **fields)

    def mute(self, downlink: Optional[bool] = None, uplink: Optional[bool] = None):
        """Test hook: drop every packet to (downlink) / from (uplink) the companion."""
        if downlink is not None:
            self.ep.mute_downlink = downlink
        if uplink is not None:
            self.ep.mute_uplink = uplink

    # -- main loop -----------------------------------------------------------------------------
    def _loop(self):
        dt, clock, ep = self.dt, self.clock, self.ep
        t0, k, est_every = clock.now(), 0, max(1, int(round(EST_PERIOD / dt)))
        stops = list(self.clock_stops)
        try:
            while not self._stop.is_set():
                t = self.t = k * dt
                up = t >= self.boot_delay
                for m in ep.poll(t):
                    if up:
                        self._on_message(m, t)
                self._autosave(t)
                self._commander(t, dt)
                if self.onboard is not None:
                    self._onboard_ticks(t)
                self.plant.step(self._control(dt), np.zeros(6), dt)
                if k % est_every == 0:
                    self._estimate(t)
                if up:
                    self._telemetry(t)
                ep.flush(t)
                if self.duration is not None and t >= self.duration:
                    log.info("peer: duration %.1f s reached", self.duration)
                    break
                k += 1
                if stops and k * dt >= stops[0][0]:
                    # a lockstep SITL starved of CPU: its clock, physics, estimator and I/O all
                    # stand still; the companion's messages wait in the socket
                    pause = stops.pop(0)[1]
                    clock.sleep(pause)
                    t0 += pause
                late = clock.now() - (t0 + k * dt)
                if late > 0.1:  # cannot keep up: let vehicle time fall behind rather than burst
                    self.overruns += 1
                    t0 += late
                else:
                    clock.sleep(-late)
        finally:
            ep.close()
            if self.overruns:
                log.warning("peer fell behind real time %d times (vehicle time slowed down)", self.overruns)

    # -- messages --------------------------------------------------------------------------------
    def _send(self, name: str, *args):
        self.ep.send(getattr(self.ep.enc, name + "_encode")(*args), self.t)

    def _ours(self, m) -> bool:
        return m.target_system == px4.PX4_SYSID and m.target_component in (0, px4.PX4_COMPID)

    def _on_message(self, m, t):
        mt = m.get_type()
        if mt == "HEARTBEAT":
            self.gcs_heartbeats += m.type == M.MAV_TYPE_GCS
        elif mt == "COMMAND_LONG":
            src = (m.get_srcSystem(), m.get_srcComponent())
            if not self._ours(m):
                return self._ack(m.command, M.MAV_RESULT_FAILED, *src)
            self._ack(m.command, self._command(m.command, [m.param1, m.param2, m.param3, m.param4, m.param5,
                                                           m.param6, m.param7], t), *src)
        elif mt == "PARAM_SET" and self._ours(m):
            self._param_set(m)
        elif mt == "PARAM_REQUEST_READ" and self._ours(m):
            name = m.param_id if m.param_index < 0 else (self._pnames[m.param_index]
                                                         if m.param_index < len(self._pnames) else None)
            if name in self.params:
                self._param_value(name)
        elif mt == "PARAM_REQUEST_LIST" and self._ours(m):
            self._param_queue = list(self._pnames)
        elif mt == "SET_ATTITUDE_TARGET" and self._ours(m):
            self._attitude_target(m, t)
        elif mt == "SET_POSITION_TARGET_LOCAL_NED" and self._ours(m):
            self._position_target(m, t)
        elif mt == "DEBUG_FLOAT_ARRAY" and self.onboard is not None:
            # PX4's receiver routes mt_* to metatune_in, stamped with its receipt (the module ignores others)
            self.onboard.receive(m, int(round(t * 1e6)))

    def _ack(self, command, result, sysid, compid):
        self._send("command_ack", command, result, 0, 0, sysid, compid)

    def _statustext(self, text: str, severity: int = M.MAV_SEVERITY_INFO):
        log.info("peer: %s", text)
        self._send("statustext", severity, text.encode()[:50])

    def _event(self, what: str):
        self.events.append((round(self.t, 3), what))
        self._statustext(what, M.MAV_SEVERITY_WARNING)

    def _command(self, cmd, p, t) -> int:
        if cmd == M.MAV_CMD_SET_MESSAGE_INTERVAL:
            name = MSG_NAMES.get(int(p[0]))
            if name is None:
                return M.MAV_RESULT_FAILED
            iv = p[1]
            rate = 0.0 if iv < 0 else (self.defaults.get(name, 0.0) if iv == 0 else 1e6 / iv)
            self.rates[name] = min(rate, MAX_RATES.get(name, math.inf), 1.0 / self.dt)
            self._next[name] = t
            return M.MAV_RESULT_ACCEPTED
        if cmd == M.MAV_CMD_REQUEST_MESSAGE:
            name = MSG_NAMES.get(int(p[0]))
            if name is None:
                return M.MAV_RESULT_FAILED
            self._emit(name)
            return M.MAV_RESULT_ACCEPTED
        if cmd == M.MAV_CMD_DO_SET_MODE:
            if not int(p[0]) & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return M.MAV_RESULT_UNSUPPORTED
            return self._set_mode_request(int(p[1]), int(p[2]) if int(p[1]) == px4.MAIN_AUTO else 0, t)
        if cmd == M.MAV_CMD_NAV_LAND:
            return self._set_mode_request(px4.MAIN_AUTO, px4.SUB_AUTO_LAND, t)
        if cmd == M.MAV_CMD_COMPONENT_ARM_DISARM:
            return self._arm_request(p[0] > 0.5, int(round(p[1])) == 21196, t)
        return M.MAV_RESULT_UNSUPPORTED

    def _offboard_available(self, t) -> bool:
        return t - self.sp_time <= self.params["COM_OF_LOSS_T"]

    def _set_mode_request(self, main, sub, t) -> int:
        name = px4.mode_name(main, sub)
        if name == "OFFBOARD" and not self._offboard_available(t):
            self._statustext("Switching to Offboard is currently not possible", M.MAV_SEVERITY_CRITICAL)
            return M.MAV_RESULT_TEMPORARILY_REJECTED
        if name not in ("OFFBOARD", "AUTO.LOITER", "AUTO.LAND"):
            # no manual control input in SITL without RC, and no mission: PX4 refuses these too
            self._statustext(f"Switching to {name} is currently not possible", M.MAV_SEVERITY_CRITICAL)
            return M.MAV_RESULT_TEMPORARILY_REJECTED
        self._enter_mode((main, sub))
        return M.MAV_RESULT_ACCEPTED

    def _enter_mode(self, mode):
        if mode == self.mode:
            return
        self.mode = mode
        self.history.append((round(self.t, 3), "mode " + self.mode_name))
        if mode != (px4.MAIN_OFFBOARD, 0):
            est = self.est or (0.0, self.plant.state[0:3], None, self.plant.state[6:15].reshape(3, 3), None)
            self.hold = (est[1].copy(), yaw_from_R(est[3]))
            self.pos_ctl.reset()
        else:
            self.sp = None  # PX4 acts on setpoints received in OFFBOARD only

    def _arm_request(self, arm: bool, force: bool, t) -> int:
        if arm:
            if self.armed:
                return M.MAV_RESULT_ACCEPTED
            if self.mode == (px4.MAIN_OFFBOARD, 0) and not self._offboard_available(t):
                self._statustext("Arming denied: offboard signal lost", M.MAV_SEVERITY_CRITICAL)
                return M.MAV_RESULT_TEMPORARILY_REJECTED
            if self.mode_name == "AUTO.LAND" or not self.plant.on_ground:
                return M.MAV_RESULT_DENIED
            self.armed, self.arm_time, self.airborne_since_arm = True, t, False
            self.history.append((round(t, 3), "armed"))
            self.rate_ctl.reset(), self.pos_ctl.reset()
            self._statustext("Armed")
            return M.MAV_RESULT_ACCEPTED
        if not self.armed:
            return M.MAV_RESULT_ACCEPTED
        if self.landed or force:
            self._disarm("by command")
            return M.MAV_RESULT_ACCEPTED
        self._statustext("Disarming denied: not landed", M.MAV_SEVERITY_CRITICAL)
        return M.MAV_RESULT_DENIED

    def _disarm(self, why: str):
        self.armed = False
        self.history.append((round(self.t, 3), "disarmed " + why))
        self._statustext(f"Disarmed ({why})")

    # -- parameters ------------------------------------------------------------------------------
    def _param_value(self, name: str):
        v = self.params[name]
        if px4.PARAMS[name].is_int:
            wire, ptype = struct.unpack("<f", struct.pack("<i", int(v)))[0], M.MAV_PARAM_TYPE_INT32
        else:
            wire, ptype = v, M.MAV_PARAM_TYPE_REAL32
        self._send("param_value", name.encode(), wire, ptype, len(self._pnames), self._pnames.index(name))

    def _param_set(self, m):
        name = m.param_id
        self.param_sets[name] = self.param_sets.get(name, 0) + 1
        if self.t < self._saving_until:
            self.save_conflicts.append((round(self.t, 3), name))
            self._save_failed = True
            log.warning("peer: PARAM_SET %s arrived during the parameter autosave that started at %.3f s: "
                        "the save fails (PX4: param auto save failed)", name, self._last_save)
        if name not in self.params:
            return self._statustext(f"[pm] unknown param: {name}", M.MAV_SEVERITY_ERROR)
        old = self.params[name]
        if px4.PARAMS[name].is_int:  # PX4 copies the 4 bytes: integers must come bytewise
            self.params[name] = float(struct.unpack("<i", struct.pack("<f", m.param_value))[0])
        else:
            self.params[name] = float(m.param_value)
        if self.params[name] != old:
            self._autosave_request(self.t)
        self._param_value(name)

    def _autosave_request(self, t):
        """``ParamAutosave::request``: a save 300 ms from now, or 2 s after the last one."""
        if self._save_at is not None:
            return
        delay, since = AUTOSAVE_DELAY, t - self._last_save
        if since < AUTOSAVE_RATE_LIMIT and AUTOSAVE_RATE_LIMIT > since + delay:
            delay = AUTOSAVE_RATE_LIMIT - since
        self._save_at = t + delay

    def _autosave(self, t):
        """``ParamAutosave::Run``: a save runs for ``autosave_s``; one a write met is retried."""
        if self._save_failed and t >= self._saving_until:
            self._save_failed = False
            self._autosave_request(t)
        if self._save_at is not None and t >= self._save_at:
            self._save_at, self._last_save, self._saving_until = None, t, t + self.autosave_s
            self.saves.append(round(t, 3))

    # -- setpoints --------------------------------------------------------------------------------
    def _signal(self, t, what, source: str = "mavlink"):
        """An ``offboard_control_mode`` publication at ``t``: by the MAVLink receiver for a
        setpoint message, or by the onboard module (``source``)."""
        if self.sp_time == -math.inf:
            self.history.append((round(t, 3), "first " + what))
        self.sp_time = t  # any setpoint keeps the offboard signal alive, in any mode
        self._ocm_src = source

    def _attitude_target(self, m, t):
        self._signal(t, "SET_ATTITUDE_TARGET")
        self.type_masks[m.type_mask] = self.type_masks.get(m.type_mask, 0) + 1
        if self.mode != (px4.MAIN_OFFBOARD, 0):
            return
        tm = m.type_mask
        thrust = None if tm & px4.TM_THROTTLE_IGNORE else min(max(float(m.thrust), 0.0), 1.0)
        if not tm & px4.TM_ATTITUDE_IGNORE:
            yaw_ff = float("nan") if tm & px4.TM_YAW_RATE_IGNORE else float(m.body_yaw_rate)
            self.sp = {"kind": "attitude", "q": np.asarray(m.q, dtype=np.float64), "yaw_ff": yaw_ff,
                       "thrust": thrust if thrust is not None else self._sp_thrust(), "tm": tm}
        elif not tm & (px4.TM_ROLL_RATE_IGNORE | px4.TM_PITCH_RATE_IGNORE):
            yaw = 0.0 if tm & px4.TM_YAW_RATE_IGNORE else float(m.body_yaw_rate)
            self.sp = {"kind": "rates", "rates": np.array([m.body_roll_rate, m.body_pitch_rate, yaw]),
                       "thrust": thrust if thrust is not None else self._sp_thrust(), "tm": tm}
        elif thrust is not None and self.sp is not None and self.sp["kind"] in ("attitude", "rates"):
            self.sp["thrust"] = thrust  # thrust-only message keeps the running controller

    def _sp_thrust(self) -> float:
        return self.sp["thrust"] if self.sp is not None and "thrust" in self.sp else 0.0

    def _position_target(self, m, t):
        if m.coordinate_frame != M.MAV_FRAME_LOCAL_NED:
            return self._statustext("SET_POSITION_TARGET_LOCAL_NED: only MAV_FRAME_LOCAL_NED", M.MAV_SEVERITY_ERROR)
        self._signal(t, "SET_POSITION_TARGET_LOCAL_NED")
        if self.mode != (px4.MAIN_OFFBOARD, 0):
            return
        tm = m.type_mask
        def pick(vals, bit):  # POSITION_TARGET_TYPEMASK: bit set = ignored (NaN here)
            return np.array([np.nan if tm & (bit << i) else float(v) for i, v in enumerate(vals)])
        self.sp = {"kind": "position", "pos": pick((m.x, m.y, m.z), 1), "vel": pick((m.vx, m.vy, m.vz), 8),
                   "acc": pick((m.afx, m.afy, m.afz), 64), "yaw": np.nan if tm & 1024 else float(m.yaw), "tm": tm}

    # -- commander, control, estimator ------------------------------------------------------------
    def _commander(self, t, dt):
        if self.mode == (px4.MAIN_OFFBOARD, 0) and not self._offboard_available(t):
            act = int(self.params["COM_OBL_RC_ACT"])
            self._event("Failsafe: offboard signal lost")
            if act == 7 and self.armed:
                self._disarm("failsafe")
            self._enter_mode((px4.MAIN_AUTO, px4.SUB_AUTO_LAND if act == 4 else px4.SUB_AUTO_LOITER))
        on_ground = self.plant.on_ground
        self.ground_time = self.ground_time + dt if on_ground else 0.0
        self.landed = self.ground_time >= 0.2
        if not self.armed:
            return
        self.airborne_since_arm |= not on_ground
        if self.plant.crashed:
            self._event("Crash detected")
            self.plant.crashed = False
            self._disarm("crash")
        elif self.landed and (self.airborne_since_arm or self.mode_name == "AUTO.LAND") \
                and self.params["COM_DISARM_LAND"] > 0 and self.ground_time >= 0.2 + self.params["COM_DISARM_LAND"]:
            self._disarm("landed")
        elif self.landed and not self.airborne_since_arm and self.params["COM_DISARM_PRFLT"] > 0 \
                and t - self.arm_time > self.params["COM_DISARM_PRFLT"]:
            self._disarm("no takeoff")

    # -- the onboard module ----------------------------------------------------------------------
    def _control_mode(self) -> ControlMode:
        """``vehicle_control_mode`` as PX4's commander derives it: in OFFBOARD, the rate (and
        attitude) loops are off when the last ``offboard_control_mode`` was the module's
        (thrust_and_torque), on for a setpoint message's (attitude or body rate)."""
        offboard = self.mode == (px4.MAIN_OFFBOARD, 0)
        return ControlMode(self.armed, offboard, not (offboard and self._ocm_src == "module"))

    def _onboard_ticks(self, t):
        """The module's ticks due by vehicle time ``t`` s, each at its own time on the module's
        ``dt`` grid (µs), all reading this cycle's control mode and the newest estimate."""
        self._vcm = self._control_mode()
        now = int(round(t * 1e6))
        while self._onboard_next_us <= now:
            self._onboard_tick(self._onboard_next_us, t)
            self._onboard_next_us += self.onboard.dt_us

    def _onboard_tick(self, now_us: int, t: float):
        est = None if self.est is None else Measured(self._est_pub_us, self.est[1], self.est[3], self.est[4])
        before = self.onboard.state
        res = self.onboard.tick(now_us, est, self._vcm)
        if res.state != before:
            self.history.append((round(t, 3), "onboard " + res.state))
        if res.offboard:
            self._signal(t, "offboard_control_mode (metatune_onboard)", source="module")
        if res.setpoint is not None:
            self._alloc_sp = (res.setpoint.thrust, res.setpoint.torque)
        if res.mode_command is not None:
            # vehicle_command DO_SET_MODE from inside PX4: the commander's path, no ack
            main, sub = res.mode_command
            result = self._command(M.MAV_CMD_DO_SET_MODE, [M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub, 0, 0, 0, 0],
                                   t)
            if result != M.MAV_RESULT_ACCEPTED:
                log.warning("peer: the onboard module's %s was refused (%d)", px4.mode_name(main, sub), result)

    def _module_flies(self) -> bool:
        vcm = self._vcm
        return (self.onboard is not None and vcm is not None and vcm.armed and vcm.offboard_enabled
                and not vcm.rates_enabled and vcm.allocation_enabled)

    def _allocated(self, thrust: float, torque_n) -> np.ndarray:
        """The wrench [f N, τ N·m body FRD] of normalised thrust and torque (PX4's allocation)."""
        return np.concatenate(([normalised_to_thrust(thrust, self.vehicle)], self.S * np.asarray(torque_n)))

    def onboard_state_message(self):
        """The module's newest ``mt_state`` not yet sent (PX4's DEBUG_FLOAT_ARRAY stream sends a
        ``debug_array`` publication once), or None."""
        pub = None if self.onboard is None else self.onboard.published
        if pub is None or pub.t_us == self._state_sent_us:
            return None
        self._state_sent_us = pub.t_us
        return self.onboard.state_message(self.ep.enc)

    def _control(self, dt) -> np.ndarray:
        """The wrench [f N, τ N·m] PX4's loops command this tick (zero when disarmed)."""
        if not self.armed:
            self.target = (self.target[0], np.zeros(3), 0.0, self.target[3])
            return np.zeros(4)
        if self._module_flies():
            # the rate controller does not run; the allocator holds the newest setpoint it got
            self._module_flew = True
            thrust, torque_n = self._alloc_sp if self._alloc_sp is not None else (0.0, np.zeros(3))
            return self._allocated(thrust, torque_n)
        if self._module_flew:
            # PX4's gyro derivative runs on regardless; ours restarts rather than differentiate
            # across the module's flight (the integrator and yaw filter hold, as PX4's do)
            self._module_flew = False
            self.rate_ctl.restart_derivative()
        x = self.plant.state
        R, W = x[6:15].reshape(3, 3), x[15:18] + self.rng.normal(0.0, self.gyro_noise, 3)
        est = self.est
        p, v = (est[1], est[2]) if est is not None else (x[0:3], x[3:6])
        q_d, rates, thrust, yaw_ff, tm = None, None, 0.0, float("nan"), 0
        sp = self.sp if self.mode == (px4.MAIN_OFFBOARD, 0) else None
        if sp is not None and sp["kind"] == "attitude":
            q_d, thrust, yaw_ff, tm = sp["q"], sp["thrust"], sp["yaw_ff"], sp["tm"]
        elif sp is not None and sp["kind"] == "rates":
            rates, thrust, tm = sp["rates"], sp["thrust"], sp["tm"]
        elif sp is not None and sp["kind"] == "position":
            yaw = sp["yaw"] if math.isfinite(sp["yaw"]) else yaw_from_R(R)
            Rd, thrust = self.pos_ctl.update(p, v, sp["pos"], sp["vel"], sp["acc"], yaw, dt, self.landed)
            q_d = R_to_quat(Rd)
        elif self.mode == (px4.MAIN_OFFBOARD, 0):  # in OFFBOARD before the first setpoint: level, idle
            q_d = R_to_quat(R_from_yaw(yaw_from_R(R)))
        else:  # AUTO.LOITER holds, AUTO.LAND descends at MPC_LAND_SPEED over the hold point
            pos_sp, vel_ff = self.hold[0].copy(), np.zeros(3)
            if self.mode_name == "AUTO.LAND":
                pos_sp[2], vel_ff[2] = np.nan, self.params["MPC_LAND_SPEED"]
            if self.landed and not pos_sp[2] < p[2] - TAKEOFF_MIN_ALT:
                # PX4's takeoff handling (FlightTask::_checkTakeoff, MulticopterPositionControl):
                # landed, it takes off only for a setpoint over 20 cm above; until then the
                # thrust is idle and the integrators reset. Without this, a hold point a few cm
                # up (the estimate's noise at the switch) lifted the vehicle off on its own.
                self.pos_ctl.reset()
                q_d, thrust = R_to_quat(R_from_yaw(self.hold[1])), self.params["MPC_THR_MIN"]
            else:
                Rd, thrust = self.pos_ctl.update(p, v, pos_sp, vel_ff, np.full(3, np.nan), self.hold[1], dt,
                                                 self.landed)
                q_d = R_to_quat(Rd)
        if rates is None:
            rates = self.att_ctl.update(R, q_d, yaw_ff)
        torque_n = self.rate_ctl.update(W, rates, dt, self.landed)
        self.target = (q_d if q_d is not None else self.target[0], rates, thrust, tm)
        self._alloc_sp = (thrust, torque_n)
        return self._allocated(thrust, torque_n)

    def _estimate(self, t):
        n = self.rng.normal(0.0, 1.0, 9) * self.est_noise
        y = self.plant.measure(n)
        v = self.plant.state[3:6] + self.rng.normal(0.0, self.vel_noise, 3)
        lat = self.plant.params.latency
        self.est = (max(t - lat, 0.0), y[0:3] + self.est_bias, v, y[3:12].reshape(3, 3), y[12:15])
        self._est_pub_us = int(round(t * 1e6))

    # -- telemetry ---------------------------------------------------------------------------------
    def _telemetry(self, t):
        for name, rate in self.rates.items():
            if rate <= 0 or t < self._next[name] or (not self.telemetry_enabled and name != "HEARTBEAT"):
                continue
            self._emit(name)
            nxt = self._next[name] + 1.0 / rate
            self._next[name] = nxt if nxt > t else t + 1.0 / rate
        for _ in range(min(5, len(self._param_queue))):
            self._param_value(self._param_queue.pop(0))

    def _emit(self, name: str):
        emit(self, name)

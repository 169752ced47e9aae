"""The offboard loop: the tuned ESO + geometric controller on the companion, PX4 inside.

Per control tick (the artefact's period ``dt``, paced on the link's clock)::

    y_k  = PX4's latest estimate (ODOMETRY), extrapolated to the tick's scheduled instant
    u_k  = OnlineController.step(y_k, r_k, task_k)      ESO + gains (fixed / schedule / policy at 20 Hz)
    every ``send_every`` ticks: SET_ATTITUDE_TARGET     type_mask 7 (R_d, thrust) or 128 (rates, thrust)

see ``setpoints.py`` for the two forms and ``params.py`` for the MC_* gains PX4 is given.
In attitude mode with a policy, PX4's MC_* gains follow the policy through a
:class:`params.GainStreamer`.

Safety (:class:`OffboardSession`): OFFBOARD is entered as PX4 requires (setpoints streamed
first, then DO_SET_MODE(1, 6), then arm). Every exit path goes through
:meth:`OffboardSession.leave`, which keeps a level hover setpoint streaming while it commands
AUTO.LAND or AUTO.LOITER, so the vehicle is never armed in OFFBOARD without setpoints; if
the command cannot get through, PX4's own offboard-loss failsafe (COM_OF_LOSS_T) takes over.
Triggers: no new estimate for ``telemetry_timeout`` s or no HEARTBEAT for
``heartbeat_timeout`` s (-> land), divergence (non-finite command, position error beyond
``max_pos_error`` m, tilt beyond ``max_tilt_deg``: a crash; or more than ``max_late_fraction``
of the last second's ticks late: the companion cannot keep up, :class:`CannotKeepUp`, which
is reported as ``aborted:late_ticks``, not as a crash; -> hold, then land), Ctrl-C (-> land),
PX4 leaving OFFBOARD by itself (-> nothing is commanded: PX4 is in charge). Each exception
carries the flight status it stands for (:func:`status_of`). Parameters changed are
restored on the way out; waits for the disarm end as soon as the link stops answering.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass, fields
from typing import Optional

import numpy as np
import torch

from metatune_torch import layout as L
from metatune_torch.online import OnlineController

from . import setpoints
from .convert import R_from_yaw, R_to_quat, yaw_from_R
from .leadin import Chunk
from .link import CommandFailed, LinkError, MavLink, SetpointStreamer
from .params import (GainStreamer, ParamClient, mc_gain_bounds, mc_gains, mode_params, thrust_to_normalised,
                     torque_scale)
from .pacing import PACES, TickPacer

log = logging.getLogger(__name__)

# a tick that sent no setpoint logs this (shared and read-only: no allocation per tick)
_NO_SETPOINT = np.full(4, np.nan)
_NO_SETPOINT.flags.writeable = False

_WHY = {"MC_YAW_TQ_CUTOFF": "PX4's 2 Hz low-pass of the yaw torque would lag the companion's yaw loop by 80 ms: "
                            "on PX4 SITL it made the yaw rate oscillate at 1.25 Hz with the motors saturated",
        "MC_BAT_SCALE_EN": "battery scaling would rescale the torque and thrust the setpoint was computed for"}


STATE_SOURCES = ("gps", "mocap")
ONBOARD = "onboard"
MODES = (*setpoints.MODES, ONBOARD)   # the setpoint forms, and the loop inside PX4


@dataclass
class OffboardConfig:
    """Settings of the offboard loop (times in vehicle seconds, see ``clock.py``)."""

    mode: str = "rates"               # "attitude": type_mask 7 (R_d + thrust); "rates": 128 (Ω + thrust);
                                      # "onboard": the loop runs in PX4's metatune_onboard module (onboard_loop.py)
    setpoint_rate_hz: float = 200.0   # SET_ATTITUDE_TARGET rate, >= 50 (a divisor of 1/dt; above: every tick)
    estimate_rate_hz: float = 125.0   # ODOMETRY asked for: EKF2's 8 ms output period (PX4 gives <= ~124 Hz)
    truth_rate_hz: float = 50.0       # HIL_STATE_QUATERNION (SIH ground truth); 0: not asked for
    telemetry_timeout: float = 0.25   # s without a new estimate -> land
    heartbeat_timeout: float = 3.0    # s without HEARTBEAT -> land
    max_pos_error: float = 4.0        # m, estimate vs reference -> divergence
    max_tilt_deg: float = 75.0        # deg -> divergence
    max_rate_sp: float = 10.0         # rad/s, clamp of rate setpoints
    max_late_fraction: float = 0.5    # of the ticks of the last second more than one period late -> hold
    extrapolate_max: float = 0.05     # s, longest extrapolation of a telemetry sample
    coast_after: float = 0.025        # s, an estimate older than this (telemetry.SampleAge) is not used:
                                      # the ESO coasts on its model (OnlineController.step(None))
    resync_after: float = 0.05        # s: after a coast this long, the first fresh estimate resets the
                                      # ESO's kinematic states (OnlineController.resync) instead of
                                      # correcting them: the coast's error is not a disturbance; 0: never
    pace: str = "vehicle"             # "vehicle": ticks follow the vehicle's clock read from its estimates
                                      # (a lockstep SITL stops its clock when starved); "bridge": the
                                      # bridge's clock (see pacing.py)
    pace_ahead_max: float = 0.02      # s, pace "vehicle": how far past the newest estimate's time a tick
                                      # may run before the loop waits for a newer one
    prestream_s: float = 0.5          # s of setpoints before asking for OFFBOARD
    command_timeout: float = 0.5      # s per COMMAND_LONG try
    command_retries: int = 3
    param_rate_hz: float = 50.0       # PARAM_SET rate limit (a rates-mode flight's set fits one 0.2 s burst)
    param_timeout: float = 0.5        # s per PARAM_SET try
    param_retries: int = 5
    stream_gains: str = "auto"        # "auto": in attitude mode with a policy; "on"; "off"
    v_max: float = 2.0                # m/s, take-off / lead-in / brake chunks
    a_max: float = 3.0                # m/s²
    settle_s: float = 1.0             # s of hover after take-off and before landing
    on_divergence: str = "AUTO.LOITER"
    on_telemetry_loss: str = "AUTO.LAND"
    on_interrupt: str = "AUTO.LAND"
    hold_before_land_s: float = 2.0   # s in hold after a divergence, then land
    land_timeout: float = 30.0        # s to wait for touchdown and disarm (while the link answers)
    link_wait_s: float = 10.0         # s to wait for a lost link to answer again (to restore the
                                      # parameters and land) before giving up on the vehicle
    wind: bool = True                 # stream the tasks' wind where the vehicle applies it (the
                                      # package's patched SIH, wind.py); false: calm air
    state_source: str = "gps"         # what EKF2 fuses: "gps" (PX4's own set-up) or "mocap" (SIH's
                                      # truth + mocap-like noise as external vision, GPS off; mocap.py)
    mocap_noise_pos: float = 0.002    # m, per axis (1 sigma), state_source "mocap"
    mocap_noise_att: float = 0.0035   # rad, per axis (1 sigma)
    mocap_delay_ms: float = 6.0       # EKF2_EV_DELAY: the mocap sample's age on arrival at PX4
    ekf2_tau_pos: float = 0.1         # EKF2_TAU_POS (s) with the mocap source; 0: leave PX4's (0.25). EKF2's
                                      # output predictor integrates the IMU ahead of its fusion horizon and
                                      # pulls towards it with this time constant: at 0.25 s SIH's accelerometer
                                      # noise (0.5/1.7/1.4 m/s^2 per axis) put the estimate 2/4/3 cm from the
                                      # truth in flight while the fused state was within 6-9 mm of the mocap
    ekf2_tau_vel: float = 0.1         # EKF2_TAU_VEL (s), the same filter's velocity time constant; 0: PX4's (0.25)
    onboard_lead_s: float = 0.1       # mode onboard: s of reference sent ahead of PX4's clock (<= 0.26 s at 5 ms:
                                      # the module holds 64 samples); a tick later than half of it aborts
    onboard_state_rate_hz: float = 100.0  # mode onboard: mt_state (DEBUG_FLOAT_ARRAY) rate asked for
    onboard_gains_timeout_s: float = 0.25  # mode onboard, a policy: the module falls back when its gains are older
    onboard_ready_timeout: float = 3.0     # mode onboard: s to wait for the module to report READY

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"offboard.mode must be one of {list(MODES)}, got {self.mode!r}")
        if not self.setpoint_rate_hz >= 50.0:
            raise ValueError(f"offboard.setpoint_rate_hz must be >= 50 Hz, got {self.setpoint_rate_hz}")
        if self.pace not in PACES:
            raise ValueError(f"offboard.pace must be one of {PACES}, got {self.pace!r}")
        if self.state_source not in STATE_SOURCES:
            raise ValueError(f"offboard.state_source must be one of {STATE_SOURCES}, got {self.state_source!r}")
        if self.state_source == "mocap" and not self.truth_rate_hz >= 30.0:
            raise ValueError(f"offboard.state_source=mocap streams SIH's truth: truth_rate_hz must be >= 30 Hz, "
                             f"got {self.truth_rate_hz}")
        if self.stream_gains not in ("auto", "on", "off"):
            raise ValueError(f"offboard.stream_gains must be auto, on or off, got {self.stream_gains!r}")
        for name in ("on_divergence", "on_telemetry_loss", "on_interrupt"):
            if getattr(self, name) not in ("AUTO.LAND", "AUTO.LOITER"):
                raise ValueError(f"offboard.{name} must be AUTO.LAND or AUTO.LOITER, got {getattr(self, name)!r}")
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, (int, float)) and not isinstance(v, bool) and not (math.isfinite(v) and v >= 0):
                raise ValueError(f"offboard.{f.name} must be finite and >= 0, got {v}")

    @classmethod
    def from_kwargs(cls, kw: dict) -> "OffboardConfig":
        known = {f.name for f in fields(cls)}
        bad = sorted(set(kw) - known)
        if bad:
            raise ValueError(f"unknown offboard setting(s) {bad}; known: {sorted(known)}")
        return cls(**kw)


class Aborted(RuntimeError):
    """The flight stopped early; ``action`` is the mode commanded (None: PX4 took over);
    ``status`` what the flight is reported as (``evaluation.backend``: ``crash`` is the
    controller's doing, ``aborted:<reason>`` is not)."""

    action: Optional[str] = None
    status = "aborted:unknown"


class TelemetryLost(Aborted):
    status = "aborted:link"


class Diverged(Aborted):
    """The controller diverged (non-finite command, position error, tilt): a crash."""

    status = "crash"


class CannotKeepUp(Aborted):
    """The companion loop fell behind (late ticks): the machine, not the controller."""

    status = "aborted:late_ticks"


class LeftOffboard(Aborted):
    status = "aborted:left_offboard"


class Interrupted(Aborted):
    """Ctrl-C (KeyboardInterrupt) in flight."""

    status = "aborted:operator"


class ParamsRefused(Aborted):
    """PX4 did not confirm the gains (PARAM_SET) before take-off."""

    status = "aborted:params"


class CommandsLost(Aborted):
    """A command (mode, arming) got no answer, or PX4 refused it."""

    status = "aborted:link"


def status_of(e: BaseException) -> str:
    """The flight status an exception that ended a flight stands for."""
    if isinstance(e, Aborted):
        return e.status
    if isinstance(e, KeyboardInterrupt):
        return Interrupted.status
    return "aborted:error"


class OffboardSession:
    """Entering and (always safely) leaving OFFBOARD; see the module docstring."""

    def __init__(self, link: MavLink, cfg: OffboardConfig, vehicle, params: ParamClient):
        self.link, self.cfg, self.vehicle, self.params = link, cfg, vehicle, params
        self.type_mask = setpoints.MODES.get(cfg.mode)   # None: onboard (no setpoints)
        self.active = False
        self._yaw = 0.0

    def _level(self, thrust: float, attitude: bool = False):
        """A level attitude (current heading), or zero rates in rates mode unless ``attitude``,
        with ``thrust`` (normalised)."""
        if attitude or self.cfg.mode == "attitude":
            self.link.send_attitude_target(self.type_mask, q=R_to_quat(R_from_yaw(self._yaw)), thrust=thrust)
        else:
            self.link.send_attitude_target(self.type_mask, rates=(0.0, 0.0, 0.0), thrust=thrust)

    def enter(self):
        """Stream idle setpoints, switch to OFFBOARD, arm (in that order, as PX4 requires)."""
        est = self.link.wait_estimate(2.0)
        self._yaw = yaw_from_R(est.R)
        streamer = SetpointStreamer(self.link, lambda: self._level(0.0), 50.0).start()
        try:
            self.link.clock.sleep(self.cfg.prestream_s)
            self._offboard_and_arm()
            log.info("OFFBOARD and armed (type_mask %d)", self.type_mask)
        except BaseException:
            streamer.stop()
            self._cleanup_after_failed_entry()
            raise
        streamer.stop()

    def _offboard_and_arm(self):
        """DO_SET_MODE OFFBOARD, then arm, each confirmed (the offboard signal already streams)."""
        kw = dict(timeout=self.cfg.command_timeout, retries=self.cfg.command_retries)
        self.link.set_mode("OFFBOARD", **kw)
        self.link.wait_mode("OFFBOARD", 2.5)
        self.link.arm(**kw)
        self.link.wait_armed(True, 2.5)
        self.active = True

    def _cleanup_after_failed_entry(self):
        try:
            if self.link.armed:
                self.link.disarm(timeout=self.cfg.command_timeout, retries=self.cfg.command_retries)
            if self.link.mode_name == "OFFBOARD":
                self.link.set_mode("AUTO.LOITER", timeout=self.cfg.command_timeout, retries=1)
        except LinkError as e:
            log.error("after a failed OFFBOARD entry: %s", e)

    def leave(self, action: str, reason: str, normal: bool = False) -> bool:
        """Command ``action`` (AUTO.LAND / AUTO.LOITER) while a level hover setpoint keeps the
        offboard signal alive; then restore parameters. Returns whether PX4 accepted."""
        log.log(logging.INFO if normal else logging.WARNING, "leaving OFFBOARD (%s): commanding %s", reason, action)
        est = self.link.estimate
        if est is not None:
            self._yaw = yaw_from_R(est.R)
        hover = thrust_to_normalised(self.vehicle.hover_thrust, self.vehicle)
        ok = False
        # a level attitude in either mode: zero rates would hold whatever tilt the vehicle has
        with SetpointStreamer(self.link, lambda: self._level(hover, attitude=True), 50.0):
            try:
                self.link.set_mode(action, timeout=self.cfg.command_timeout, retries=self.cfg.command_retries)
                ok = True
            except LinkError as e:
                log.error("could not command %s (%s); PX4's offboard-loss failsafe (COM_OF_LOSS_T) takes over",
                          action, e)
        self.active = False
        self.restore_params()
        return ok

    def restore_params(self) -> bool:
        """Restore what was changed if the link is alive (else log what is left: a later
        call, e.g. ``PX4Backend.close``, tries again). Returns whether nothing is left."""
        if not self.params.original:
            return True
        if self.link.heartbeat_age() > self.cfg.heartbeat_timeout or \
                self.link.estimate_age() > 2 * self.cfg.telemetry_timeout:
            log.error("link lost: parameters NOT restored yet: %s", self.params.original)
            return False
        return not self.params.restore()

    def link_alive(self) -> bool:
        return self.link.heartbeat_age() <= self.cfg.heartbeat_timeout and \
            self.link.estimate_age() <= 2 * self.cfg.telemetry_timeout

    def wait_disarmed(self, timeout: float) -> bool:
        """Wait up to ``timeout`` s for the disarm, but only while the link answers: a dead
        link is not waited out (LinkError as soon as no HEARTBEAT came for heartbeat_timeout)."""
        hb = self.cfg.heartbeat_timeout
        self.link.wait_for(lambda: (not self.link.armed) or self.link.heartbeat_age() > hb, timeout, "disarmed")
        if self.link.armed:
            raise LinkError(f"no HEARTBEAT for {hb} s while waiting for the disarm")
        return True

    def land(self, reason: str = "done") -> bool:
        """AUTO.LAND and wait for touchdown and disarm (PX4 disarms itself after landing)."""
        if not self.leave("AUTO.LAND", reason, normal=True):
            return False
        try:
            self.wait_disarmed(self.cfg.land_timeout)
            log.info("landed and disarmed")
            return True
        except LinkError:
            if self.link.landed_state == 1 and self.link.armed:  # MAV_LANDED_STATE_ON_GROUND
                try:
                    self.link.disarm(timeout=self.cfg.command_timeout, retries=self.cfg.command_retries)
                    return True
                except LinkError as e:
                    log.error("could not disarm after landing: %s", e)
            log.error("vehicle still armed %.0f s after AUTO.LAND", self.cfg.land_timeout)
            return False


class OffboardLoop:
    """Runs reference chunks through an :class:`OnlineController` against PX4."""

    def __init__(self, link: MavLink, artefact, cfg: OffboardConfig, params: ParamClient, airframe=None):
        self.link, self.art, self.cfg, self.params = link, artefact, cfg, params
        # the flown airframe's rotors scale MC_* and thrust; the controller keeps the artefact's model
        self.vehicle, self.dt = airframe or artefact.vehicle, float(artefact.dt)
        self.send_every = send_every(cfg.setpoint_rate_hz, self.dt)
        if 1.0 / (self.send_every * self.dt) < 50.0 - 1e-9:
            raise ValueError(f"setpoint rate {1 / (self.send_every * self.dt):.1f} Hz < 50 Hz at dt = {self.dt} s")
        self.type_mask = setpoints.MODES.get(cfg.mode)   # None: onboard (no setpoints)
        self.cos_tilt = math.cos(math.radians(cfg.max_tilt_deg))
        self.streamer: Optional[GainStreamer] = None
        self.rate_gain = None
        self.ticks = self.stale = self.coasted = self.resynced = 0
        self._coast_run = 0   # consecutive coasted ticks
        self.pacer = TickPacer(link, cfg, self.dt, cannot_keep_up(cfg, self.dt))
        self.compute_s = []   # per tick: controller time, s
        self._last_est_t = None
        self.wind = None      # a wind.WindStream while the tasks' wind is applied

    # -- set-up ----------------------------------------------------------------------------------
    def configure_telemetry(self) -> dict:
        """Ask for ODOMETRY (and ground truth) at the configured rates; returns what was accepted."""
        kw = dict(timeout=self.cfg.command_timeout, retries=self.cfg.command_retries)
        got = {}
        for name, rate in (("ODOMETRY", self.cfg.estimate_rate_hz), ("HIL_STATE_QUATERNION", self.cfg.truth_rate_hz)):
            if rate <= 0:
                continue
            try:
                self.link.set_message_interval(name, rate, **kw)
                got[name] = rate
            except LinkError as e:
                log.warning("%s at %g Hz not available: %s", name, rate, e)
        if "HIL_STATE_QUATERNION" in got:
            try:
                self.link.request_message("GPS_GLOBAL_ORIGIN", **kw)
            except LinkError as e:
                log.info("GPS_GLOBAL_ORIGIN not available (%s); ground truth will be aligned to the estimate", e)
        return got

    def apply_gains(self, gains: torch.Tensor, owned: Optional[dict] = None) -> tuple:
        """Set PX4's MC_* from gains (18,) (k_R = [6:9], k_Ω = [9:12]) and the parameters the
        mode depends on (``params.mode_params``: in rates mode MC_YAW_TQ_CUTOFF = 0,
        MC_BAT_SCALE_EN = 0); all confirmed, their originals on disk first, restored at the
        end; ``owned`` more parameters set the same way (e.g. the mocap source's EKF2 ones).
        Returns (values set, MC_* values the gains asked for outside PX4's range)."""
        g = gains.detach().cpu().double().reshape(-1).numpy()
        mode = self.cfg.mode
        _, _, notes = mc_gain_bounds(self.vehicle, mode).project(g[L.G_KR], g[L.G_KW])
        values, clamped = mc_gains(g[L.G_KR], g[L.G_KW], self.vehicle, mode)
        what = ("the companion's torque is unchanged (the rate setpoint divides by the confirmed MC_*RATE_P); "
                "PX4's own gyro damping on that axis is the bound" if mode == "rates" else
                "PX4's attitude/rate loops fly the bound")
        for n in notes:
            log.warning("px4: gain %s (outside what PX4's MC_* ranges can express: params.mc_gain_bounds): %s",
                        n, what)
        for c in clamped:
            log.info("px4: MC value at PX4's range: %s", c)
        extra = mode_params(mode)
        for name, v in extra.items():
            log.info("px4: %s mode: %s = %g (%s)", mode, name, v, _WHY.get(name, "the setpoint form needs it"))
        extra.update(owned or {})
        self.params.set_many({**values, **extra})
        self.rate_gain = torque_scale(self.vehicle) * np.array(
            [self.params.current[n] for n in ("MC_ROLLRATE_P", "MC_PITCHRATE_P", "MC_YAWRATE_P")])
        return {**values, **extra}, clamped

    def start_gain_streaming(self):
        on = self.cfg.stream_gains == "on" or (self.cfg.stream_gains == "auto" and self.cfg.mode == "attitude"
                                                and self.art.is_policy)
        if on:
            self.streamer = GainStreamer(self.params, self.vehicle, self.cfg.mode).start()

    def stop_gain_streaming(self):
        if self.streamer is not None:
            self.streamer.stop()
            self.streamer = None

    # -- the loop ---------------------------------------------------------------------------------
    def run(self, ctl: OnlineController, chunk: Chunk, record: Optional[dict] = None, wind=None):
        """Fly ``chunk`` (ticks k = 0..n−1); ``record`` (dict of lists) collects per-tick logs;
        ``wind`` (n, 6) the task's wrench ``[d_f N world NED, d_τ N·m body FRD]``, sent to the
        vehicle each tick while :attr:`wind` streams (the controller never reads it)."""
        clock = self.link.clock
        stream = self.wind if wind is not None else None
        for k in range(chunk.n):
            tick = self.pacer.wait()
            if stream is not None:
                stream.send(wind[k])
            self._tick(ctl, chunk, k, tick.now, tick.t_tick, record)
            self.compute_s.append(clock.wall(clock.now() - tick.now))
        if stream is not None:
            stream.calm()

    @property
    def overruns(self) -> int:
        return self.pacer.overruns

    @property
    def late_s(self) -> list:
        return self.pacer.late_s

    def _tick(self, ctl, chunk, k, now, t_tick, record):
        link, cfg = self.link, self.cfg
        est = check_link(link, cfg, now)
        self.stale += est.t_rx == self._last_est_t
        self._last_est_t = est.t_rx
        # the ESO's time base is the tick schedule, so a late tick sees the state of its own
        # instant, not a jump (the command is late, the estimate is not)
        age = self.pacer.age(est, t_tick)
        s = est.extrapolated(t_tick, cfg.extrapolate_max, age=age)
        r, f = chunk.ref[k:k + 1], chunk.task_k[k:k + 1]
        if age > cfg.coast_after and ctl.xh is not None:
            # a sample this old (telemetry stalled, or delivered in a burst after a stall)
            # would read to the ESO as a disturbance of ~ m v / (age dt): coast on the model
            self.coasted += 1
            self._coast_run += 1
            y = None
        else:
            y = torch.as_tensor(s.y(), dtype=ctl.dtype)[None]
            if cfg.resync_after > 0 and self._coast_run * self.dt >= cfg.resync_after - 1e-9:
                ctl.resync(y, torch.as_tensor(s.v, dtype=ctl.dtype)[None])
                self.resynced += 1
                log.info("px4: fresh estimate after %.0f ms of coasting: ESO states reset to it (disturbance "
                         "estimates kept)", self._coast_run * self.dt * 1e3)
            self._coast_run = 0
        u = ctl.step(y, r, f)
        gains = ctl.gains
        if not bool(torch.isfinite(u).all()):
            raise make_abort(Diverged, "non-finite command", cfg.on_divergence)
        self._check_divergence(s, r)
        sent = _NO_SETPOINT  # what went to PX4 this tick (rates mode): Ω_sp rad/s FRD, thrust 0..1
        if k % self.send_every == 0:
            if cfg.mode == "attitude":
                q, thr = setpoints.attitude_setpoint(ctl.controller, ctl.xh, r, gains[:, L.G_THETA], u, self.vehicle,
                                                     Rd=getattr(ctl, "desired", None))
                link.send_attitude_target(self.type_mask, q=q, thrust=thr)
            else:
                rates, thr = setpoints.rates_setpoint(u, ctl.xh[0, L.XH_W].numpy(), self.rate_gain, self.vehicle,
                                                      cfg.max_rate_sp)
                link.send_attitude_target(self.type_mask, rates=rates, thrust=thr)
                sent = np.append(rates, thr)
        if self.streamer is not None and k % self.art.period_steps == 0:
            g = gains[0].numpy()
            self.streamer.update(g[L.G_KR], g[L.G_KW])
        self.ticks += 1
        if record is not None:
            self._record(record, est, s, now, t_tick, gains[0].numpy(), u[0].numpy(), ctl.xh[0].numpy(), sent)

    def _check_divergence(self, s, r):
        """Position error and tilt of the (extrapolated) estimate ``s`` against the reference
        sample ``r`` (1,25): a crash (:class:`Diverged`) beyond the configured bounds."""
        cfg = self.cfg
        err = float(np.linalg.norm(s.p - r[0, L.R_P].numpy()))
        if err > cfg.max_pos_error:
            raise make_abort(Diverged, f"position error {err:.2f} m > {cfg.max_pos_error} m", cfg.on_divergence)
        if s.R[2, 2] < self.cos_tilt:
            raise make_abort(Diverged, f"tilt beyond {cfg.max_tilt_deg} deg", cfg.on_divergence)

    def _record(self, record, est, s, now, t_tick, gains, u, xh, sent):
        """One tick of the flight log (``new_record``'s lists): estimate ``s`` at the tick, the
        truth there, the gains, command and estimate of the loop, the sample times, the setpoint."""
        tr = truth_at(self.link, self.cfg, now, t_tick)
        record["pos_est"].append(s.p)
        record["pos_true"].append(tr.p if tr is not None else np.full(3, np.nan))
        record["att_true"].append(tr.R.reshape(9) if tr is not None else np.full(9, np.nan))
        record["att_est"].append(s.R.reshape(9))
        record["gains"].append(np.array(gains, dtype=np.float64))
        record["u"].append(np.array(u, dtype=np.float64))
        record["xh"].append(np.array(xh, dtype=np.float64))
        record["t_sample"].append(np.array([est.t_vehicle, est.t_rx, now]))
        record["sp"].append(sent)
        record["t_tick"].append(t_tick)


def parse_setting(text: str) -> tuple:
    """``KEY=VALUE`` from a command line -> ``(key, value)``, VALUE an int, a float, a bool
    (true/false) or else the string; raises ValueError (for an :class:`OffboardConfig` field)."""
    k, sep, v = text.partition("=")
    if not sep or not k:
        raise ValueError(f"expected KEY=VALUE, got {text!r}")
    for cast in (int, float):
        try:
            return k, cast(v)
        except ValueError:
            pass
    return k, {"true": True, "false": False}.get(v.lower(), v)


def send_every(setpoint_rate_hz: float, dt: float) -> int:
    """Ticks of ``dt`` s between two setpoints sent at ``setpoint_rate_hz`` (every tick when
    the rate is at or above the control rate ``1/dt``)."""
    return max(1, int(round(1.0 / (setpoint_rate_hz * dt))))


def cannot_keep_up(cfg: OffboardConfig, dt: float):
    """``TickPacer``'s ``on_late``: a controller starved of CPU flies worse than PX4's own: hand over."""
    def on_late(n_late: int, n_window: int):
        raise make_abort(CannotKeepUp, f"companion loop cannot keep up: {n_late} of the last {n_window} "
                                       f"ticks late by more than {dt * 1e3:.0f} ms", cfg.on_divergence)
    return on_late


def truth_at(link: MavLink, cfg: OffboardConfig, now: float, t_tick: float):
    """SIH's ground truth at the tick (None if none arrived in 0.2 s). Where PX4 stamps it with
    its own sample time (the package's SITL patch; v1.16 sends ``time_usec = 0``) and the ticks
    follow the vehicle's clock, it is extrapolated to the tick's vehicle time exactly, the
    instant the estimate is taken at; else by its arrival on the bridge clock: to the tick's
    instant when the bridge clock paces, to ``now`` otherwise."""
    tr = link.truth
    if tr is None or now - tr.t_rx >= 0.2:
        return None
    if cfg.pace == "vehicle" and tr.t_vehicle > 0:
        return tr.extrapolated(t_tick, cfg.extrapolate_max, age=t_tick - tr.t_vehicle)
    return tr.extrapolated(t_tick if cfg.pace == "bridge" else now, cfg.extrapolate_max)


def check_link(link: MavLink, cfg: OffboardConfig, now: float):
    """The per-tick safety checks of any OFFBOARD loop (this one, ``stock.StockPX4``'s):
    a fresh estimate, a HEARTBEAT, PX4 still armed in OFFBOARD; returns the estimate or
    raises the abort that stands for what failed."""
    est = link.estimate
    if est is None or now - est.t_rx > cfg.telemetry_timeout:
        raise make_abort(TelemetryLost, f"no estimate for {cfg.telemetry_timeout} s", cfg.on_telemetry_loss)
    if link.heartbeat_age() > cfg.heartbeat_timeout:
        raise make_abort(TelemetryLost, f"no HEARTBEAT for {cfg.heartbeat_timeout} s", cfg.on_telemetry_loss)
    if link.mode_name != "OFFBOARD" or not link.armed:
        raise make_abort(LeftOffboard, f"PX4 is in {link.mode_name} ({'armed' if link.armed else 'disarmed'})", None)
    return est


def make_abort(cls, reason: str, action: Optional[str] = None):
    """An ``Aborted`` of type ``cls`` whose way out is ``action`` (None: PX4 is in charge)."""
    e = cls(reason)
    e.action = action
    return e


def abort_for(e: BaseException, cfg: OffboardConfig, active: bool) -> Optional[Aborted]:
    """The ``Aborted`` an exception raised mid-flight stands for, shared by every OFFBOARD
    flight (``backend.PX4Backend``, ``stock.StockPX4``): itself, a refused command, a lost
    link or Ctrl-C, each with the action its config asks for while the session is ``active``;
    None for anything else (a bug, which the caller re-raises after making the vehicle safe)."""
    if isinstance(e, Aborted):
        return e
    if isinstance(e, CommandFailed):
        out = make_abort(CommandsLost, f"PX4 refused a command: {e}", cfg.on_interrupt if active else None)
        out.status = "aborted:refused"
        return out
    if isinstance(e, LinkError):
        return make_abort(CommandsLost, f"link: {e}", cfg.on_telemetry_loss if active else None)
    if isinstance(e, KeyboardInterrupt):
        return make_abort(Interrupted, "interrupted by the operator (Ctrl-C)", cfg.on_interrupt if active else None)
    return None


def flight_statuses(done, aborted: Optional[Aborted]) -> list:
    """Per task: ok if flown to its end; the abort's status for the first task not done;
    aborted:not_flown for the later ones."""
    out, first = [], True
    for d in done:
        if d:
            out.append("ok")
        elif aborted is not None and first:
            out.append(status_of(aborted))
            first = False
        else:
            out.append("aborted:not_flown")
    return out


def new_record() -> dict:
    return {k: [] for k in ("pos_est", "pos_true", "att_true", "att_est", "gains", "u", "xh", "t_sample", "sp",
                            "t_tick")}


def handover(new: OnlineController, old: Optional[OnlineController]) -> OnlineController:
    """Continue ``old``'s observer in ``new`` (next chunk): estimate, last command and gains
    carry over, so the ESO update of the first tick is not skipped."""
    if old is not None and old.xh is not None:
        new.reset(old.xh)
        new.u, new.gains = old.u, old.gains
    return new

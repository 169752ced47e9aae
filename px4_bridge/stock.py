"""PX4's own position controller flying the same plan as :class:`backend.PX4Backend`.

The baseline of ``benchmarks/px4_vs_stock.py``: the companion only streams
``SET_POSITION_TARGET_LOCAL_NED`` (position + velocity + acceleration + yaw of the reference,
MAV_FRAME_LOCAL_NED) at ``setpoint_rate_hz`` (50 Hz) through OFFBOARD, and PX4's stock
``mc_pos_control`` / attitude / rate loops fly it with whatever parameters the vehicle has
(on a fresh SITL: PX4's defaults). Nothing is set on the vehicle.

What is shared with the companion loop, not copied: the flight plan (take-off, hover,
lead-in onto each task, the task, brake, hover: ``PX4Backend._plan`` over ``leadin.py``), the
link (the backend's :class:`link.MavLink`, so both can fly on one SITL from one process), the
truth set-up (``_wait_truth``), the refusal to start while armed (``_ready``), the way out
(``_finish``: land after success, hold-then-land after a divergence, nothing after PX4 left
OFFBOARD by itself), the statuses and the :class:`FlightLog` (``_log``). OFFBOARD is entered
and left by :class:`offboard.OffboardSession` with a position hold in place of its level
attitude setpoint.

Per task tick (the tasks' ``dt``) the estimate and SIH's ground truth are logged exactly as
the companion logs them (ticks paced by the same ``pacing.TickPacer``, on the vehicle's clock by
default; estimate extrapolated to the tick, truth by its arrival time: PX4 sends
``time_usec = 0`` in HIL_STATE_QUATERNION), so the two RMSEs are comparable sample for
sample. Late ticks are counted and an overloaded
companion (over ``max_late_fraction`` of a second's ticks late) aborts as ``aborted:late_ticks``
(the stock controller itself does not depend on the tick being on time, but the reference
it is given does).
"""
from __future__ import annotations

import logging
import math

import numpy as np
import torch

from metatune_torch import layout as L
from metatune_torch.evaluation.backend import BackendError, FlightLog
from metatune_torch.tasks import TaskBatch

from . import environment
from .backend import PX4Backend
from .link import LinkError
from .offboard import (Diverged, Interrupted, OffboardSession, ParamsRefused, abort_for, cannot_keep_up, check_link,
                       flight_statuses, make_abort, new_record, send_every, truth_at)
from .pacing import TickPacer
from .params import ParamError

log = logging.getLogger(__name__)

# SET_POSITION_TARGET_LOCAL_NED type_mask: position, velocity, acceleration and yaw used;
# yaw rate ignored (POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE = 2048)
TYPE_MASK_PVA_YAW = 0b0000_1000_0000_0000


class PositionHoldSession(OffboardSession):
    """:class:`OffboardSession` whose idle / exit setpoint is a position hold where the
    vehicle is (SET_POSITION_TARGET_LOCAL_NED), not a level attitude; no parameters."""

    def __init__(self, link, cfg, vehicle):
        super().__init__(link, cfg, vehicle, params=None)
        self.hold = None

    def _hold_here(self):
        est = self.link.estimate
        if est is not None:
            self.hold = np.array(est.p, dtype=np.float64)

    def _level(self, thrust: float, attitude: bool = False):
        if self.hold is None:
            self._hold_here()
        self.link.send_position_target(self.hold, yaw=self._yaw, type_mask=TYPE_MASK_PVA_YAW)

    def enter(self):
        self._hold_here()
        super().enter()

    def leave(self, action: str, reason: str, normal: bool = False) -> bool:
        self._hold_here()
        return super().leave(action, reason, normal)

    def restore_params(self) -> bool:  # nothing is changed on the vehicle
        return True


class StockPX4:
    """Flies a :class:`TaskBatch` with PX4's position controller, on ``backend``'s link and
    plan (module docstring). ``setpoint_rate_hz`` ≥ 2 (PX4's offboard minimum); ticks run
    at the tasks' ``dt`` for the log, setpoints are sent every ``round(1 / (rate · dt))`` ticks."""

    name = "px4-stock"

    def __init__(self, backend: PX4Backend, setpoint_rate_hz: float = 50.0):
        if not setpoint_rate_hz >= 2.0:
            raise ValueError(f"setpoint_rate_hz must be >= 2 (PX4's offboard minimum), got {setpoint_rate_hz}")
        self.backend, self.setpoint_rate_hz = backend, float(setpoint_rate_hz)
        self.ticks = self.stale = 0
        self.pacer = None

    @property
    def overruns(self) -> int:
        return 0 if self.pacer is None else self.pacer.overruns

    @property
    def late_s(self) -> list:
        return [] if self.pacer is None else self.pacer.late_s

    @torch.no_grad()
    def fly(self, tasks: TaskBatch, vehicle=None) -> FlightLog:
        """One flight: take-off, every task (lead-in, task, brake), land. ``vehicle`` the
        airframe (for the exit hover only; default the backend's, else SIH's quad-X)."""
        from metatune_torch.vehicles import SIH_QUADX

        be, cfg = self.backend, self.backend.cfg
        tasks = tasks.to(dtype=torch.float64, device="cpu")
        B, dt = tasks.batch, float(tasks.dt)
        every = send_every(self.setpoint_rate_hz, dt)
        link = be._connect()
        try:
            be._ready(link)
        except LinkError as e:
            raise BackendError(f"px4: {e}") from None
        session = PositionHoldSession(link, cfg, vehicle or be.vehicle or SIH_QUADX)
        recs, done = [None] * B, [False] * B
        self.ticks = self.stale = 0
        self.pacer = None
        aborted, rates, truth = None, {}, False
        env = environment.FlightEnvironment(cfg.state_source)
        try:
            rates = self._configure_telemetry(link)
            est = link.wait_estimate(2.0)
            truth = be._wait_truth(link, est) if "HIL_STATE_QUATERNION" in rates else False
            params = be._client(link)
            env = environment.prepare(link, params, cfg, tasks, truth, seed=be._flights)
            if env.owned:   # PX4's own controller flies with its stock gains; only the state source changes
                try:
                    params.set_many(env.owned)
                except ParamError as e:
                    raise make_abort(ParamsRefused, f"PX4 did not take the mocap source's parameters: {e}") from None
            est = environment.wait_ready(env, link)
            plan = be._plan(tasks, est)
            session.enter()
            self._fly_plan(link, plan, recs, done, dt, every, tasks.dist.numpy(), env.wind)
        except BaseException as e:
            aborted = abort_for(e, cfg, session.active)
            if aborted is None:  # a bug: never leave the vehicle in OFFBOARD
                if session.active:
                    session.leave(cfg.on_interrupt, f"{type(e).__name__}: {e}")
                be.restore_params(wait=False)
                env.stop()
                raise
        finally:
            be._flights += 1
        if aborted is not None:
            log.error("px4-stock: flight aborted (%s): %s", aborted.status, aborted)
        status = flight_statuses(done, aborted)
        halt = be._finish(session, aborted)
        be.restore_params(wait=halt is None)
        env.stop()
        info = {"backend": self.name, "url": be.url, "controller": "PX4 mc_pos_control (stock parameters)",
                "setpoint": "SET_POSITION_TARGET_LOCAL_NED p+v+a+yaw", "type_mask": TYPE_MASK_PVA_YAW,
                "setpoint_rate_hz": 1.0 / (every * dt), "telemetry_requested": rates,
                "truth_source": "hil_state_quaternion" if truth else "estimate", "truth_frame": link.truth_frame.how,
                "ticks": self.ticks, "overruns": self.overruns, "stale_estimates": self.stale, "coasted_ticks": 0,
                "tick_late_ms": _stats(self.late_s), "aborted": None if aborted is None else str(aborted),
                "halt": halt, **env.info(cfg), "sensor_noise_applied": False,
                "params_left_changed": be._store().snapshot() if be.originals is not None else {}}
        out = be._log(tasks, recs, truth, info, status, halt)
        if isinstance(aborted, Interrupted):
            from .backend import FlightInterrupted
            raise FlightInterrupted(out)
        return out

    def _configure_telemetry(self, link) -> dict:
        cfg = self.backend.cfg
        kw = dict(timeout=cfg.command_timeout, retries=cfg.command_retries)
        got = {}
        for name, rate in (("ODOMETRY", cfg.estimate_rate_hz), ("HIL_STATE_QUATERNION", cfg.truth_rate_hz)):
            if rate <= 0:
                continue
            try:
                link.set_message_interval(name, rate, **kw)
                got[name] = rate
            except LinkError as e:
                log.warning("%s at %g Hz not available: %s", name, rate, e)
        if "HIL_STATE_QUATERNION" in got:
            try:
                link.request_message("GPS_GLOBAL_ORIGIN", **kw)
            except LinkError as e:
                log.info("GPS_GLOBAL_ORIGIN not available (%s); ground truth will be aligned to the estimate", e)
        return got

    def _fly_plan(self, link, plan, recs, done, dt: float, every: int, dist=None, wind=None):
        cfg = self.backend.cfg
        cos_tilt = math.cos(math.radians(cfg.max_tilt_deg))
        # the companion's pacing (bridge or vehicle clock) and late-tick rules, so both fly the
        # reference on the same time base
        pacer = self.pacer = TickPacer(link, cfg, dt, cannot_keep_up(cfg, dt))
        last_t = None
        for chunk, i in plan:
            rec = None
            if i is not None:
                rec = recs[i] = new_record()
            stream = wind if i is not None else None
            for k in range(chunk.n):
                tick = pacer.wait()
                if stream is not None:
                    stream.send(dist[i, k])
                now, t_tick = tick.now, tick.t_tick
                est = check_link(link, cfg, now)
                r = chunk.ref[k].numpy()
                if k % every == 0:
                    link.send_position_target(r[L.R_P], r[L.R_V], r[L.R_A], yaw=float(r[L.R_YAW][0]),
                                              type_mask=TYPE_MASK_PVA_YAW)
                self.stale += est.t_rx == last_t
                last_t = est.t_rx
                s = est.extrapolated(t_tick, cfg.extrapolate_max, age=pacer.age(est, t_tick))
                err = float(np.linalg.norm(s.p - r[L.R_P]))
                if err > cfg.max_pos_error:
                    raise make_abort(Diverged, f"position error {err:.2f} m > {cfg.max_pos_error} m", cfg.on_divergence)
                if s.R[2, 2] < cos_tilt:
                    raise make_abort(Diverged, f"tilt beyond {cfg.max_tilt_deg} deg", cfg.on_divergence)
                self.ticks += 1
                if rec is not None:
                    tr = truth_at(link, cfg, now, t_tick)
                    rec["pos_est"].append(s.p)
                    rec["pos_true"].append(tr.p if tr is not None else np.full(3, np.nan))
                    rec["att_true"].append(tr.R.reshape(9) if tr is not None else np.full(9, np.nan))
                    rec["att_est"].append(s.R.reshape(9))
                    rec["gains"].append(np.full(18, np.nan))
                    rec["u"].append(np.full(4, np.nan))
            if stream is not None:
                stream.calm()
            if i is not None:
                done[i] = True


def _stats(xs) -> dict:
    if not xs:
        return {}
    a = np.asarray(xs) * 1e3
    return {"mean": float(a.mean()), "p99": float(np.percentile(a, 99)), "max": float(a.max())}

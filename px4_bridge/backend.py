"""``PX4Backend``: the evaluation ``Backend`` (``metatune_torch.evaluation.backend``) on PX4.

``fly(artefact, tasks)`` flies the B tasks one after another in one flight::

    connect (once) -> ODOMETRY / HIL_STATE_QUATERNION rates -> MC_* gains (params.py)
    -> OFFBOARD + arm -> take-off to the first task's altitude -> hover
    -> for each task: lead-in onto its first state -> the task (logged) -> brake
    -> hover -> AUTO.LAND -> disarm -> parameters restored

The take-off, lead-in and brake chunks (``leadin.py``) match the tasks' states up to jerk,
so each task starts on its reference at its own speed, as on the ``sim`` backend. The task
ticks are logged into a :class:`FlightLog`: ``pos``/``att`` are SIH's ground truth
(HIL_STATE_QUATERNION) where PX4 sends it, else PX4's estimate (``info["truth_source"]``);
``pos_est`` is PX4's estimate (EKF), so the tracking error is reported against both.
A flight that is aborted (divergence, lost telemetry, PX4 leaving OFFBOARD) marks its task
and every later one crashed (their unflown ticks are NaN) and ends with hold / land.

What PX4 cannot do, and so is not flown: the tasks' wind ``tasks.dist`` (SIH has no wind)
and their sensor noise ``tasks.noise`` (PX4's EKF has its own); both are reported in ``info``.
"""
from __future__ import annotations

import logging
import math
from dataclasses import asdict, replace
from typing import Optional, Union

import numpy as np
import torch

from metatune_torch import layout as L
from metatune_torch.closed_loop import CrashCriteria
from metatune_torch.evaluation.backend import FlightLog
from metatune_torch.online import OnlineController
from metatune_torch.tasks import TaskBatch
from metatune_torch.vehicles import get_vehicle

from . import leadin
from .clock import Clock
from .convert import yaw_from_R
from .link import DEFAULT_URL, LinkError, MavLink
from .offboard import (Aborted, LeftOffboard, OffboardConfig, OffboardLoop, OffboardSession, handover,
                       new_record)
from .params import ParamClient

log = logging.getLogger(__name__)


class PX4Backend:
    """Backend ``px4``. ``url`` a pymavlink connection URL; ``connect_timeout`` s;
    ``time_scale`` vehicle s per wall s (PX4_SIM_SPEED_FACTOR, 1 for real time); ``crash``
    CrashCriteria (or a mapping) applied to the logged state; ``vehicle`` the airframe PX4
    flies (VehicleParams, preset name or mapping; None: the artefact's); every other keyword
    is an :class:`OffboardConfig` field (mode, setpoint_rate_hz, estimate_rate_hz, ...)."""

    name = "px4"

    def __init__(self, url: str = DEFAULT_URL, connect_timeout: float = 15.0, time_scale: float = 1.0,
                 crash: Union[CrashCriteria, dict, None] = None, vehicle=None, **offboard):
        self.url, self.connect_timeout = str(url), float(connect_timeout)
        # the airframe PX4 flies: its rotors set the MC_* scale and the thrust normalisation
        # (None: the artefact's own model); the controller always uses the artefact's model
        self.vehicle = None if vehicle is None else get_vehicle(vehicle)
        self.clock = Clock(time_scale)
        self.cfg = OffboardConfig.from_kwargs(offboard)
        self.crash = crash if isinstance(crash, CrashCriteria) else CrashCriteria(**dict(crash or {}))
        self.link: Optional[MavLink] = None
        self._unrestored = []  # ParamClients whose changes could not be undone yet (link was down)

    def close(self):
        """Restore any parameters still pending, then close the link."""
        if self.link is not None:
            for pc in self._unrestored:
                if pc.original and self.link.heartbeat_age() < self.cfg.heartbeat_timeout:
                    pc.restore()
            self._unrestored = [pc for pc in self._unrestored if pc.original]
            if self._unrestored:
                log.error("px4: parameters left changed on the vehicle: %s",
                          {k: v for pc in self._unrestored for k, v in pc.original.items()})
            self.link.close()
            self.link = None

    def _connect(self) -> MavLink:
        if self.link is None or self.link.heartbeat_age() > self.cfg.heartbeat_timeout:
            self.close()
            self.link = MavLink(self.url, clock=self.clock).connect(self.connect_timeout)
        return self.link

    @torch.no_grad()
    def fly(self, artefact, tasks: TaskBatch) -> FlightLog:
        if not math.isclose(tasks.dt, artefact.dt, rel_tol=0, abs_tol=1e-12):
            raise ValueError(f"tasks.dt ({tasks.dt} s) must equal the artefact's control period artefact.dt "
                             f"({artefact.dt} s)")
        tasks = tasks.to(dtype=torch.float64, device="cpu")
        B, dt = tasks.batch, tasks.dt
        wind = bool(tasks.dist.abs().max() > 0)
        if wind:
            log.warning("px4: the tasks' wind cannot be applied on PX4 (SIH has no wind); flown in calm air")
        link = self._connect()
        self._ready(link)
        cfg = self.cfg
        params = ParamClient(link, rate_hz=cfg.param_rate_hz, timeout=cfg.param_timeout, retries=cfg.param_retries)
        airframe = self.vehicle or artefact.vehicle
        loop = OffboardLoop(link, artefact, cfg, params, airframe)
        rates = loop.configure_telemetry()
        est = link.wait_estimate(2.0)
        truth = self._wait_truth(link, est) if "HIL_STATE_QUATERNION" in rates else False
        aux = artefact if (artefact.is_policy or artefact.gains.shape[0] == 1) else replace(artefact,
                                                                                            gains=artefact.gains[:1])
        session = OffboardSession(link, cfg, airframe, params)
        recs = [None] * B
        aborted, reason, values, clamped = None, None, {}, []
        try:
            values, clamped = loop.apply_gains(self._first_gains(aux, est, tasks))
            plan = self._plan(tasks, est)
            session.enter()
            loop.start_gain_streaming()
            self._fly_all(loop, aux, artefact, tasks, recs, plan)
        except Aborted as e:
            aborted, reason = e, str(e)
            log.error("px4: flight aborted: %s", e)
        except BaseException as e:  # Ctrl-C or a bug: never leave the vehicle in OFFBOARD
            loop.stop_gain_streaming()
            if session.active:
                session.leave(cfg.on_interrupt, f"{type(e).__name__}: {e}")
            session.restore_params()
            if params.original:
                self._unrestored.append(params)
            raise
        finally:
            loop.stop_gain_streaming()
        self._finish(session, aborted)
        if params.original:
            self._unrestored.append(params)
        info = {"backend": self.name, "url": self.url, "mode": cfg.mode, "type_mask": loop.type_mask,
                "setpoint_rate_hz": 1.0 / (loop.send_every * dt), "telemetry_requested": rates,
                "truth_source": "hil_state_quaternion" if truth else "estimate",
                "truth_frame": link.truth_frame.how, "mc_params": values, "mc_clamped": clamped,
                "ticks": loop.ticks, "overruns": loop.overruns, "stale_estimates": loop.stale,
                "tick_compute_ms": _stats(loop.compute_s), "tick_late_ms": _stats(loop.late_s),
                "aborted": reason, "wind_applied": False, "wind_requested": wind, "sensor_noise_applied": False,
                "config": asdict(cfg), "vehicle": airframe.to_dict()}
        return self._log(tasks, recs, truth, info)

    # -- pieces ----------------------------------------------------------------------------------
    def _wait_truth(self, link, est) -> bool:
        try:
            link.wait_for(lambda: link.counts.get("HIL_STATE_QUATERNION", 0) > 0, 1.0, "HIL_STATE_QUATERNION")
        except LinkError:
            log.warning("px4: no HIL_STATE_QUATERNION (not SIH?): ground truth = PX4's estimate")
            return False
        if not link.truth_frame.ready:
            try:
                link.wait_for(lambda: link.truth_frame.ready, 0.5, "GPS_GLOBAL_ORIGIN")
            except LinkError:
                with link._cv:
                    link.truth_frame.align(link._last["HIL_STATE_QUATERNION"], link.estimate.p)
                log.warning("px4: no GPS_GLOBAL_ORIGIN: ground truth aligned to the estimate at rest")
        return True

    def _first_gains(self, art, est, tasks) -> torch.Tensor:
        if not art.is_policy:
            return art.gains[0]
        y = torch.as_tensor(est.y())[None]
        r = tasks.ref[:1, 0]
        xh = OnlineController(art, 1).initial_estimate(y)
        return art.policy(art.features(0.0, y, xh, r, tasks.task_features[:1, 0]).double())[0]

    def _plan(self, tasks, est) -> list:
        """Every chunk of the flight, ``[(chunk, task index or None)]``, built before OFFBOARD is
        entered (the first flatness evaluation in a process takes seconds: never mid-flight)."""
        cfg, dt = self.cfg, tasks.dt
        lim = dict(v_max=cfg.v_max, a_max=cfg.a_max)
        here = leadin.rest_state(est.p, yaw_from_R(est.R))
        start0 = leadin.task_start_state(tasks.ref[0], tasks.task_features[0], dt)
        above = leadin.rest_state([est.p[0], est.p[1], start0[0, 2]], here[0, 3])
        plan = [(leadin.segment(here, above, dt, name="take-off", **lim), None),
                (leadin.hover(above[0, :3], above[0, 3], cfg.settle_s, dt), None)]
        state = above
        for i in range(tasks.batch):
            ref, feat = tasks.ref[i], tasks.task_features[i]
            plan.append((leadin.segment(state, leadin.task_start_state(ref, feat, dt), dt, name=f"lead-in {i}",
                                        **lim), None))
            task = leadin.Chunk(ref, feat, leadin.task_end_state(ref, feat, dt), f"task {i}")
            plan.append((task, i))
            brake = leadin.segment(task.end, leadin.brake_target(task.end, cfg.a_max), dt, name=f"brake {i}", **lim)
            plan.append((brake, None))
            state = brake.end
        plan.append((leadin.hover(state[0, :3], state[0, 3], cfg.settle_s, dt), None))
        log.info("px4: flight plan %s (%.1f s)", ", ".join(f"{c.name} {c.n * dt:.1f} s" for c, _ in plan),
                 sum(c.n for c, _ in plan) * dt)
        return plan

    def _fly_all(self, loop, aux, art, tasks, recs, plan):
        ctl = None
        for chunk, i in plan:
            if i is None:
                ctl = handover(OnlineController(aux, 1), ctl)
                loop.run(ctl, chunk)
            else:
                ctl = handover(OnlineController(art, 1, n_steps=tasks.n_steps), ctl)
                recs[i] = new_record()
                loop.run(ctl, chunk, recs[i])

    def _finish(self, session, aborted):
        """End the flight: land after success; after an abort, the commanded hold or land
        (a hold lasts ``hold_before_land_s``, then lands); wait for the disarm if the link is up."""
        cfg, link = self.cfg, self.link
        if aborted is None:
            session.land("flight done")
            return
        if isinstance(aborted, LeftOffboard) or aborted.action is None:
            session.restore_params()
            # PX4's own failsafe hold is ended with a landing; a pilot's manual mode is left alone
            if not (link.armed and link.mode_name == "AUTO.LOITER"):
                return
        else:
            session.leave(aborted.action, str(aborted))
        try:
            if link.mode_name == "AUTO.LOITER":
                link.clock.sleep(cfg.hold_before_land_s)
                link.set_mode("AUTO.LAND", timeout=cfg.command_timeout, retries=cfg.command_retries)
            if link.heartbeat_age() < cfg.heartbeat_timeout:
                link.wait_armed(False, cfg.land_timeout)
        except LinkError as e:
            log.error("px4: landing after the abort: %s", e)

    def _ready(self, link):
        """Refuse to start while the vehicle is still armed (e.g. landing after an abort)."""
        if link.armed:
            log.info("px4: vehicle armed in %s: waiting up to %.0f s for it to land and disarm", link.mode_name,
                     self.cfg.land_timeout)
            try:
                link.wait_armed(False, self.cfg.land_timeout)
            except LinkError:
                raise LinkError(f"vehicle still armed in {link.mode_name}: not starting a flight") from None

    def _log(self, tasks, recs, truth: bool, info: dict) -> FlightLog:
        B, N = tasks.batch, tasks.n_steps
        pos = np.full((B, N, 3), np.nan)
        att = np.full((B, N, 9), np.nan)
        pos_est = np.full((B, N, 3), np.nan)
        gains = np.full((B, N, 18), np.nan)
        flown = np.zeros(B, dtype=int)
        for i, r in enumerate(recs):
            if r is None or not r["pos_est"]:
                continue
            n = len(r["pos_est"])
            flown[i] = n
            pos_est[i, :n] = np.stack(r["pos_est"])
            gains[i, :n] = np.stack(r["gains"])
            if truth:
                pos[i, :n], att[i, :n] = np.stack(r["pos_true"]), np.stack(r["att_true"])
            else:
                pos[i, :n], att[i, :n] = pos_est[i, :n], np.stack(r["att_est"])
        t = lambda a: torch.as_tensor(a, dtype=torch.float64)  # noqa: E731
        pos_ref = tasks.ref[..., L.R_P]
        crashed = torch.as_tensor(flown < N)
        # FlightLog convention: N if none; an aborted task is dated to its first unflown tick
        crash_step = torch.as_tensor(np.where(flown < N, np.minimum(flown, N - 1), N), dtype=torch.long)
        X = torch.cat((t(pos), torch.zeros(B, N, 3, dtype=torch.float64), t(att), torch.zeros(B, N, 3,
                                                                                              dtype=torch.float64)), -1)
        for i in range(B):
            if flown[i] == 0:
                crash_step[i] = 0
                continue
            n = int(flown[i])
            x = X[i:i + 1, :n]
            # flags() wants N+1 states for N samples: the last state is checked against the last sample
            flags = self.crash.flags(torch.cat((x, x[:, -1:]), 1), tasks.ref[i:i + 1, :n])[0, :n]
            flags |= ~torch.isfinite(X[i, :n]).all(-1)
            if bool(flags.any()):
                crashed[i] = True
                crash_step[i] = int(flags.nonzero()[0])
        err = lambda p: (t(p) - pos_ref).pow(2).sum(-1).mean(-1).sqrt()  # noqa: E731
        info["rmse_truth"] = err(pos).tolist()
        info["rmse_est"] = err(pos_est).tolist()
        info["est_truth_gap_rmse"] = (t(pos_est) - t(pos)).pow(2).sum(-1).mean(-1).sqrt().tolist()
        fmt = lambda xs: "[" + ", ".join(f"{x:.3f}" for x in xs) + "]"  # noqa: E731
        log.info("px4: %d task(s), %d crashed; position RMSE vs truth %s m, vs PX4's estimate %s m; "
                 "%d of %d ticks late", B, int(crashed.sum()), fmt(info["rmse_truth"]), fmt(info["rmse_est"]),
                 info["overruns"], info["ticks"])
        return FlightLog(t=torch.arange(N, dtype=torch.float64) * tasks.dt, pos=t(pos), pos_ref=pos_ref, att=t(att),
                         crashed=crashed, crash_step=crash_step, pos_est=t(pos_est), gains=t(gains), info=info)


def _stats(xs) -> dict:
    """mean / p99 / max of wall-clock seconds, in ms."""
    if not xs:
        return {}
    a = np.asarray(xs) * 1e3
    return {"mean": float(a.mean()), "p99": float(np.percentile(a, 99)), "max": float(a.max())}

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

Each task gets a status (``FlightLog.status``): ``ok``; ``crash`` (the controller diverged,
in flight or in the logged state); ``aborted:<reason>`` when the flight was cut short by
something else (``link``, ``late_ticks``, ``operator``, ``params``, ``left_offboard``) —
the task in flight then, and ``aborted:not_flown`` for the later ones. Their unflown ticks
are NaN. An abort ends with hold / land.

Parameters: the originals of every parameter changed are written to a file
(``originals_file``, or ``px4_params_original.json`` in the run dir given by
``set_run_dir``; ``params.OriginalsStore``) before the first PARAM_SET, and restored on
every way out of ``fly`` (normal end, abort, PX4 failsafe, exception, Ctrl-C), each value
logged. If the link is lost, the bridge waits at most ``link_wait_s`` for the vehicle to
answer again, then restores the parameters and lands it; if nothing answers it gives up
(``FlightLog.halt`` says so: ``evaluate.py`` stops the grid and writes the report of the
flights flown), leaving the file for ``python -m px4_bridge.restore <file>``. ``close()``
tries once more. A Ctrl-C still propagates (:class:`FlightInterrupted`, a
``KeyboardInterrupt`` carrying the partial ``FlightLog``) after the vehicle is safe.

The tasks' wind ``tasks.dist`` is streamed to the vehicle each task tick where it can apply it
(the package's patched SIH: ``wind.py``; ``info["wind_applied"]``), else flown in calm air.
With ``state_source="mocap"`` EKF2 fuses SIH's truth plus mocap-like noise instead of GPS
(``mocap.py``): PX4's estimate then sat 2–9 mm from the truth at rest and 1.5 cm RMS in 2 m/s
flight on SIH with the package's SITL (EKF2's horizon 20 ms: ``mocap.BOOT_PARAMS``; 5.6 cm with
PX4's; measured, 0.15–0.9 m on GPS), so an RMSE against the truth measures the control. Not flown: the tasks' sensor noise ``tasks.noise``
(PX4's EKF has its own); reported in ``info``.
"""
from __future__ import annotations

import logging
import math
import os
from dataclasses import asdict, replace
from typing import Optional, Union

import numpy as np
import torch

from metatune_torch import layout as L
from metatune_torch.closed_loop import CrashCriteria
from metatune_torch.evaluation.backend import BackendError, FlightLog
from metatune_torch.online import OnlineController
from metatune_torch.tasks import TaskBatch
from metatune_torch.vehicles import get_vehicle

from . import leadin
from .clock import Clock
from .convert import yaw_from_R
from .link import DEFAULT_URL, LinkError, MavLink, VehicleStuck
from .offboard import (ONBOARD, Interrupted, LeftOffboard, OffboardConfig, OffboardLoop, OffboardSession, ParamsRefused,
                       abort_for, flight_statuses, handover, make_abort, new_record)
from . import environment
from .onboard_loop import OnboardLoop, OnboardSession
from .params import OriginalsRefused, OriginalsStore, ParamClient, ParamError

log = logging.getLogger(__name__)

ORIGINALS_NAME = "px4_params_original.json"


class FlightInterrupted(KeyboardInterrupt):
    """Ctrl-C during ``fly``, raised once the vehicle is safe; ``flight_log`` has what was flown."""

    def __init__(self, flight_log: FlightLog):
        super().__init__("interrupted by the operator (Ctrl-C)")
        self.flight_log = flight_log


class PX4Backend:
    """Backend ``px4``. ``url`` a pymavlink connection URL; ``connect_timeout`` s;
    ``time_scale`` vehicle s per wall s (PX4_SIM_SPEED_FACTOR, 1 for real time); ``crash``
    CrashCriteria (or a mapping) applied to the logged state; ``vehicle`` the airframe PX4
    flies (VehicleParams, preset name or mapping; None: the artefact's); ``originals_file``
    where the parameters' originals are kept (None: ``set_run_dir``'s folder, else a fresh
    file in the temporary folder); every other keyword is an :class:`OffboardConfig` field
    (mode, setpoint_rate_hz, estimate_rate_hz, link_wait_s, ...)."""

    name = "px4"

    def __init__(self, url: str = DEFAULT_URL, connect_timeout: float = 15.0, time_scale: float = 1.0,
                 crash: Union[CrashCriteria, dict, None] = None, vehicle=None, originals_file: Optional[str] = None,
                 **offboard):
        self.url, self.connect_timeout = str(url), float(connect_timeout)
        # the airframe PX4 flies: its rotors set the MC_* scale and the thrust normalisation
        # (None: the artefact's own model); the controller always uses the artefact's model
        self.vehicle = None if vehicle is None else get_vehicle(vehicle)
        self.clock = Clock(time_scale)
        self.cfg = OffboardConfig.from_kwargs(offboard)
        self.crash = crash if isinstance(crash, CrashCriteria) else CrashCriteria(**dict(crash or {}))
        self.link: Optional[MavLink] = None
        self.originals_file = originals_file
        self.originals: Optional[OriginalsStore] = None  # made at the first flight, shared by all of them
        self.link_lost: Optional[str] = None              # set once the vehicle stopped answering for good
        self._flights = 0                                 # fly() calls so far (seeds the mocap noise)

    def set_run_dir(self, path: str):
        """Keep the parameters' originals in ``path/px4_params_original.json`` (unless
        ``originals_file`` was given)."""
        if self.originals_file is None:
            self.originals_file = os.path.join(path, ORIGINALS_NAME)

    def _store(self) -> OriginalsStore:
        if self.originals is None:
            self.originals = OriginalsStore(self.originals_file)
        return self.originals

    def _client(self, link) -> ParamClient:
        cfg = self.cfg
        return ParamClient(link, rate_hz=cfg.param_rate_hz, timeout=cfg.param_timeout, retries=cfg.param_retries,
                           originals=self._store())

    def _alive(self, link) -> bool:
        return link is not None and link.conn is not None and link.heartbeat_age() <= self.cfg.heartbeat_timeout \
            and link.estimate_age() <= 2 * self.cfg.telemetry_timeout

    def _wait_link(self, link, seconds: float) -> bool:
        """Wait up to ``seconds`` for a lost link to answer again (a fresh HEARTBEAT and estimate)."""
        hb = min(self.cfg.heartbeat_timeout, 1.5)
        try:
            link.wait_for(lambda: link.heartbeat_age() < hb and link.estimate_age() < 2 * self.cfg.telemetry_timeout,
                          seconds, "the vehicle to answer again")
            return True
        except LinkError:
            return False

    def restore_params(self, wait: bool = True) -> bool:
        """Write back every original still pending (waiting up to ``link_wait_s`` for a lost
        link, unless ``wait`` is False or the vehicle was given up on); returns whether
        nothing is left. What is left is logged with the file that keeps it."""
        store = self.originals
        if store is None or not len(store):
            return True
        link = self.link
        if link is not None and not self._alive(link) and wait and self.link_lost is None:
            log.warning("px4: link down; waiting up to %g s to restore %s", self.cfg.link_wait_s,
                        ", ".join(sorted(store.values)))
            self._wait_link(link, self.cfg.link_wait_s)
        if link is not None and self._alive(link):
            self._client(link).restore()
        if len(store):
            log.error("px4: parameters left changed on the vehicle: %s; originals in %s: restore them with "
                      "python -m px4_bridge.restore %s", store.snapshot(), store.path, store.path)
            return False
        return True

    def params_left_changed(self) -> dict:
        """The parameters not (yet) confirmed back at their originals (name -> original)."""
        return {} if self.originals is None else self.originals.snapshot()

    def close(self):
        """Restore any parameters still pending (see :meth:`restore_params`), wait out the
        autosave the restore started (so the next tool cannot write into it), close the link."""
        if self.link is not None:
            self.restore_params(wait=True)
            if self._alive(self.link):
                self._client(self.link).settle()
            self.link.close()
            self.link = None

    def _connect(self) -> MavLink:
        if self.link_lost is not None:
            raise BackendError(f"px4: {self.link_lost}; not flying on")
        if self.link is None or self.link.heartbeat_age() > self.cfg.heartbeat_timeout:
            if self.link is not None:
                self.link.close()
                self.link = None
            try:
                self.link = MavLink(self.url, clock=self.clock).connect(self.connect_timeout)
            except LinkError as e:
                raise BackendError(f"px4: {e} (is PX4 running and sending to this URL? backend.url / px4.url)") \
                    from None
        return self.link

    @torch.no_grad()
    def fly(self, artefact, tasks: TaskBatch) -> FlightLog:
        if not math.isclose(tasks.dt, artefact.dt, rel_tol=0, abs_tol=1e-12):
            raise ValueError(f"tasks.dt ({tasks.dt} s) must equal the artefact's control period artefact.dt "
                             f"({artefact.dt} s)")
        tasks = tasks.to(dtype=torch.float64, device="cpu")
        B, dt = tasks.batch, tasks.dt
        link = self._connect()
        try:
            self._ready(link)
        except LinkError as e:
            raise BackendError(f"px4: {e}") from None
        cfg = self.cfg
        try:
            params = self._client(link)
        except OriginalsRefused as e:   # a stale or foreign originals file in the run dir: nothing written
            raise BackendError(f"px4: {e}") from None
        airframe = self.vehicle or artefact.vehicle
        onboard = cfg.mode == ONBOARD
        loop = (OnboardLoop if onboard else OffboardLoop)(link, artefact, cfg, params, airframe)
        aux = artefact if (artefact.is_policy or artefact.gains.shape[0] == 1) else replace(artefact,
                                                                                            gains=artefact.gains[:1])
        # the flown step (OnlineController's generated C++, step_codegen) is generated and built
        # here, once per process and loop configuration (aux and artefact share it: they differ
        # only in gains): it takes seconds, never mid-flight
        OnlineController(aux, 1)
        session = OnboardSession(link, cfg, airframe, params, loop) if onboard else \
            OffboardSession(link, cfg, airframe, params)
        recs = [None] * B
        self._done = [False] * B
        aborted, reason, values, clamped, rates, truth = None, None, {}, [], {}, False
        interrupted, env = False, environment.FlightEnvironment(cfg.state_source)
        try:
            rates = loop.configure_telemetry()
            est = link.wait_estimate(2.0)
            truth = self._wait_truth(link, est) if "HIL_STATE_QUATERNION" in rates else False
            env = environment.prepare(link, params, cfg, tasks, truth, seed=self._flights)
            loop.wind = env.wind
            try:
                values, clamped = loop.apply_gains(self._first_gains(aux, est, tasks), env.owned)
            except ParamError as e:
                raise make_abort(ParamsRefused, f"PX4 did not take the gains: {e}") from None
            est = environment.wait_ready(env, link)
            plan = self._plan(tasks, est)
            if onboard:
                loop.set_plan(plan, aux, artefact, tasks.n_steps)
            session.enter()
            loop.start_gain_streaming()
            self._fly_all(loop, aux, artefact, tasks, recs, plan)
        except BaseException as e:
            aborted = abort_for(e, cfg, session.active)
            if aborted is None:  # a bug: never leave the vehicle in OFFBOARD, give the parameters back
                loop.stop_gain_streaming()
                if session.active:
                    session.leave(cfg.on_interrupt, f"{type(e).__name__}: {e}")
                self.restore_params(wait=False)
                env.stop()
                raise
            interrupted = isinstance(e, KeyboardInterrupt)
        finally:
            loop.stop_gain_streaming()
            if onboard:
                loop.close()
            self._flights += 1
        if aborted is not None:
            reason = str(aborted)
            log.error("px4: flight aborted (%s): %s", aborted.status, aborted)
        status = flight_statuses(self._done, aborted)
        halt = self._finish(session, aborted)
        self.restore_params(wait=halt is None)
        env.stop()
        info = {"backend": self.name, "url": self.url, "mode": cfg.mode, "type_mask": loop.type_mask,
                "setpoint_rate_hz": 0.0 if onboard else 1.0 / (loop.send_every * dt), "telemetry_requested": rates,
                **(loop.info() if onboard else {}),
                "truth_source": "hil_state_quaternion" if truth else "estimate",
                "truth_frame": link.truth_frame.how, "mc_params": values, "mc_clamped": clamped,
                "ticks": loop.ticks, "overruns": loop.overruns, "stale_estimates": loop.stale, "coasted_ticks": loop.coasted,
                "resyncs": loop.resynced,
                "tick_compute_ms": _stats(loop.compute_s), "tick_late_ms": _stats(loop.late_s),
                "aborted": reason, "halt": halt, "params_left_changed": self._store().snapshot(),
                "originals_file": self._store().path, "foreign_sources": {str(k): v for k, v in link.foreign.items()},
                **env.info(cfg), "sensor_noise_applied": False,
                "config": asdict(cfg), "vehicle": airframe.to_dict()}
        out = self._log(tasks, recs, truth, info, status, halt)
        if interrupted:
            raise FlightInterrupted(out)
        return out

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
                loop.run(ctl, chunk, recs[i], wind=tasks.dist[i].numpy())
                self._done[i] = True

    def _finish(self, session, aborted) -> Optional[str]:
        """End the flight: land after success; after an abort, the commanded hold or land
        (a hold lasts ``hold_before_land_s``, then lands); wait for the disarm while the link
        answers. A lost link is waited for at most ``link_wait_s``; returns None, or the reason
        to give up on the vehicle (the link did not come back)."""
        cfg, link = self.cfg, self.link
        if aborted is None:
            session.land("flight done")
        elif isinstance(aborted, Interrupted):  # the operator wants out: command the landing, do not wait for it
            if aborted.action is not None:
                session.leave(aborted.action, str(aborted))
            else:
                session.restore_params()
        elif isinstance(aborted, LeftOffboard) or aborted.action is None:
            session.restore_params()
            # PX4's own failsafe hold is ended with a landing; a pilot's manual mode is left alone
            if link.armed and link.mode_name == "AUTO.LOITER":
                self._hold_then_land(session)
        else:
            session.leave(aborted.action, str(aborted))
            self._hold_then_land(session)
        if self._alive(link):
            return None
        log.error("px4: the vehicle does not answer (no HEARTBEAT for %.1f s, no estimate for %.1f s): waiting up "
                  "to %g s for it, to restore its parameters and land it", link.heartbeat_age(),
                  link.estimate_age(), cfg.link_wait_s)
        if not self._wait_link(link, cfg.link_wait_s):
            self.link_lost = (f"the link to the vehicle on {self.url} was lost and did not come back within "
                              f"{cfg.link_wait_s:g} s")
            log.error("px4: %s; giving up on it", self.link_lost)
            return self.link_lost
        log.warning("px4: the vehicle answers again (mode %s, %s)", link.mode_name,
                    "armed" if link.armed else "disarmed")
        self.restore_params(wait=False)
        if link.armed:
            try:
                if link.mode_name not in ("AUTO.LAND",):
                    link.set_mode("AUTO.LAND", timeout=cfg.command_timeout, retries=cfg.command_retries)
                session.wait_disarmed(cfg.land_timeout)
            except LinkError as e:
                log.error("px4: landing after the link came back: %s", e)
        return None

    def _hold_then_land(self, session):
        cfg, link = self.cfg, self.link
        try:
            if link.mode_name == "AUTO.LOITER" and self._alive(link):
                link.clock.sleep(cfg.hold_before_land_s)
                link.set_mode("AUTO.LAND", timeout=cfg.command_timeout, retries=cfg.command_retries)
            if self._alive(link):
                session.wait_disarmed(cfg.land_timeout)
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
                raise VehicleStuck(f"vehicle still armed in {link.mode_name}: not starting a flight") from None

    def _log(self, tasks, recs, truth: bool, info: dict, status: list, halt: Optional[str]) -> FlightLog:
        B, N = tasks.batch, tasks.n_steps
        pos = np.full((B, N, 3), np.nan)
        att = np.full((B, N, 9), np.nan)
        pos_est = np.full((B, N, 3), np.nan)
        gains = np.full((B, N, 18), np.nan)
        # what the companion computed per tick, for diagnosis: its wrench command and ESO state
        trace = {"u": np.full((B, N, 4), np.nan), "xh": np.full((B, N, L.XH_DIM), np.nan),
                 "att_est": np.full((B, N, 9), np.nan),
                 # the estimate's vehicle time, its arrival and the tick's start, bridge clock (s)
                 "t_sample": np.full((B, N, 3), np.nan),
                 # the rate setpoint sent that tick (rates mode; NaN on ticks that sent none): Ω_sp rad/s
                 # body FRD, thrust 0..1, to match against PX4's vehicle_rates_setpoint in its ulog
                 "sp": np.full((B, N, 4), np.nan),
                 "t_tick": np.full((B, N), np.nan)}   # the tick's instant, vehicle clock (s)
        flown = np.zeros(B, dtype=int)
        for i, r in enumerate(recs):
            if r is None or not r["pos_est"]:
                continue
            n = len(r["pos_est"])
            flown[i] = n
            pos_est[i, :n] = np.stack(r["pos_est"])
            gains[i, :n] = np.stack(r["gains"])
            for k, a in trace.items():
                if len(r.get(k, ())) == n:   # the stock loop records no companion state
                    a[i, :n] = np.stack(r[k])
            if truth:
                pos[i, :n], att[i, :n] = np.stack(r["pos_true"]), np.stack(r["att_true"])
            else:
                pos[i, :n], att[i, :n] = pos_est[i, :n], np.stack(r["att_est"])
        t = lambda a: torch.as_tensor(a, dtype=torch.float64)  # noqa: E731
        pos_ref = tasks.ref[..., L.R_P]
        status = list(status)
        # crash_step: the first flagged tick; for a task that ended early, its first unflown tick; N if none
        crash_step = torch.full((B,), N, dtype=torch.long)
        X = torch.cat((t(pos), torch.zeros(B, N, 3, dtype=torch.float64), t(att), torch.zeros(B, N, 3,
                                                                                              dtype=torch.float64)), -1)
        for i in range(B):
            n = int(flown[i])
            if n < N:
                crash_step[i] = min(n, N - 1)
            if n == 0:
                continue
            x = X[i:i + 1, :n]
            # flags() wants N+1 states for N samples: the last state is checked against the last sample
            flags = self.crash.flags(torch.cat((x, x[:, -1:]), 1), tasks.ref[i:i + 1, :n])[0, :n]
            finite = torch.isfinite(X[i, :n]).all(-1)
            if status[i].startswith("aborted:"):
                # cut short by something else: samples without ground truth (the link going) are
                # no sign of a crash; only the criteria on the samples that were logged count
                flags &= finite
            else:
                flags |= ~finite
            if bool(flags.any()):
                status[i] = "crash"
                crash_step[i] = int(flags.nonzero()[0])
        crashed = torch.tensor([st == "crash" for st in status])
        err = lambda p: (t(p) - pos_ref).pow(2).sum(-1).mean(-1).sqrt()  # noqa: E731
        info["rmse_truth"] = err(pos).tolist()
        info["rmse_est"] = err(pos_est).tolist()
        info["est_truth_gap_rmse"] = (t(pos_est) - t(pos)).pow(2).sum(-1).mean(-1).sqrt().tolist()
        fmt = lambda xs: "[" + ", ".join(f"{x:.3f}" for x in xs) + "]"  # noqa: E731
        info["status"] = status
        info["trace"] = trace
        log.info("px4: %d task(s): %s; position RMSE vs truth %s m, vs PX4's estimate %s m; %d of %d ticks late, "
                 "%d coasted (no fresh estimate)", B, ", ".join(f"task {i} {st}" for i, st in enumerate(status)),
                 fmt(info["rmse_truth"]), fmt(info["rmse_est"]), info["overruns"], info["ticks"], info["coasted_ticks"])
        return FlightLog(t=torch.arange(N, dtype=torch.float64) * tasks.dt, pos=t(pos), pos_ref=pos_ref, att=t(att),
                         crashed=crashed, crash_step=crash_step, pos_est=t(pos_est), gains=t(gains), info=info,
                         status=status, halt=halt)


def _stats(xs) -> dict:
    """mean / p99 / max of wall-clock seconds, in ms."""
    if not xs:
        return {}
    a = np.asarray(xs) * 1e3
    return {"mean": float(a.mean()), "p99": float(np.percentile(a, 99)), "max": float(a.max())}

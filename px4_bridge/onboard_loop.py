"""Onboard mode (``backend.mode=onboard``): the loop flies inside PX4, the companion feeds it.

PX4 runs the ``metatune_onboard`` module (``onboard_px4/``, built with ``python -m
px4_bridge.sitl build --onboard <artefact>``): the artefact's ESO + geometric controller as C++
generated from the torch modules, on PX4's own estimate, at the artefact's control period,
publishing thrust and torque setpoints to PX4's control allocator while PX4's rate and attitude
controllers stand aside. The companion (this file) does per control tick, on the vehicle's clock
(``pacing.TickPacer``)::

    mt_ref    every tick: the next pair of samples of the flight plan's reference (so each sample
              goes out twice), sent
              ``onboard_lead_s`` ahead and stamped with the PX4 time each applies at
    mt_gains  fixed gains: when they change (stamped with their start) and every 20 ticks again;
              a policy: its gains every ``period_steps`` ticks (20 Hz), from the module's own
              estimate x̂ and measurement y (``mt_state``, streamed back), time-stamped, with a
              timeout after which the module falls back
    records   estimate, truth, and the module's x̂ and command, as the companion mode records

The whole flight plan (take-off, lead-ins, tasks, brakes, hover) is one reference stream on one
time base, so a chunk boundary is no gap in the module's reference. Safety is the companion
mode's (``offboard.OffboardSession``): parameters kept and restored, bounded waits on link
loss, LAND / LOITER on every exit, one autopilot. Entry: a hold reference at the vehicle's
position and the first gains are streamed until the module reports ``READY`` (it then keeps
PX4's offboard signal alive itself), then OFFBOARD, then arming; the module reports
``ENGAGED``. Exit: ``mt_stop`` first (the module stops publishing at once), then the companion
mode's way out (a level hover setpoint streamed while LAND / LOITER is commanded). The module falls back by itself on a
stale stream (``FALLBACK``: the reference ran out or a policy's gains went stale) or a
non-finite step (``DIVERGED``); the bridge reports those as ``aborted:onboard_fallback`` and
``crash``. Protocol: ``onboard_protocol.py``.
"""
from __future__ import annotations

import logging
import math
import threading
from typing import Optional

import numpy as np
import torch

from metatune_torch import layout as L
from metatune_torch.online import OnlineController
from metatune_torch.reference import initial_estimate

from . import leadin, setpoints
from . import onboard_protocol as proto
from .convert import yaw_from_R
from .onboard_build import REF_TIMEOUT_S, digest_of
from .link import LinkError, SetpointStreamer
from .offboard import Aborted, CannotKeepUp, Diverged, OffboardLoop, OffboardSession, check_link, make_abort

log = logging.getLogger(__name__)

_NO_SETPOINT = np.full(4, np.nan)   # nothing goes to PX4 as a setpoint in this mode
_NO_SETPOINT.flags.writeable = False
_NAN_U, _NAN_XH = np.full(L.U_DIM, np.nan), np.full(L.XH_DIM, np.nan)   # no module report to log
RESEND_TICKS = 20                   # fixed gains are sent again this often (a lost one is repaired)
STOP_REPEATS = 3


class OnboardFellBack(Aborted):
    """The module handed over to PX4 by itself (stale reference or gains)."""

    status = "aborted:onboard_fallback"


class ModuleRefused(Aborted):
    """The module refused the stream: another digest (PX4 was built for another loop)."""

    status = "aborted:onboard_refused"


class ModuleNotReady(Aborted):
    """The module did not get to READY / ENGAGED in time (no estimate, no module, a stalled link)."""

    status = "aborted:onboard_not_ready"


class ModuleWatch:
    """The latest ``mt_state`` the module streamed (a link listener); thread-safe reads."""

    def __init__(self, link):
        self.link = link
        self._lock = threading.Lock()
        self.state: Optional[proto.ModuleState] = None
        self.t_rx: Optional[float] = None
        self.received = 0
        link.add_listener(self._on)

    def _on(self, msg):
        if msg.get_type() != "DEBUG_FLOAT_ARRAY":
            return
        st = proto.decode_state(msg)
        if st is None:
            return
        with self._lock:
            self.state, self.t_rx = st, self.link.clock.now()
            self.received += 1

    def latest(self) -> Optional[proto.ModuleState]:
        with self._lock:
            return self.state

    def close(self):
        self.link.remove_listener(self._on)

    def wait(self, states, timeout: float, what: str) -> proto.ModuleState:
        """Wait up to ``timeout`` vehicle s for the module to report one of ``states``."""
        try:
            self.link.wait_for(lambda: self.state is not None and self.state.state in states, timeout, what)
        except LinkError:
            st = self.latest()
            cls = ModuleRefused if st is not None and st.state == "REFUSED" else ModuleNotReady
            raise make_abort(cls, f"the onboard module did not report {'/'.join(states)} in {timeout:g} s "
                                            f"(last: {st.state if st else 'no mt_state at all'}"
                                            f"{'; digest ' + str(st.digest) if st else ''})", None) from None
        return self.latest()


class Stream:
    """Stamps and sends ``mt_ref`` / ``mt_gains`` for one flight (sequence numbers, time base)."""

    def __init__(self, link, dt: float, digest: int, lead_s: float):
        self.link, self.dt, self.digest = link, float(dt), int(digest)
        self.dt_us = int(round(self.dt * 1e6))
        self.lead = max(2, int(round(lead_s / self.dt)))
        # the module's ring must hold the lead, the pair in flight and the samples it may hold
        # on (its reference timeout) without overwriting the sample for now
        room = proto.RING - 2 - int(math.ceil(REF_TIMEOUT_S / self.dt))
        if self.lead > room:
            raise ValueError(f"offboard.onboard_lead_s must be at most {room * self.dt:g} s at dt = {self.dt} s "
                             f"(the module holds {proto.RING} samples), got {lead_s}")
        self._seq_ref = self._seq_gains = 0

    def grid(self, t_vehicle: float) -> int:
        """PX4 µs of the control-period grid point nearest ``t_vehicle`` s."""
        return int(round(t_vehicle * 1e6 / self.dt_us)) * self.dt_us

    def ref(self, t_us: int, samples):
        self.link.send_message(proto.ref_message(self.link.mav, t_us, samples, self.digest, self._seq_ref))
        self._seq_ref += 1

    def gains(self, t_us: int, g, stream: bool, timeout_ms: float):
        self.link.send_message(proto.gains_message(self.link.mav, t_us, g, self.digest, self._seq_gains, stream,
                                                   timeout_ms))
        self._seq_gains += 1

    def stop(self):
        for i in range(STOP_REPEATS):
            try:
                self.link.send_message(proto.stop_message(self.link.mav, i))
            except (OSError, LinkError) as e:
                log.warning("mt_stop not sent: %s", e)


def vehicle_now(link) -> float:
    """PX4's clock now (s), from the newest estimate's time and its age on arrival."""
    est = link.estimate
    return est.t_vehicle + (link.clock.now() - est.t_rx)


class OnboardSession(OffboardSession):
    """:class:`OffboardSession` for the module: a hold reference and the gains instead of
    setpoints before OFFBOARD, ``mt_stop`` before leaving."""

    def __init__(self, link, cfg, vehicle, params, loop: "OnboardLoop"):
        super().__init__(link, cfg, vehicle, params)
        self.loop = loop
        self.type_mask = setpoints.MODES["attitude"]   # leave()'s level hover, as PX4 takes over

    def enter(self):
        loop, est = self.loop, self.link.wait_estimate(2.0)
        self._yaw = yaw_from_R(est.R)
        hold = leadin.hover(est.p, self._yaw, 0.1, loop.dt).ref[0].numpy()
        g0 = loop.first_gains

        def send_hold():
            t = loop.stream.grid(vehicle_now(self.link))
            for j in range(0, loop.stream.lead + 2, 2):
                loop.stream.ref(t + j * loop.stream.dt_us, np.stack([hold, hold]))
            loop.send_gains(g0, t)

        loop.stream.stop()  # a fresh start: an earlier flight's fall-back or estimate is not this one's
        streamer = SetpointStreamer(self.link, send_hold, 20.0).start()
        try:
            loop.watch.wait(("READY",), self.cfg.onboard_ready_timeout, "onboard module READY")
            self._offboard_and_arm()  # the module's offboard_control_mode is the signal PX4 wants
            loop.watch.wait(("ENGAGED",), 1.0, "onboard module ENGAGED")
            log.info("OFFBOARD, armed, the onboard module flying (digest %d)", loop.stream.digest)
        except BaseException:
            streamer.stop()
            loop.stream.stop()
            self._cleanup_after_failed_entry()
            raise
        streamer.stop()

    def leave(self, action: str, reason: str, normal: bool = False) -> bool:
        self.loop.stream.stop()  # the module lets go first; the level setpoints below take over
        return super().leave(action, reason, normal)


class OnboardLoop(OffboardLoop):
    """Streams a flight plan's reference and gains to the module (module docstring)."""

    def __init__(self, link, artefact, cfg, params, airframe=None):
        super().__init__(link, artefact, cfg, params, airframe)
        self.digest = digest_of(artefact)   # what PX4's module must have been built with
        if (getattr(artefact, "loop", None) or {}).get("px4_rate_loop"):
            log.warning("px4: this artefact was trained with PX4's rate loop in its model (inner_loop=px4, for "
                        "backend.mode=rates); onboard its torque goes straight to the allocator, a loop it was not "
                        "trained on (experiment=px4_onboard_fixed / px4_onboard train for this one)")
        # late ticks are not the companion mode's abort here: the loop runs in PX4 on its clock
        # and this side only has to stay ahead, so a tick late by less than half the lead costs
        # nothing (_tick aborts beyond that: the stream, and the log's tick-to-sample pairing,
        # would no longer hold)
        self.pacer.on_late = lambda n_late, n_window: None
        self.max_late_s = 0.5 * cfg.onboard_lead_s
        self.stream = Stream(link, self.dt, self.digest, cfg.onboard_lead_s)
        self.watch = ModuleWatch(link)
        self.timeout_ms = cfg.onboard_gains_timeout_s * 1e3
        self.first_gains = None
        self._plan_ref = None
        self._plan_gains = None   # fixed gains per plan tick (None for a policy)
        self._K = 0               # ticks of the plan flown
        self._t0_us = None
        self._seen = []           # per new mt_state: (t_us, gains seq, gains latency ms, ref ahead ms)
        self.gains_sent = 0

    def configure_telemetry(self) -> dict:
        got = super().configure_telemetry()
        kw = dict(timeout=self.cfg.command_timeout, retries=self.cfg.command_retries)
        self.link.set_message_interval("DEBUG_FLOAT_ARRAY", self.cfg.onboard_state_rate_hz, **kw)
        got["DEBUG_FLOAT_ARRAY"] = self.cfg.onboard_state_rate_hz
        return got

    def apply_gains(self, gains: torch.Tensor, owned: Optional[dict] = None) -> tuple:
        """No MC_* to set: PX4's rate and attitude loops stand aside while the module flies (and
        fly with the vehicle's own values after a fall-back). Only ``owned`` (e.g. the mocap
        source's EKF2 parameters) is set, confirmed and restored as in the companion mode."""
        self.first_gains = gains.detach().double().reshape(-1).numpy().copy()
        if owned:
            self.params.set_many(dict(owned))
        return dict(owned or {}), []

    def set_plan(self, plan, aux, art, n_steps: int):
        """The flight plan ``[(chunk, task index or None)]`` as one stream; fixed gains per tick."""
        self._plan_ref = torch.cat([c.ref for c, _ in plan]).numpy()
        self._plan_task = torch.cat([c.task_k for c, _ in plan]).numpy()
        if art.is_policy:
            return
        per = []
        for c, i in plan:  # as OnlineController picks them: the lead-ins fly aux's, a task its schedule
            src = OnlineController(aux if i is None else art, 1, n_steps=None if i is None else n_steps)
            per.extend(src.schedule[0 if src.jidx is None else src.jidx[min(k, len(src.jidx) - 1)]].numpy()
                       for k in range(c.n))
        self._plan_gains = np.stack(per)

    def send_gains(self, g, t_us: int):
        self.stream.gains(t_us, g, stream=self.art.is_policy, timeout_ms=self.timeout_ms)
        self.gains_sent += 1

    def _sample(self, K: int) -> np.ndarray:
        ref = self._plan_ref
        return ref[min(K, len(ref) - 1)]

    def _stream_ahead(self, K: int):
        """Reference samples up to K + lead: every tick the pair (K + lead − 1, K + lead), so each
        sample goes out in two messages and one lost message costs nothing (at the first tick:
        all of them from K)."""
        s = self.stream
        first = K if self._K == 0 else K + s.lead - 1
        for j in range(first, K + s.lead, 2):
            s.ref(self._t0_us + j * s.dt_us, np.stack([self._sample(j), self._sample(j + 1)]))
        if self._plan_gains is not None:
            j = K + s.lead
            g = self._plan_gains[min(j, len(self._plan_gains) - 1)]
            changed = not np.array_equal(g, self._plan_gains[min(j - 1, len(self._plan_gains) - 1)])
            if changed:
                self.send_gains(g, self._t0_us + j * s.dt_us)
            elif K % RESEND_TICKS == 0:
                self.send_gains(self._plan_gains[min(K, len(self._plan_gains) - 1)], self._t0_us + K * s.dt_us)

    def _tick(self, ctl, chunk, k, now, t_tick, record):
        link, cfg = self.link, self.cfg
        st = self.watch.latest()
        if st is not None and st.state in ("FALLBACK", "DIVERGED", "REFUSED"):
            if st.state == "DIVERGED":
                raise make_abort(Diverged, "the onboard module's estimate or command went non-finite",
                                 cfg.on_divergence)
            raise make_abort(OnboardFellBack if st.state == "FALLBACK" else ModuleRefused,
                             f"the onboard module reports {st.state} after {st.ticks} ticks "
                             f"(reference {st.ref_ahead_ms:.0f} ms ahead, gains {st.gains_age_ms:.0f} ms old)", None)
        if st is not None and (not self._seen or self._seen[-1][0] != st.t_us) and st.state == "ENGAGED":
            self._seen.append((st.t_us, st.gains_seq, st.gains_latency_ms, st.ref_ahead_ms))
        late = self.pacer.late_s[-1] * link.clock.time_scale if self.pacer.late_s else 0.0
        if late > self.max_late_s:
            raise make_abort(CannotKeepUp, f"the companion fell {late * 1e3:.0f} ms behind PX4's clock (more than "
                                           f"half the {self.cfg.onboard_lead_s * 1e3:.0f} ms it streams ahead)",
                             cfg.on_divergence)
        est = check_link(link, cfg, now)
        self.stale += est.t_rx == self._last_est_t
        self._last_est_t = est.t_rx
        if self._t0_us is None:
            self._t0_us = self.stream.grid(t_tick)
        K = self._K
        self._stream_ahead(K)
        r, f = chunk.ref[k:k + 1], chunk.task_k[k:k + 1]
        age = self.pacer.age(est, t_tick)
        s = est.extrapolated(t_tick, cfg.extrapolate_max, age=age)
        engaged = st is not None and st.state == "ENGAGED"  # else its x̂ is not this flight's
        if self.art.is_policy:
            gains = ctl.gains_only(*self._features_input(st if engaged else None, s, r, f))
            if k % self.art.period_steps == 0:
                self.send_gains(gains[0].numpy(), self._t0_us + K * self.stream.dt_us)
        else:
            gains = torch.as_tensor(self._plan_gains[min(K, len(self._plan_gains) - 1)])[None]
        self._check_divergence(s, r)
        self.ticks += 1
        self._K += 1
        if record is not None:  # the module's command and estimate as it last reported them
            self._record(record, est, s, now, t_tick, gains[0].numpy(), st.u if engaged else _NAN_U,
                         st.xh if engaged else _NAN_XH, _NO_SETPOINT)

    def _features_input(self, st, s, r, f) -> tuple:
        """``(y, x̂, r, task_k)`` for the policy's features: the module's own measurement and
        estimate with the reference sample *they* were computed at (the plan's sample at the
        report's PX4 time), not this tick's. A report is 5-15 ms old when it is read; paired with
        this tick's sample instead, its position reads as an error of v × that age (3-4.5 cm at
        3 m/s) which the policy would answer. Before the module reports (``st`` None): this
        tick's estimate ``s`` and sample."""
        if st is None:
            y = torch.as_tensor(s.y())[None]
            veh = self.art.vehicle
            return y, initial_estimate(y[:, L.Y_P], r[:, L.R_V], y[:, L.Y_R], y[:, L.Y_W], r[:, L.R_A], veh.mass,
                                       veh.gravity), r, f
        j = int(round((st.t_us - self._t0_us) / self.stream.dt_us))
        j = min(max(j, 0), len(self._plan_ref) - 1)
        return (torch.as_tensor(st.y)[None], torch.as_tensor(st.xh)[None], torch.as_tensor(self._plan_ref[j])[None],
                torch.as_tensor(self._plan_task[j])[None])

    def stream_stats(self) -> dict:
        """The streams as the module saw them while it flew (from its ``mt_state`` reports): the
        rate of new gains (distinct sequence numbers per second of PX4 time), their latency
        (stamp -> receipt, ms, p50/p95), and how far ahead the reference was (ms, p5/p50)."""
        if len(self._seen) < 2:
            return {}
        a = np.array(self._seen, dtype=np.float64)
        span = (a[-1, 0] - a[0, 0]) * 1e-6
        seqs = a[:, 1]
        new = int(np.count_nonzero(np.diff(seqs) != 0))
        lat = a[:, 2][np.isfinite(a[:, 2])]
        ahead = a[:, 3][np.isfinite(a[:, 3])]
        q = lambda x, p: float(np.percentile(x, p)) if len(x) else float("nan")  # noqa: E731
        return {"gains_rate_hz": new / span if span > 0 else float("nan"), "gains_sent": self.gains_sent,
                "gains_latency_ms_p50": q(lat, 50), "gains_latency_ms_p95": q(lat, 95),
                "ref_ahead_ms_p5": q(ahead, 5), "ref_ahead_ms_p50": q(ahead, 50), "states_seen": len(a)}

    def info(self) -> dict:
        """What the flight log records of the onboard mode."""
        st = self.watch.latest()
        stats = self.stream_stats()
        if stats:
            log.info("px4: onboard streams as the module saw them: gains %.1f Hz (%d sent), latency %.1f / %.1f ms "
                     "(p50/p95), reference %.0f / %.0f ms ahead (p5/p50)", stats["gains_rate_hz"], self.gains_sent,
                     stats["gains_latency_ms_p50"], stats["gains_latency_ms_p95"], stats["ref_ahead_ms_p5"],
                     stats["ref_ahead_ms_p50"])
        return {"onboard_digest": self.digest, "onboard_states_received": self.watch.received,
                "onboard_last_state": None if st is None else st.state,
                "onboard_module_ticks": None if st is None else st.ticks,
                "onboard_fallbacks": None if st is None else st.fallbacks,
                "onboard_lead_ticks": self.stream.lead, "onboard_streams": stats}

    def close(self):
        self.watch.close()

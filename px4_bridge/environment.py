"""The air and the state source of one PX4 flight, the same for every method flown on it.

A comparison between the companion's loop and PX4's own position controller counts only
when both fly in the same wind and are measured against the same state source, so both
OFFBOARD flights (``backend.PX4Backend.fly``, ``stock.StockPX4.fly``) set up their
environment here:

* the tasks' wind, streamed each task tick where the vehicle applies it (``wind.py``);
* with ``state_source="mocap"``, EKF2 on SIH's truth plus mocap-like noise instead of GPS
  (``mocap.py``): its EKF2 parameters are owned like every parameter the bridge sets
  (originals on disk first, restored at the end, read back), and the flight starts only once
  PX4's estimate agrees with the truth.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from .link import LinkError
from .mocap import MocapSource, ekf2_params
from .offboard import ParamsRefused, make_abort
from .wind import WindStream, make_wind_stream

log = logging.getLogger(__name__)


@dataclass
class FlightEnvironment:
    """What :func:`prepare` set up; ``owned`` the parameters it needs set (name -> value)."""

    state_source: str = "gps"
    wind: Optional[WindStream] = None
    mocap: Optional[MocapSource] = None
    owned: dict = field(default_factory=dict)
    wind_requested: bool = False

    def info(self, cfg) -> dict:
        w, m = self.wind, self.mocap
        return {"wind_applied": w is not None and w.sent > 0, "wind_requested": self.wind_requested,
                "wind_samples_sent": 0 if w is None else w.sent,
                "wind_peak_force_n": 0.0 if w is None else w.peak_force,
                "state_source": self.state_source,
                "mocap": None if m is None else {"sent": m.sent, "age_ms": m.age_stats(),
                                                 "noise_pos_m": cfg.mocap_noise_pos,
                                                 "noise_att_rad": cfg.mocap_noise_att,
                                                 "ekf2_ev_delay_ms": cfg.mocap_delay_ms,
                                                 "ekf2_tau_pos": cfg.ekf2_tau_pos,
                                                 "ekf2_tau_vel": cfg.ekf2_tau_vel}}

    def stop(self):
        """After landing and the parameters' restore (EKF2 flew on the mocap until GPS came back)."""
        if self.mocap is not None:
            self.mocap.stop()


def prepare(link, params, cfg, tasks, truth: bool, seed: int = 0) -> FlightEnvironment:
    """Start the mocap source (if asked) and make the wind stream (``seed``: the flight's index on
    this backend, seeding the mocap noise and its frame-reset counter); the caller sets
    ``env.owned`` with its other parameters, then calls :func:`wait_ready`."""
    wind_req = bool(tasks.dist.abs().max() > 0)
    env = FlightEnvironment(cfg.state_source, make_wind_stream(link, params, tasks.dt, wind_req, cfg.wind),
                            wind_requested=wind_req)
    if cfg.state_source == "mocap":
        if not truth:
            from metatune_torch.evaluation.backend import BackendError
            raise BackendError("px4: backend.state_source=mocap feeds SIH's ground truth to EKF2, but this vehicle "
                               "sends no HIL_STATE_QUATERNION (not SIH?)")
        env.mocap = MocapSource(link, cfg.mocap_noise_pos, cfg.mocap_noise_att, seed=seed,
                                reset_counter=2 * seed).start()
        env.owned = ekf2_params(cfg.mocap_delay_ms, cfg.mocap_noise_pos, cfg.mocap_noise_att, cfg.ekf2_tau_pos,
                                cfg.ekf2_tau_vel)
    return env


def wait_ready(env: FlightEnvironment, link, tol_xy: float = 0.05, tol_z: float = 0.05, timeout: float = 15.0,
               hold_s: float = 2.0):
    """With the mocap source: wait (bounded, vehicle s) until PX4's estimate agrees with the
    truth within ``tol_xy`` m horizontally and ``tol_z`` m vertically (EKF2 switched sources);
    and still so ``hold_s`` later (measured: arming right after the switch was refused, "Resolve
    system health failures first"); returns the latest estimate. The mocap's frame is reset
    first (:meth:`MocapSource.reset`)."""
    if env.mocap is None:
        return link.estimate
    env.mocap.reset()   # every EKF2 parameter is in now: have EKF2 take the mocap's height, not keep a bias

    def fused():
        est, tr = link.estimate, link.truth
        if est is None or tr is None:
            return False
        d = est.p - tr.p
        return float(np.hypot(d[0], d[1])) < tol_xy and abs(float(d[2])) < tol_z
    what = (f"PX4's estimate within {tol_xy * 100:.0f} cm (horizontal) and {tol_z * 100:.0f} cm (vertical) of "
            f"the mocap source for {hold_s:g} s")
    t_end = link.clock.now() + timeout
    try:
        while True:   # and for hold_s on end: right after the switch PX4's health checks refuse to arm
            link.wait_for(fused, max(t_end - link.clock.now(), 0.0), what)
            link.clock.sleep(hold_s)
            if fused():
                break
            if link.clock.now() >= t_end:
                raise LinkError(f"timed out after {timeout:g} s waiting for {what}")
    except LinkError as e:
        est, tr = link.estimate, link.truth
        gap = "no estimate or truth" if est is None or tr is None else \
            f"estimate − truth {np.round(1e3 * (est.p - tr.p), 1).tolist()} mm"
        raise make_abort(ParamsRefused, f"EKF2 did not take the mocap source: {e} ({gap})") from None
    d = link.estimate.p - link.truth.p
    log.info("px4: EKF2 on the mocap source (estimate %.1f mm horizontally, %.1f mm vertically from the truth)",
             1e3 * float(np.hypot(d[0], d[1])), 1e3 * float(d[2]))
    return link.estimate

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
                                                 "ekf2_ev_delay_ms": cfg.mocap_delay_ms}}

    def stop(self):
        """After landing and the parameters' restore (EKF2 flew on the mocap until GPS came back)."""
        if self.mocap is not None:
            self.mocap.stop()


def prepare(link, params, cfg, tasks, truth: bool, seed: int = 0) -> FlightEnvironment:
    """Start the mocap source (if asked) and make the wind stream; the caller sets
    ``env.owned`` with its other parameters, then calls :func:`wait_ready`."""
    wind_req = bool(tasks.dist.abs().max() > 0)
    env = FlightEnvironment(cfg.state_source, make_wind_stream(link, params, tasks.dt, wind_req, cfg.wind),
                            wind_requested=wind_req)
    if cfg.state_source == "mocap":
        if not truth:
            from metatune_torch.evaluation.backend import BackendError
            raise BackendError("px4: backend.state_source=mocap feeds SIH's ground truth to EKF2, but this vehicle "
                               "sends no HIL_STATE_QUATERNION (not SIH?)")
        env.mocap = MocapSource(link, cfg.mocap_noise_pos, cfg.mocap_noise_att, seed=seed).start()
        env.owned = ekf2_params(cfg.mocap_delay_ms, cfg.mocap_noise_pos, cfg.mocap_noise_att)
    return env


def wait_ready(env: FlightEnvironment, link, tol: float = 0.05, timeout: float = 15.0):
    """With the mocap source: wait (bounded, vehicle s) until PX4's estimate agrees with the
    truth within ``tol`` m (EKF2 switched sources); returns the latest estimate."""
    if env.mocap is None:
        return link.estimate

    def fused():
        est, tr = link.estimate, link.truth
        return est is not None and tr is not None and float(np.linalg.norm(est.p - tr.p)) < tol
    try:
        link.wait_for(fused, timeout, f"PX4's estimate within {tol * 100:.0f} cm of the mocap source")
    except LinkError as e:
        raise make_abort(ParamsRefused, f"EKF2 did not take the mocap source: {e}") from None
    log.info("px4: EKF2 on the mocap source (estimate %.1f mm from truth)",
             1e3 * float(np.linalg.norm(link.estimate.p - link.truth.p)))
    return link.estimate

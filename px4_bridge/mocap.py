"""A motion-capture state source for PX4 SITL: SIH's truth, with mocap-like noise, fed to EKF2.

On SIH with its simulated GPS, PX4's estimate sits 0.15–0.9 m from the truth in 2–4 m/s
manoeuvres (DESIGN §8), so an RMSE against the truth measures PX4's EKF, not the controller.
A lab flies such tracks with motion capture fused by EKF2 as external vision. This module
does the same over MAVLink, the path a lab's mocap takes (mocap → companion → ``ODOMETRY``):

* each ground-truth sample SIH sends (``HIL_STATE_QUATERNION``, projected onto the
  estimator's origin by ``telemetry.TruthFrame``) is sent straight back as ``ODOMETRY``
  (``MAV_FRAME_LOCAL_NED``, ``MAV_ESTIMATOR_TYPE_VISION``: PX4 v1.16 publishes that as
  ``vehicle_visual_odometry``, which EKF2 fuses; ``MAV_ESTIMATOR_TYPE_MOCAP`` goes to a topic
  EKF2 does not read), position and attitude only, each with its own Gaussian noise
  (``noise_pos`` m, ``noise_att`` rad, per axis, seeded), from the receive thread so the
  sample is not held for a control tick;
* the EKF2 parameters of :func:`ekf2_params` make it the only position and yaw source:
  vision position and yaw fused (``EKF2_EV_CTRL`` = 11), GPS, barometer and range finder off,
  vision height, no magnetometer, the vision noise from the parameters, and ``EKF2_EV_DELAY`` the sample's
  age on arrival (the bridge answers no TIMESYNC, so PX4 stamps the sample on receipt: the
  delay places it back where it was taken; EKF2 reads this delay per sample, its buffer is
  sized by ``EKF2_DELAY_MAX``). They are owned like every parameter the bridge sets:
  originals on disk first, restored at the end.

What reaches the bridge is quantised: ``HIL_STATE_QUATERNION`` carries latitude/longitude in
1e-7 deg (about 1.1 cm north, 0.8 cm east at SIH's 47° N) and altitude in mm, so the truth
itself is uniform within ±0.55 cm (0.3 cm RMS) per horizontal axis; the noise comes on top.
The truth's age is known where PX4 stamps it (the package's ``px4-v1.16.0-truth-time.patch``:
``time_usec`` = the sample's own time); :attr:`MocapSource.ages` records ``vehicle now −
sample time`` at each send, which is what ``EKF2_EV_DELAY`` should be.
"""
from __future__ import annotations

import logging
from typing import Dict, Optional

import numpy as np

from . import px4
from .convert import R_to_quat
from .link import MavLink, M
from .telemetry import SampleAge, exp_so3

log = logging.getLogger(__name__)

EV_CTRL_POS_YAW = 1 | 2 | 8   # EKF2_EV_CTRL bits: horizontal position, vertical position, yaw
HGT_REF_VISION = 3            # EKF2_HGT_REF
MAG_TYPE_NONE = 5             # EKF2_MAG_TYPE
# EKF2 parameters that take effect only at boot (EKF2 sizes its buffers when it starts), for a SITL
# this package starts for the mocap source (``boot_env``). EKF2 fuses at a horizon EKF2_DELAY_MAX
# behind now (PX4's 200 ms, raised at boot to the largest EKF2_*_DELAY, e.g. EKF2_ASP_DELAY's
# 100 ms) and its output predictor integrates the IMU over that horizon: on SIH, whose
# accelerometer noise is 0.5/1.7/1.4 m/s^2 per sample, that kept the estimate 2-4 cm from the
# truth in flight while the fused state's vision innovations were 6-9 mm. The mocap's own delay
# is EKF2_EV_DELAY (6 ms) and no other aiding source is fused, so 20 ms is enough.
BOOT_PARAMS = {"EKF2_DELAY_MAX": 20.0, "EKF2_ASP_DELAY": 0.0}


def boot_env(state_source: str) -> Dict[str, str]:
    """The environment that sets :data:`BOOT_PARAMS` when PX4 SITL boots (its rcS applies
    ``PX4_PARAM_<name>=<value>``), for ``state_source`` "mocap"; {} otherwise (PX4's GPS set-up
    needs its 110 ms GPS delay inside the horizon). A fresh SITL each start, so nothing to restore."""
    if state_source != "mocap":
        return {}
    return {f"PX4_PARAM_{k}": f"{v:g}" for k, v in BOOT_PARAMS.items()}


def ekf2_params(delay_ms: float, noise_pos: float, noise_att: float, tau_pos: float = 0.0,
                tau_vel: float = 0.0) -> Dict[str, float]:
    """The EKF2 parameters that make the mocap stream its only position and yaw source, and
    ``tau_pos`` / ``tau_vel`` (s) the time constants with which EKF2's published estimate follows
    its fused state (``EKF2_TAU_POS`` / ``EKF2_TAU_VEL``; 0 leaves PX4's 0.25 s). The output
    predictor integrates the IMU from the fusion horizon to now and is pulled to the fused state
    with these: on SIH, whose accelerometer noise is 0.5/1.7/1.4 m/s^2 per sample, PX4's 0.25 s
    left the estimate 2/4/3 cm (x/y/z RMS) from the truth in 2-3 m/s flight while the fused
    state's vision innovations were 6-9 mm (ulog: estimator_innovations)."""
    if not 0.0 <= delay_ms <= 300.0:
        raise ValueError(f"backend.mocap_delay_ms must lie in [0, 300] ms (EKF2_EV_DELAY), got {delay_ms}")
    for name, v, (lo, hi) in (("ekf2_tau_pos", tau_pos, (0.1, 1.0)), ("ekf2_tau_vel", tau_vel, (0.01, 1.0))):
        if not (v == 0.0 or lo <= v <= hi):
            raise ValueError(f"backend.{name} must be 0 (PX4's value) or lie in [{lo:g}, {hi:g}] s, got {v}")
    # the order is the order they are written: vision must be the height reference before vision
    # fusion starts (EKF2_EV_CTRL last), or EKF2 starts it with a height bias that it keeps
    # (ev_height_control.cpp) instead of resetting its height to the mocap's
    out = {"EKF2_HGT_REF": HGT_REF_VISION, "EKF2_GPS_CTRL": 0, "EKF2_BARO_CTRL": 0,
           # SIH's simulated range finder would otherwise be fused for height near the ground
           # (EKF2_RNG_CTRL 1, "conditional"): 3–7 cm from the mocap's height, measured on SIH
           "EKF2_RNG_CTRL": 0, "EKF2_MAG_TYPE": MAG_TYPE_NONE, "EKF2_EV_NOISE_MD": 1,
           # PX4's lower bounds: 0.01 m, 0.05 rad; a mocap's own noise is below them
           "EKF2_EVP_NOISE": max(0.01, 3.0 * noise_pos), "EKF2_EVA_NOISE": max(0.05, 3.0 * noise_att),
           "EKF2_EV_DELAY": float(delay_ms), "EKF2_TAU_POS": float(tau_pos), "EKF2_TAU_VEL": float(tau_vel),
           "EKF2_EV_CTRL": EV_CTRL_POS_YAW}
    assert tuple(out) == px4.MOCAP_PARAMS
    return {k: v for k, v in out.items() if not (k in ("EKF2_TAU_POS", "EKF2_TAU_VEL") and v == 0.0)}


class MocapSource:
    """Feeds every ground-truth sample back to PX4 as vision ``ODOMETRY``; a link listener.

    ``seed`` for the noise. The ages it records read the vehicle clock as the bridge clock
    minus the fastest recent delivery of PX4's own estimate (``telemetry.SampleAge``), so an
    age is the truth's delivery delay beyond the estimate's fastest (a lower bound of 1–2 ms)."""

    def __init__(self, link: MavLink, noise_pos: float = 0.002, noise_att: float = 0.0035, seed: int = 0,
                 reset_counter: int = 0):
        for name, v, hi in (("noise_pos", noise_pos, 0.1), ("noise_att", noise_att, 0.1)):
            if not 0.0 <= v <= hi:
                raise ValueError(f"backend.mocap_{name} must lie in [0, {hi}], got {v}")
        self.link, self.noise_pos, self.noise_att = link, float(noise_pos), float(noise_att)
        self.rng = np.random.default_rng(seed)
        self._clock_offset = SampleAge()
        self.sent = 0
        self.ages = []            # s, vehicle now − truth sample time, at each send (where known)
        self._last_t = None
        self._on = False
        # EKF2 sees a reset only where the counter differs from the last sample it had, also one
        # of an earlier flight's source: each flight starts from its own (the backend's flight count)
        self.reset_counter = int(reset_counter) % 256

    def start(self) -> "MocapSource":
        if not self._on:
            self.link.add_listener(self._on_message)
            self._on = True
        return self

    def reset(self):
        """Tell EKF2 the mocap frame was reset (``ODOMETRY.reset_counter`` + 1): once vision is its
        height reference, EKF2 then resets its position and height to the mocap's and drops the
        height bias it had estimated when vision fusion started before ``EKF2_HGT_REF`` said
        vision (measured on SIH: a 6–11 cm vertical offset that stayed until this reset)."""
        self.reset_counter = (self.reset_counter + 1) % 256

    def stop(self):
        if self._on:
            self.link.remove_listener(self._on_message)
            self._on = False

    def _on_message(self, msg):
        if msg.get_type() != "HIL_STATE_QUATERNION":
            return
        tr = self.link.truth
        if tr is None or tr.t_rx == self._last_t:
            return
        self._last_t = tr.t_rx
        p = tr.p + self.rng.normal(0.0, self.noise_pos, 3)
        # EKF2 v1.16 keeps a global altitude and reads an external-vision height as minus the
        # altitude (resetAltitudeTo(-z), ev_height_control.cpp): so z goes out as −(m AMSL), the
        # local NED z shifted by the estimator origin's altitude; x, y stay local NED
        frame = self.link.truth_frame
        p[2] -= frame.proj.alt0 if frame.proj is not None else 0.0
        phi = self.rng.normal(0.0, self.noise_att, 3)
        R = tr.R @ exp_so3(phi)
        cov = [float("nan")] + [0.0] * 20   # NaN first: "unknown", EKF2 takes the parameters
        nan = float("nan")
        try:
            self.link.send("odometry", 0, M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_BODY_FRD, *map(float, p),
                           [float(x) for x in R_to_quat(R)], nan, nan, nan, nan, nan, nan, cov, cov,
                           self.reset_counter, M.MAV_ESTIMATOR_TYPE_VISION, 100)
        except Exception as e:  # the link closing under the listener; the EKF then times the source out
            log.debug("mocap send failed: %s", e)
            return
        self.sent += 1
        est = self.link.estimate
        if est is not None and tr.t_vehicle > 0:
            self._clock_offset.update(est)
            self.ages.append(self.link.clock.now() - self._clock_offset.offset - tr.t_vehicle)

    def age_stats(self) -> Optional[dict]:
        """Percentiles (ms) of the recorded ages: what ``EKF2_EV_DELAY`` should be."""
        if not self.ages:
            return None
        a = np.asarray(self.ages) * 1e3
        return {"p5": float(np.percentile(a, 5)), "p50": float(np.percentile(a, 50)),
                "p95": float(np.percentile(a, 95)), "n": int(a.size)}

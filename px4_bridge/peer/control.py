"""PX4-like multicopter control loops for the test peer (numpy, one vehicle, float64).

These follow PX4 v1.16's structure closely enough that gains mean the same thing:

* :class:`AttitudeControl` — ``AttitudeControl.cpp``: quaternion error with roll/pitch
  priority (the reduced attitude, yaw mixed in by ``MC_YAW_WEIGHT`` and the yaw gain
  divided by that weight, so for small errors the yaw gain is ``MC_YAW_P``),
  ``Ω_sp = P ∘ 2 Im(q⁻¹ q_d)`` plus the yaw-rate feed-forward, clamped to ``MC_*RATE_MAX``.
* :class:`RateControl` — ``RateControl.cpp``: ``τ_n = K (P e + I − D Ω̇) + FF Ω_sp`` in
  normalised torque units, integrator frozen while landed, limited by ``MC_*_INT_LIM``
  and faded out for rate errors near 400°/s; then, as ``MulticopterRateControl.cpp``
  (v1.16.0, ``Run()``, line 223: ``torque_setpoint(2) = _output_lpf_yaw.update(torque_setpoint(2), dt)``,
  the cutoff set from ``MC_YAW_TQ_CUTOFF`` in ``parameters_updated()``, line 99), the yaw
  torque passes PX4's first-order low-pass ``AlphaFilter``: time constant
  ``T = 1 / (2π MC_YAW_TQ_CUTOFF)`` (0 Hz: ``T = 0``, no filter), per step
  ``α = dt / (T + dt)``, ``y += α (τ_z − y)``. PX4 applies it in every mode that runs the rate
  controller, OFFBOARD body-rate setpoints included, so with the default 2 Hz a companion
  that closes the yaw loop through rate setpoints sees an extra 80 ms lag on yaw.
* :class:`PositionControl` — ``PositionControl.cpp`` reduced to what AUTO.LOITER,
  AUTO.LAND and position setpoints need: P on position, PID on velocity, acceleration ->
  thrust vector with ``MPC_THR_HOVER`` and the tilt limit ``MPC_TILTMAX_AIR``.

Normalised torque and thrust become a wrench (N, N·m) in ``vehicle.py`` through
``params.torque_scale`` / ``params.normalised_to_thrust`` (PX4's normalised allocation).
"""
from __future__ import annotations

import math

import numpy as np

from ..convert import R_to_quat, quat_to_R

G = 9.80665  # PX4's CONSTANTS_ONE_G


# -- quaternions (w, x, y, z), Hamilton, as PX4's matrix::Quaternion ------------------------
def q_mul(a, b):
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw])


def q_inv(q):
    return np.array([q[0], -q[1], -q[2], -q[3]]) / float(np.dot(q, q))


def q_canonical(q):
    return -q if q[0] < 0 or (q[0] == 0 and q[1] < 0) else q


def q_between(src, dst):
    """Shortest rotation taking unit vector ``src`` to ``dst`` (PX4's Quaternion(src, dst))."""
    cr, dt = np.cross(src, dst), float(np.dot(src, dst))
    if np.linalg.norm(cr) < 1e-5 and dt < 0:
        # 180°: any axis orthogonal to src
        ax = np.cross(src, [1.0, 0.0, 0.0] if abs(src[0]) < 0.9 else [0.0, 1.0, 0.0])
        q = np.array([0.0, *ax])
    else:
        q = np.array([dt, *cr])
        q[0] += np.linalg.norm(q)
    return q / np.linalg.norm(q)


def dcm_z(q):
    return quat_to_R(q)[:, 2]


def bodyz_to_R(body_z, yaw):
    """PX4's ``bodyzToAttitude``: attitude with body z along ``body_z`` and heading ``yaw``."""
    bz = body_z / max(np.linalg.norm(body_z), 1e-9)
    y_c = np.array([-math.sin(yaw), math.cos(yaw), 0.0])
    bx = np.cross(y_c, bz)
    if bz[2] < 0:  # upside-down thrust: keep the nose, as PX4 does
        bx = -bx
    bx /= max(np.linalg.norm(bx), 1e-9)
    by = np.cross(bz, bx)
    return np.stack((bx, by, bz), axis=1)


class AttitudeControl:
    def __init__(self, params):
        self.p = params

    def update(self, R, q_d, yawspeed_ff=float("nan")):
        """Rate setpoint (rad/s, body FRD) from attitude ``R`` and setpoint ``q_d`` (w,x,y,z)."""
        p = self.p
        gain = np.array([p["MC_ROLL_P"], p["MC_PITCH_P"], p["MC_YAW_P"]], dtype=np.float64)
        yaw_w = min(max(p["MC_YAW_WEIGHT"], 0.0), 1.0)
        if yaw_w > 1e-4:
            gain[2] /= yaw_w
        q = R_to_quat(R)
        qd = np.asarray(q_d, dtype=np.float64) / np.linalg.norm(q_d)
        e_z, e_z_d = dcm_z(q), dcm_z(qd)
        qd_red = q_between(e_z, e_z_d)
        if abs(qd_red[1]) > 1 - 1e-5 or abs(qd_red[2]) > 1 - 1e-5:
            qd_red = qd
        else:
            qd_red = q_mul(qd_red, q)
        q_mix = q_canonical(q_mul(q_inv(qd_red), qd))
        w0, w3 = min(max(q_mix[0], -1.0), 1.0), min(max(q_mix[3], -1.0), 1.0)
        qd = q_mul(qd_red, np.array([math.cos(yaw_w * math.acos(w0)), 0.0, 0.0, math.sin(yaw_w * math.asin(w3))]))
        qe = q_canonical(q_mul(q_inv(q), qd))
        rate_sp = 2.0 * qe[1:] * gain
        if math.isfinite(yawspeed_ff):
            rate_sp = rate_sp + R.T[:, 2] * yawspeed_ff
        lim = np.radians([p["MC_ROLLRATE_MAX"], p["MC_PITCHRATE_MAX"], p["MC_YAWRATE_MAX"]])
        return np.clip(rate_sp, -lim, lim)


class RateControl:
    AXES = ("ROLL", "PITCH", "YAW")
    INT_LIM = ("MC_RR_INT_LIM", "MC_PR_INT_LIM", "MC_YR_INT_LIM")

    def __init__(self, params, dgyro_cutoff_hz: float = 30.0):
        self.p, self.fc = params, dgyro_cutoff_hz
        self.reset()

    def reset(self):
        self.integral = np.zeros(3)
        self.restart_derivative()
        self.yaw_lpf = 0.0  # the yaw torque filter's state (PX4's AlphaFilter; 0 at arming here)

    def restart_derivative(self):
        """Forget the gyro derivative's history (the integrator and the yaw filter hold)."""
        self._W_prev, self._dW = None, np.zeros(3)

    def yaw_filter(self, tau_z: float, dt: float) -> float:
        """PX4's ``_output_lpf_yaw.update(τ_z, dt)`` with cutoff ``MC_YAW_TQ_CUTOFF`` (Hz)."""
        fc = self.p.get("MC_YAW_TQ_CUTOFF", 0.0)
        T = 1.0 / (2 * math.pi * fc) if fc > 1.1920929e-07 else 0.0  # FLT_EPSILON, as AlphaFilter
        alpha = dt / (T + dt) if T + dt > 1.1920929e-07 else 0.0
        self.yaw_lpf = self.yaw_lpf + alpha * (tau_z - self.yaw_lpf)
        return self.yaw_lpf

    def _gains(self, kind):
        return np.array([self.p[f"MC_{a}RATE_{kind}"] for a in self.AXES], dtype=np.float64)

    def update(self, W, W_sp, dt, landed):
        """Normalised torque (3,) for body rate ``W`` and setpoint ``W_sp`` (rad/s)."""
        if self._W_prev is not None:
            a = dt / (dt + 1.0 / (2 * math.pi * self.fc))  # first-order low-pass of the gyro derivative
            self._dW = self._dW + a * ((W - self._W_prev) / dt - self._dW)
        self._W_prev = W.copy()
        K = self._gains("K")
        e = W_sp - W
        torque = K * (self._gains("P") * e + self.integral - self._gains("D") * self._dW) + self._gains("FF") * W_sp
        if not landed:
            i_factor = np.maximum(0.0, 1.0 - (e / math.radians(400.0)) ** 2)
            lim = np.array([self.p[n] for n in self.INT_LIM], dtype=np.float64)
            self.integral = np.clip(self.integral + i_factor * K * self._gains("I") * e * dt, -lim, lim)
        torque[2] = self.yaw_filter(float(torque[2]), dt)
        return torque


class PositionControl:
    def __init__(self, params):
        self.p = params
        self.reset()

    def reset(self):
        self.vel_int = np.zeros(3)
        self._v_prev, self._dv = None, np.zeros(3)

    def update(self, pos, vel, pos_sp, vel_ff, acc_ff, yaw_sp, dt, landed):
        """Attitude ``R_d`` and normalised thrust for position/velocity setpoints (NaN: unused
        axis), world NED, m, m/s, m/s²."""
        p = self.p
        kp = np.array([p["MPC_XY_P"], p["MPC_XY_P"], p["MPC_Z_P"]])
        kv = np.array([p["MPC_XY_VEL_P_ACC"], p["MPC_XY_VEL_P_ACC"], p["MPC_Z_VEL_P_ACC"]])
        ki = np.array([p["MPC_XY_VEL_I_ACC"], p["MPC_XY_VEL_I_ACC"], p["MPC_Z_VEL_I_ACC"]])
        kd = np.array([p["MPC_XY_VEL_D_ACC"], p["MPC_XY_VEL_D_ACC"], p["MPC_Z_VEL_D_ACC"]])
        vel_sp = np.where(np.isfinite(vel_ff), vel_ff, 0.0)
        have_pos = np.isfinite(pos_sp)
        vel_sp = vel_sp + np.where(have_pos, kp * (np.where(have_pos, pos_sp, 0.0) - pos), 0.0)
        vmax = p["MPC_XY_VEL_MAX"]
        n_xy = math.hypot(vel_sp[0], vel_sp[1])
        if n_xy > vmax:
            vel_sp[:2] *= vmax / n_xy
        vel_sp[2] = min(max(vel_sp[2], -p["MPC_Z_VEL_MAX_UP"]), p["MPC_Z_VEL_MAX_DN"])
        if self._v_prev is not None:
            a = dt / (dt + 1.0 / (2 * math.pi * 5.0))
            self._dv = self._dv + a * ((vel - self._v_prev) / dt - self._dv)
        self._v_prev = vel.copy()
        e_v = vel_sp - vel
        acc_sp = kv * e_v + self.vel_int - kd * self._dv + np.where(np.isfinite(acc_ff), acc_ff, 0.0)
        if not landed:
            self.vel_int = np.clip(self.vel_int + ki * e_v * dt, -G, G)
        hover = p["MPC_THR_HOVER"]
        body_z = np.array([-acc_sp[0], -acc_sp[1], G])
        body_z /= np.linalg.norm(body_z)
        tilt_max = math.radians(p["MPC_TILTMAX_AIR"])
        if math.acos(min(1.0, body_z[2])) > tilt_max:
            h = math.hypot(body_z[0], body_z[1])
            body_z = np.array([body_z[0] / h * math.sin(tilt_max), body_z[1] / h * math.sin(tilt_max),
                               math.cos(tilt_max)])
        collective = (acc_sp[2] * hover / G - hover) / max(body_z[2], 1e-3)
        collective = min(collective, -p["MPC_THR_MIN"])
        thrust = min(-collective, p["MPC_THR_MAX"])
        return bodyz_to_R(body_z, yaw_sp), thrust

"""What the bridge and the test peer assume about PX4 v1.16 (DESIGN.md §8), in one place.

Custom modes are packed into HEARTBEAT.custom_mode as ``(main << 16) | (sub << 24)``;
MAV_CMD_DO_SET_MODE takes ``param1 = 1`` (MAV_MODE_FLAG_CUSTOM_MODE_ENABLED),
``param2 = main``, ``param3 = sub``. Parameter defaults and ranges are those measured on
PX4 v1.16.0 SITL (SIH quad-X); PX4 stores any value it is sent, the ranges are metadata
that the bridge enforces before sending.
"""
from __future__ import annotations

from dataclasses import dataclass

# main modes (px4_custom_mode.h)
MAIN_MANUAL, MAIN_ALTCTL, MAIN_POSCTL, MAIN_AUTO, MAIN_ACRO, MAIN_OFFBOARD, MAIN_STABILIZED = 1, 2, 3, 4, 5, 6, 7
# AUTO sub modes
SUB_AUTO_READY, SUB_AUTO_TAKEOFF, SUB_AUTO_LOITER, SUB_AUTO_MISSION, SUB_AUTO_RTL, SUB_AUTO_LAND = 1, 2, 3, 4, 5, 6

MODE_NAMES = {
    (MAIN_MANUAL, 0): "MANUAL", (MAIN_ALTCTL, 0): "ALTCTL", (MAIN_POSCTL, 0): "POSCTL",
    (MAIN_ACRO, 0): "ACRO", (MAIN_OFFBOARD, 0): "OFFBOARD", (MAIN_STABILIZED, 0): "STABILIZED",
    (MAIN_AUTO, SUB_AUTO_READY): "AUTO.READY", (MAIN_AUTO, SUB_AUTO_TAKEOFF): "AUTO.TAKEOFF",
    (MAIN_AUTO, SUB_AUTO_LOITER): "AUTO.LOITER", (MAIN_AUTO, SUB_AUTO_MISSION): "AUTO.MISSION",
    (MAIN_AUTO, SUB_AUTO_RTL): "AUTO.RTL", (MAIN_AUTO, SUB_AUTO_LAND): "AUTO.LAND",
}
MODE_BY_NAME = {v: k for k, v in MODE_NAMES.items()}

# SET_ATTITUDE_TARGET.type_mask bits (MAVLink ATTITUDE_TARGET_TYPEMASK)
TM_ROLL_RATE_IGNORE, TM_PITCH_RATE_IGNORE, TM_YAW_RATE_IGNORE = 1, 2, 4
TM_THRUST_BODY_SET, TM_THROTTLE_IGNORE, TM_ATTITUDE_IGNORE = 32, 64, 128
TYPE_MASK_ATTITUDE = TM_ROLL_RATE_IGNORE | TM_PITCH_RATE_IGNORE | TM_YAW_RATE_IGNORE  # 7: attitude + thrust
TYPE_MASK_RATES = TM_ATTITUDE_IGNORE  # 128: body rates + thrust

# PX4 identifies itself as system 1, component 1 (autopilot), MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_PX4
PX4_SYSID, PX4_COMPID = 1, 1


def pack_custom_mode(main: int, sub: int = 0) -> int:
    return (int(main) << 16) | (int(sub) << 24)


def unpack_custom_mode(custom_mode: int) -> tuple:
    return (int(custom_mode) >> 16) & 0xFF, (int(custom_mode) >> 24) & 0xFF


def mode_name(main: int, sub: int = 0) -> str:
    return MODE_NAMES.get((main, sub if main == MAIN_AUTO else 0), f"custom({main},{sub})")


@dataclass(frozen=True)
class ParamSpec:
    """One PX4 parameter: default value, [lo, hi] range (None: unbounded), integer or float."""

    default: float
    lo: float = None
    hi: float = None
    is_int: bool = False

    def clamp(self, value: float) -> float:
        v = float(value)
        if self.lo is not None:
            v = max(v, self.lo)
        if self.hi is not None:
            v = min(v, self.hi)
        return float(round(v)) if self.is_int else v


# Measured on PX4 v1.16.0 (DESIGN.md §8) where given there; the rest are PX4's documented
# defaults for the same release, needed by the peer's PX4-like loops.
PARAMS = {
    # attitude P: rate setpoint (rad/s) per rad of attitude error
    "MC_ROLL_P": ParamSpec(6.5, 0.0, 12.0), "MC_PITCH_P": ParamSpec(6.5, 0.0, 12.0),
    "MC_YAW_P": ParamSpec(2.8, 0.0, 5.0), "MC_YAW_WEIGHT": ParamSpec(0.4, 0.0, 1.0),
    "MC_ROLLRATE_MAX": ParamSpec(220.0, 0.0, 1800.0), "MC_PITCHRATE_MAX": ParamSpec(220.0, 0.0, 1800.0),
    "MC_YAWRATE_MAX": ParamSpec(200.0, 0.0, 1800.0),  # deg/s
    # rate PID: normalised torque per rad/s of rate error (and its integral / derivative)
    "MC_ROLLRATE_P": ParamSpec(0.15, 0.01, 0.5), "MC_PITCHRATE_P": ParamSpec(0.15, 0.01, 0.6),
    "MC_YAWRATE_P": ParamSpec(0.2, 0.0, 0.6),
    "MC_ROLLRATE_I": ParamSpec(0.2, 0.0, None), "MC_PITCHRATE_I": ParamSpec(0.2, 0.0, None),
    "MC_YAWRATE_I": ParamSpec(0.1, 0.0, None),
    "MC_ROLLRATE_D": ParamSpec(0.003, 0.0, 0.01), "MC_PITCHRATE_D": ParamSpec(0.003, 0.0, 0.01),
    "MC_YAWRATE_D": ParamSpec(0.0, 0.0, None),
    "MC_ROLLRATE_FF": ParamSpec(0.0, 0.0, None), "MC_PITCHRATE_FF": ParamSpec(0.0, 0.0, None),
    "MC_YAWRATE_FF": ParamSpec(0.0, 0.0, None),
    "MC_ROLLRATE_K": ParamSpec(1.0, 0.01, 5.0), "MC_PITCHRATE_K": ParamSpec(1.0, 0.01, 5.0),
    "MC_YAWRATE_K": ParamSpec(1.0, 0.01, 5.0),
    "MC_RR_INT_LIM": ParamSpec(0.3, 0.0, None), "MC_PR_INT_LIM": ParamSpec(0.3, 0.0, None),
    "MC_YR_INT_LIM": ParamSpec(0.3, 0.0, None),
    # first-order low-pass of the rate controller's yaw torque output, Hz (0: off);
    # mc_rate_control_params.c, applied in MulticopterRateControl::Run (v1.16.0 line 223)
    "MC_YAW_TQ_CUTOFF": ParamSpec(2.0, 0.0, 10.0),
    # scale thrust and torque setpoints by the battery's voltage (0 off, 1 on)
    "MC_BAT_SCALE_EN": ParamSpec(0, 0, 1, is_int=True),
    # position control (used in AUTO.LOITER / AUTO.LAND and for position setpoints)
    "MPC_XY_P": ParamSpec(0.95, 0.0, 2.0), "MPC_Z_P": ParamSpec(1.0, 0.1, 1.5),
    "MPC_XY_VEL_P_ACC": ParamSpec(1.8, 1.2, 5.0), "MPC_Z_VEL_P_ACC": ParamSpec(4.0, 2.0, 15.0),
    "MPC_XY_VEL_I_ACC": ParamSpec(0.4, 0.0, 60.0), "MPC_Z_VEL_I_ACC": ParamSpec(2.0, 0.2, 3.0),
    "MPC_XY_VEL_D_ACC": ParamSpec(0.2, 0.0, 2.0), "MPC_Z_VEL_D_ACC": ParamSpec(0.0, 0.0, 2.0),
    "MPC_THR_HOVER": ParamSpec(0.5, 0.1, 0.8), "MPC_THR_MIN": ParamSpec(0.12, 0.05, 1.0),
    "MPC_THR_MAX": ParamSpec(1.0, 0.0, 1.0), "MPC_TILTMAX_AIR": ParamSpec(45.0, 20.0, 89.0),  # deg
    "MPC_XY_VEL_MAX": ParamSpec(12.0, 0.0, 20.0), "MPC_Z_VEL_MAX_UP": ParamSpec(3.0, 0.5, 8.0),
    "MPC_Z_VEL_MAX_DN": ParamSpec(1.5, 0.5, 4.0), "MPC_LAND_SPEED": ParamSpec(0.7, 0.6, None),
    # commander
    "COM_OF_LOSS_T": ParamSpec(1.0, 0.0, 60.0),  # s, offboard signal loss timeout
    "COM_OBL_RC_ACT": ParamSpec(0, 0, 7, is_int=True),  # offboard loss action (0 position -> hold without RC)
    "COM_DISARM_LAND": ParamSpec(2.0, -1.0, 20.0), "COM_DISARM_PRFLT": ParamSpec(10.0, -1.0, 20.0),
    "MAV_SYS_ID": ParamSpec(1, 1, 250, is_int=True),
    # EKF2 aiding sources (params_external_vision/gnss/barometer/magnetometer.yaml, v1.16.0):
    # what mocap.ekf2_params sets to fuse a motion-capture stream instead of GPS
    "EKF2_EV_CTRL": ParamSpec(0, 0, 15, is_int=True), "EKF2_GPS_CTRL": ParamSpec(7, 0, 15, is_int=True),
    "EKF2_BARO_CTRL": ParamSpec(1, 0, 1, is_int=True), "EKF2_HGT_REF": ParamSpec(1, 0, 3, is_int=True),
    "EKF2_MAG_TYPE": ParamSpec(0, 0, 6, is_int=True), "EKF2_EV_NOISE_MD": ParamSpec(0, 0, 1, is_int=True),
    "EKF2_EVP_NOISE": ParamSpec(0.1, 0.01, None), "EKF2_EVA_NOISE": ParamSpec(0.1, 0.05, None),
    "EKF2_EV_DELAY": ParamSpec(0.0, 0.0, 300.0),  # ms
    "EKF2_RNG_CTRL": ParamSpec(1, 0, 2, is_int=True),  # range-finder height (SIH simulates one)
    # EKF2's output predictor (module.yaml): how tightly the published estimate follows the fused state
    "EKF2_TAU_POS": ParamSpec(0.25, 0.1, 1.0), "EKF2_TAU_VEL": ParamSpec(0.25, 0.0, 1.0),
}
# the EKF2 parameters the mocap state source owns (set, originals kept, restored like the gains)
MOCAP_PARAMS = ("EKF2_HGT_REF", "EKF2_GPS_CTRL", "EKF2_BARO_CTRL", "EKF2_RNG_CTRL", "EKF2_MAG_TYPE",
                "EKF2_EV_NOISE_MD", "EKF2_EVP_NOISE", "EKF2_EVA_NOISE", "EKF2_EV_DELAY", "EKF2_TAU_POS",
                "EKF2_TAU_VEL", "EKF2_EV_CTRL")

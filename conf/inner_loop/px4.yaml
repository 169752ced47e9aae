# the loop as flown on PX4 (px4_bridge, backend.mode=rates, type_mask 128):
# metatune_torch/px4_rate_loop.py (PX4RateLoop). The companion's torque goes out as the
# torque-equivalent rate setpoint Ω̂ + τ/(S∘P_rate) and PX4's rate P loop acts on its
# low-passed gyro; P_rate (MC_*RATE_P) is set from the first gains, as the bridge sets it.
# With gain_bounds: null the k_Ω bounds become S∘[p_rate_lo, p_rate_hi] (PX4's MC_* ranges).
type: px4
rate_hz: 200.0              # PX4's rate loop = SIH gyro rate min(IMU_GYRO_RATEMAX, IMU_INTEG_RATE), Hz; x dt whole
gyro_cutoff_hz: 40.0        # IMU_GYRO_CUTOFF, Hz (2nd-order low-pass); 0: none
max_rate_sp: 10.0           # rad/s, the bridge's clamp of the rate setpoint (backend offboard.max_rate_sp)
p_rate_lo: [0.01, 0.01, 0.0]  # MC_ROLLRATE_P, MC_PITCHRATE_P, MC_YAWRATE_P ranges (PX4 v1.16.0)
p_rate_hi: [0.5, 0.6, 0.6]
normalised_actuators: true  # PX4/SIH scale a normalised wrench by the task's rotors (T_max / nominal)
# the estimate as EKF2 delivers it, per task (domain randomisation):
latency_ms: [4.0, 12.0]     # delay after the bridge's extrapolation (measured age 8/12/16 ms p5/p50/p95,
                            # minus the 0-8 ms since arrival that the bridge extrapolates), ms
gyro_noise: [0.14, 0.07, 0.03]   # rad/s per axis, SIH's gyro noise
gyro_noise_scale: [0.5, 1.5]     # per-task factor on gyro_noise

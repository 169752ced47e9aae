# @package _global_
# PX4 over MAVLink (px4_bridge/backend.py, px4_bridge/README.md). Select it with `backend=px4`.
# The connection comes from the top-level `px4:` block, so one override sets it for every
# tool that talks to PX4:
#   python evaluate.py backend=px4 px4.url=udpin:127.0.0.1:14540 baseline=<a.pt> policy=<b.pt>
# (this file is in the _global_ package so that it can define that block next to `backend:`).
px4:
  url: udpin:127.0.0.1:14540      # PX4 SITL's offboard/API link sends to UDP 14540 on this host

backend:
  _target_: px4_bridge.backend.PX4Backend
  url: ${px4.url}
  vehicle: ${vehicle}             # the airframe PX4 flies: its rotors scale MC_* and the thrust
  connect_timeout: 15.0           # s to wait for PX4's first HEARTBEAT
  time_scale: 1.0                 # vehicle s per wall s: PX4_SIM_SPEED_FACTOR (lockstep SIH), 1 = real time
  mode: rates                     # rates: SET_ATTITUDE_TARGET type_mask 128 (body rates + thrust)
                                  # attitude: type_mask 7 (attitude + thrust)
                                  # onboard: the loop runs inside PX4 (metatune_onboard module, a build
                                  # with `python -m px4_bridge.sitl build --onboard <artefact>`); the
                                  # companion streams the reference and gains (px4_bridge/onboard_loop.py)
  setpoint_rate_hz: 200.0         # >= 50, a divisor of the artefact's control rate (above it: every tick);
                                  # every tick, as trained: a 10 ms hold halved the policy's gain on the peer
  estimate_rate_hz: 125.0         # ODOMETRY asked for: PX4's EKF output rate (8 ms), so no sample is
                                  # skipped or held twice (100 Hz resamples the 8 ms grid into 8/16 ms gaps)
  truth_rate_hz: 50.0             # HIL_STATE_QUATERNION (SIH ground truth); 0 = not asked for
  telemetry_timeout: 0.25         # s without a new estimate -> AUTO.LAND
  coast_after: 0.025              # s: an estimate older than this (PX4's timestamps) is not used,
                                  # the ESO coasts on its model (offboard.OffboardConfig)
  resync_after: 0.05              # s: after a coast this long the fresh estimate resets the ESO's
                                  # kinematic states (disturbance estimates kept); 0 = never
  pace: vehicle                   # vehicle: ticks follow PX4's clock read from its estimates (a lockstep
                                  # SITL stops it when starved of CPU); bridge: this host's clock (pacing.py)
  pace_ahead_max: 0.02            # s a tick may run past the newest estimate's time before the loop waits
  heartbeat_timeout: 3.0          # s without HEARTBEAT -> AUTO.LAND
  max_pos_error: 4.0              # m from the reference -> divergence -> AUTO.LOITER, then AUTO.LAND
  max_tilt_deg: 75.0              # deg -> divergence
  max_late_fraction: 0.5          # of the last second's ticks late -> the companion cannot keep up -> hold
  command_timeout: 0.5            # s per COMMAND_LONG try
  command_retries: 3
  param_rate_hz: 50.0             # PARAM_SET rate limit; each set is confirmed by PARAM_VALUE; writes go
                                  # in 0.2 s bursts 2.5 s apart (PX4's autosave: params.py)
  param_timeout: 0.5              # s per PARAM_SET try
  param_retries: 5
  stream_gains: auto              # MC_* follow a policy's gains in attitude mode (auto | on | off)
  v_max: 2.0                      # m/s, take-off / lead-in / brake chunks around the tasks
  a_max: 3.0                      # m/s^2
  settle_s: 1.0                   # s of hover after take-off and before landing
  land_timeout: 30.0              # s to wait for touchdown and disarm (only while the link answers)
  link_wait_s: 10.0               # s to wait for a lost link to answer again (to restore the parameters
                                  # and land); then the grid stops and writes the report of the flights flown
  wind: true                      # stream the tasks' wind to a vehicle that applies it (the package's
                                  # patched SIH, px4_bridge/wind.py); flights.csv: wind_applied
  state_source: gps               # what EKF2 fuses: gps (PX4's set-up) | mocap (SIH truth + mocap-like
                                  # noise as external vision, GPS off: px4_bridge/mocap.py)
  mocap_noise_pos: 0.002          # m per axis (1 sigma), state_source=mocap
  mocap_noise_att: 0.0035         # rad per axis (1 sigma)
  mocap_delay_ms: 6.0             # EKF2_EV_DELAY: the mocap sample's age on arrival at PX4
  ekf2_tau_pos: 0.1               # EKF2_TAU_POS (s) with state_source=mocap, 0: PX4's 0.25 (how fast the
                                  # published estimate follows the fused one: at 0.25 s SIH's accelerometer noise
                                  # kept it 2-4 cm from the truth in flight; px4_bridge/mocap.py)
  ekf2_tau_vel: 0.1               # EKF2_TAU_VEL (s), 0: PX4's 0.25
  onboard_lead_s: 0.1             # mode onboard: s of reference sent ahead of PX4's clock (a tick later
                                  # than half of it aborts the flight: the stream would run short)
  onboard_state_rate_hz: 100.0    # mode onboard: the module's mt_state (DEBUG_FLOAT_ARRAY) rate asked for
  onboard_gains_timeout_s: 0.25   # mode onboard, a policy: the module falls back when its gains are older
  onboard_ready_timeout: 3.0      # mode onboard: s to wait for the module to report READY
  originals_file: null            # where the MC_* originals are kept (null: <run dir>/px4_params_original.json);
                                  # after a kill -9: python -m px4_bridge.restore <that file>
  crash:
    _target_: metatune_torch.closed_loop.CrashCriteria
    max_tilt_deg: 90.0
    max_pos_error: 10.0           # m

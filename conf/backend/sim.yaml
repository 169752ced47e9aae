# Embedded higher-fidelity plant (metatune_torch/evaluation/plant.py), PX4 SIH quad-X defaults
_target_: metatune_torch.evaluation.sim_backend.SimBackend
vehicle: ${vehicle}
plant_params:
  _target_: metatune_torch.evaluation.plant.PlantParams
  physics_dt: 0.001         # s, physics substep (1 kHz)
  latency: 0.005            # s, age of each measurement (one control tick)
  motor_tau: null           # s, null: vehicle.motor_tau (SIH 0.05)
  drag: null                # N/(m/s), null: vehicle.drag (SIH 1.0)
  angular_damping: null     # N m/(rad/s), null: vehicle.angular_damping (SIH 0.025)
  saturate: true            # rotor thrust limited to [0, max_rotor_thrust]
crash:
  _target_: metatune_torch.closed_loop.CrashCriteria
  max_tilt_deg: 90.0
  max_pos_error: 10.0       # m
dtype: float64             # float64 | float32
device: null              # torch device of the simulation (null: CPU)

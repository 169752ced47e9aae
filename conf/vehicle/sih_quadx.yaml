# PX4 SIH quad-X (DESIGN.md §4); SI units, body FRD
_target_: metatune_torch.vehicles.VehicleParams
name: sih_quadx
mass: 1.0                       # kg
inertia: [0.025, 0.025, 0.030]  # kg m^2
arm: 0.2                        # m
max_rotor_thrust: 5.0           # N per rotor
max_rotor_torque: 0.1           # N m per rotor
drag: 1.0                       # N/(m/s), linear drag (plant, ESO model, feed-forward)
angular_damping: 0.025          # N m/(rad/s)
motor_tau: 0.05                 # s, first-order motor lag
gravity: 9.81                   # m/s^2

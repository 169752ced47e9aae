# Holybro x500 as PX4 models it; SI units, body FRD
_target_: metatune_torch.vehicles.VehicleParams
name: x500
mass: 2.0
inertia: [0.0217, 0.0217, 0.040]
arm: 0.25
max_rotor_thrust: 8.55
max_rotor_torque: 0.12
drag: 0.5
angular_damping: 0.025
motor_tau: 0.05
gravity: 9.81

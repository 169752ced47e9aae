# the task distribution p(T): reference kind x speed x wind (tasks.TaskDistribution)
_target_: metatune_torch.tasks.TaskDistribution
kinds: [circle_2d, circle_3d, figure8, double_eight, min_snap]
speed: [2.0, 4.0]      # m/s, uniform
force: 2.0             # N, constant horizontal wind force, uniform in [0, force]
torque: 0.05           # N m, constant body torque, uniform in [0, torque]
gusts: 1               # 1-cos gusts per task
gust_force: 1.0        # N, peak
gust_torque: 0.02      # N m, peak
noise_force: 0.0       # N, std per axis of low-pass turbulence (time constant 0.5 s)
noise_torque: 0.0      # N m, the same for the body torque
coupled_wind: false    # true: one strength a ~ U[0, 1] per task scales every wind magnitude above
                       # together, as the evaluation grid's levels do (conf/task/px4.yaml)
flyable: null          # trajectories.reach.ReachLimits fields: grow each curve to within the rotors'
                       # reach as the grid does; null keeps the nominal sizes
duration: 5.0          # s of flight per task
heading_deg: 0.0       # deg: every path and its yaw turned about the vertical (north -> east)
dt: ${dt}
noise:                 # sensor noise std
  pos: 0.005           # m
  att: 0.002           # rad
  rate: 0.01           # rad/s
randomise:             # per-task training plant around the vehicle (tasks.DomainRandomisation); null: the vehicle
  mass_rel: [-0.15, 0.15]      # relative mass change
  inertia_rel: [-0.15, 0.15]   # relative inertia change, per axis
  drag_scale: [0.5, 1.5]       # factor on vehicle.drag
  damping_scale: [0.5, 1.5]    # factor on vehicle.angular_damping
  motor_tau: [0.03, 0.07]      # s, motor time constant
  t_max_rel: [-0.1, 0.1]       # relative change of max rotor thrust
  latency_steps: [0, 2]        # measurement delay, control steps (5 ms each), inclusive
  noise_scale: [0.5, 1.5]      # factor on the sensor noise std

# the task distribution p(T): reference kind x speed x wind (tasks.TaskDistribution)
_target_: metatune_torch.tasks.TaskDistribution
kinds: [circle_2d, circle_3d, figure8, double_eight, min_snap]
speed: [2.0, 4.0]      # m/s, uniform
force: 2.0             # N, constant horizontal wind force, uniform in [0, force]
torque: 0.05           # N m, constant body torque, uniform in [0, torque]
gusts: 1               # 1-cos gusts per task
gust_force: 1.0        # N, peak
gust_torque: 0.02      # N m, peak
duration: 5.0          # s of flight per task
dt: ${dt}
noise:                 # sensor noise std
  pos: 0.005           # m
  att: 0.002           # rad
  rate: 0.01           # rad/s

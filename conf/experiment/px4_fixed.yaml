# @package _global_
# the tuned fixed-gain baseline for flights on PX4 (rates mode): adj_fixed on the same tasks
# as experiment=px4 (task=px4: the grid's wind and reference sizes), with PX4's rate loop in
# the training plant (inner_loop=px4), per-task estimate delays 4-12 ms and SIH's gyro noise
# x 0.5-1.5, and k_Ω inside PX4's MC_*RATE_P ranges (gain_bounds: null -> computed from them,
# px4_rate_loop.px4_gain_bounds)
defaults:
  - override /task: px4
  - override /inner_loop: px4
mode: adj_fixed
gain_bounds: null
trainer:
  steps: 80
  batch: 32
  val_every: 20
  val_batch: 32
  checkpoint_every: 20
  figures_every: 80
  path: compiled
optimizer:
  lr: 3.0e-2

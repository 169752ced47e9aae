# @package _global_
# the tuned fixed-gain baseline for flights on PX4 in onboard mode (backend.mode=onboard): the
# loop runs inside PX4 (the metatune_onboard module) and its thrust and torque go straight to
# PX4's control allocator, so no PX4 rate loop sits in the plant (inner_loop=none) and k_Ω is
# not bound to PX4's MC_*RATE_P ranges. The module reads PX4's own estimate each tick (0-8 ms
# old on SITL: EKF2's output on SIH's 4 ms steps), as the default domain randomisation's 0-2
# steps of latency. Same tasks as experiment=px4_fixed (task=px4: the grid's wind and sizes).
defaults:
  - override /task: px4
  - override /inner_loop: none
mode: adj_fixed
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

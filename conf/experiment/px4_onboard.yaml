# @package _global_
# MetaTune for flights on PX4 in onboard mode (see experiment=px4_onboard_fixed): the policy on
# the plain training plant (no PX4 rate loop: the module's torque reaches the allocator); start it
# from the px4_onboard_fixed artefact with policy.init_from=<that run>/artefact.pt. The companion
# streams the policy's gains at its 20 Hz; they reach the module 1-3 ticks after the estimate
# they were computed from (measured on SITL), which the model does not hold.
defaults:
  - override /task: px4
  - override /inner_loop: none
mode: metatune
trainer:
  steps: 600
  batch: 32
  val_every: 50
  val_batch: 32
  checkpoint_every: 50
  figures_every: 600
  path: compiled
optimizer:
  lr: 1.0e-3

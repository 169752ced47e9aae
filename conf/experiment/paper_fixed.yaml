# @package _global_
# the fixed-gain baseline of Table II: direct adjoint tuning of one gain vector on the same
# tasks as experiment=paper (its validation RMSE is flat after ~100 steps at this rate)
defaults:
  - override /task: paper
mode: adj_fixed
trainer:
  steps: 300
  batch: 64
  val_every: 50
  val_batch: 64
  checkpoint_every: 50
  figures_every: 300
  path: compiled
optimizer:
  lr: 1.0e-2

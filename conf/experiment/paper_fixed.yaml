# @package _global_
# the fixed-gain baseline of Table II: direct adjoint tuning of one gain vector on the same
# tasks as experiment=paper
defaults:
  - override /task: paper
mode: adj_fixed
trainer:
  steps: 150
  batch: 32
  val_every: 25
  val_batch: 32
  checkpoint_every: 25
  path: compiled
optimizer:
  lr: 1.0e-2

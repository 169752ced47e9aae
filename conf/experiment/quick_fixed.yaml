# @package _global_
# the tuned fixed-gain baseline of `make train`: adj_fixed on the same tasks as experiment=quick
defaults:
  - override /task: quick
mode: adj_fixed
trainer:
  steps: 40
  batch: 16
  val_every: 10
  val_batch: 16
  checkpoint_every: 10
  figures_every: 40
  path: compiled
optimizer:
  lr: 3.0e-2

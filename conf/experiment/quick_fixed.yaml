# @package _global_
# the tuned fixed-gain baseline of `make train`: adj_fixed on the same tasks as experiment=quick
defaults:
  - override /task: quick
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

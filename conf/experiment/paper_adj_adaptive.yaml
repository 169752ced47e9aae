# @package _global_
mode: adj_adaptive
optimizer:
  lr: 1.0e-2
trainer:
  steps: 300
  batch: 32
  val_every: 25
  val_batch: 32

# @package _global_
# the fixed-gain baseline of Table II: direct tuning of one gain vector with the adjoint
mode: adj_fixed
optimizer:
  lr: 1.0e-2
trainer:
  steps: 300
  batch: 32
  val_every: 25
  val_batch: 32

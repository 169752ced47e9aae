# @package _global_
# a short MetaTune run on the embedded default (README's main command): ~1-2 min on 2 cores
mode: metatune
task:
  duration: 2.0
  kinds: [circle_2d, figure8, min_snap]
trainer:
  steps: 30
  batch: 8
  val_every: 10
  val_batch: 8
  checkpoint_every: 10
  figures_every: 30
optimizer:
  lr: 3.0e-3

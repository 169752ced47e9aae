# @package _global_
# the paper's MetaTune run (§IV-B): policy at 20 Hz, Adam 1e-3, tasks with wind
mode: metatune
trainer:
  steps: 500
  batch: 32
  val_every: 25
  val_batch: 32

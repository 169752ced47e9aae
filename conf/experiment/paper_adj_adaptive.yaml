# @package _global_
# a time-varying schedule tuned directly (Table I's Adj-Adaptive) on the tasks of experiment=paper
defaults:
  - override /task: paper
mode: adj_adaptive
optimizer:
  lr: 1.0e-2
trainer:
  steps: 300
  batch: 32
  val_every: 25
  val_batch: 32
  path: compiled

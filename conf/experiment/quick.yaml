# @package _global_
# the short MetaTune run of `make train` (README's main command); with
# policy.init_from=<quick_fixed artefact> it starts from the tuned baseline
defaults:
  - override /task: quick
mode: metatune
trainer:
  steps: 40
  batch: 16
  val_every: 10
  val_batch: 16
  checkpoint_every: 10
  figures_every: 40
  path: compiled
optimizer:
  lr: 3.0e-3

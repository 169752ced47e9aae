# @package _global_
# the short MetaTune run of `make train` (README's main command); with
# policy.init_from=<quick_fixed artefact> it starts from the tuned baseline
defaults:
  - override /task: quick
mode: metatune
trainer:
  steps: 300
  batch: 32
  val_every: 50
  val_batch: 32
  checkpoint_every: 50
  figures_every: 300
  path: compiled
optimizer:
  lr: 1.0e-3

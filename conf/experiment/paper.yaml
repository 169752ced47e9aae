# @package _global_
# the paper's MetaTune run (§IV-B): policy at 20 Hz on the domain-randomised training model;
# `make paper` starts it from the experiment=paper_fixed artefact (policy.init_from), so it
# only has to learn what adapting the gains adds to the tuned fixed ones
defaults:
  - override /task: paper
mode: metatune
trainer:
  steps: 1200
  batch: 64
  val_every: 100
  val_batch: 64
  checkpoint_every: 100
  figures_every: 400
  path: compiled
optimizer:
  lr: 1.0e-3

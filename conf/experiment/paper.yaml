# @package _global_
# the paper's MetaTune run (§IV-B): policy at 20 Hz on the domain-randomised training model;
# `make paper` starts it from the experiment=paper_fixed artefact (policy.init_from)
defaults:
  - override /task: paper
mode: metatune
trainer:
  steps: 300
  batch: 32
  val_every: 25
  val_batch: 32
  checkpoint_every: 25
  path: compiled
optimizer:
  lr: 1.0e-3

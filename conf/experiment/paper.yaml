# @package _global_
# the paper's MetaTune run (§IV-B): policy at 20 Hz on the domain-randomised training model;
# `make paper` starts it from the experiment=paper_fixed artefact (policy.init_from), so it
# only has to learn what adapting the gains adds to the tuned fixed ones
defaults:
  - override /task: paper
mode: metatune
trainer:
  steps: 3600          # with trainer.export=best; 1200 / 2400 / 3600 gave -48.3/-52.4/-49.0, -50.3/-55.3/-52.3,
                       # -50.5/-56.0/-53.3 % at 2/3/4 m/s on the evaluation grid (2026-12-25), still improving
  batch: 64
  val_every: 100
  val_batch: 64
  checkpoint_every: 100
  figures_every: 400
  path: compiled
optimizer:
  lr: 1.0e-3

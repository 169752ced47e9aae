# @package _global_
# MetaTune for flights on PX4 (rates mode): the policy on the training model with PX4's rate
# loop (inner_loop=px4, see experiment=px4_fixed); start it from the px4_fixed artefact with
# policy.init_from=<px4_fixed run>/artefact.pt. PX4 holds the rate gain set from the policy's
# first k_Ω for the whole flight (the bridge streams no gains in rates mode), and so does the model.
defaults:
  - override /task: px4
  - override /inner_loop: px4
mode: metatune
gain_bounds: null
trainer:
  steps: 600           # 300 left the policy within 1-13 % of its task=px4 baseline on PX4 SITL (validation
                       # 0.1125 -> 0.0892 m); 600 reach 0.0794 m, and the SITL margin grew with it. On an
                       # AVX-512 machine (another rounding, another run) the best of the 600, exported by
                       # trainer.export=best, is step 500: 0.0772 m (step 600: 0.0896 m)
  batch: 32
  val_every: 50
  val_batch: 32
  checkpoint_every: 50
  figures_every: 600
  path: compiled
optimizer:
  lr: 1.0e-3

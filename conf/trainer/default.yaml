# training.trainer.TrainerConfig
_target_: metatune_torch.training.trainer.TrainerConfig
steps: 200
batch: 16
val_every: 20
val_batch: 16
val_seed: 10000
grad_clip: 1.0
checkpoint_every: 20
stop_after: null
resume: null
path: eager            # eager | compiled
figures_every: 50
gauss_newton: false
gn_rel_eps: 1.0e-3
progress: true

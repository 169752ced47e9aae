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
resume: null           # a run dir to continue (its config must match but for checkpoint.RESUME_MAY_CHANGE)
overwrite: false       # true: replace the run already in the run dir (else train.py refuses it)
path: eager            # eager | compiled
figures_every: 50
gauss_newton: false
gn_rel_eps: 1.0e-3
progress: true
objective: rmse        # rmse: mean over tasks of sqrt(L_b) (per-task RMS, what evaluation reports) | mse: mean of L_b
export: best           # best: artefact.pt holds the best validation's parameters (fewest crashed, then lowest RMSE) | last: the last step's

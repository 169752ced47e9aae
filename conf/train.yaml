# python train.py [group=option ...] [key=value ...]   (see README "Training")
defaults:
  - vehicle: sih_quadx
  - task: default
  - loss: default
  - policy: mlp
  - optimizer: adam
  - trainer: default
  - logger: tensorboard
  - inner_loop: none
  - _self_
  - experiment: null

mode: metatune        # metatune | adj_fixed | adj_adaptive | dt_base | dt_fixed | dt_adaptive_history | dt_adaptive_ctg
seed: 0               # policy initialisation and training task batches
dtype: float32        # float32 | float64
device: cpu           # cpu | cuda | cuda:N
dt: 0.005             # control period, s
threads: 1            # torch CPU threads (null = torch's default); 1 is fastest for B <~ 256 on few cores
eso:                  # fixed shape of the ESO's fal nonlinearity (observer.py)
  alpha1: 0.75
  alpha2: 0.5
  delta_p: 0.05       # m
  delta_R: 0.05       # rad
controller:           # controller.ControllerLimits: what the controller may ask of the rotors (null: unlimited)
  drag_ff: true       # feed the vehicle's known linear drag forward (-c_v v_d in the thrust vector)
  tilt_max_deg: 55.0  # max angle of the thrust vector from vertical, deg (PX4: MPC_TILTMAX_AIR)
  thrust_min_frac: 0.1  # min vertical thrust, fraction of 4 x max_rotor_thrust
  thrust_max_frac: 0.9  # max |thrust vector|, fraction of 4 x max_rotor_thrust (headroom for torques)
  yaw_torque_max: 0.1   # N m, |tau_z| bound (yaw has the lowest priority)
gain_bounds: null     # null = gains.DEFAULT_BOUNDS, or {lo: [18 values], hi: [18 values]}

hydra:
  job:
    chdir: false
  run:
    dir: ${resume_or:${trainer.resume},outputs/train/${mode}/${now:%Y-%m-%d_%H-%M-%S}}   # a resume: its run dir
  # train.py writes .hydra/ itself once the run can start (a refused run must not rewrite the
  # files of the run it was refused from); the callback claims the run dir before Hydra uses it
  output_subdir: null
  callbacks:
    run_dir_guard:
      _target_: metatune_torch.training.run_dir.RunDirGuard
  job_logging:  # status on stdout, warnings and errors on stderr; train.log survives a full disk
    filters:
      below_warning:
        (): metatune_torch.training.cli_logging.BelowLevel
        level: WARNING
    handlers:
      console:
        filters: [below_warning]
      errors:
        class: logging.StreamHandler
        formatter: simple
        stream: ext://sys.stderr
        level: WARNING
      file:
        class: metatune_torch.training.cli_logging.RunLogFileHandler
    root:
      handlers: [console, errors, file]
  sweep:
    dir: multirun/train/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}_${mode}
  help:
    app_name: train.py
    header: |
      train.py — tune a quadrotor's SE(3) controller and ESO gains (18) by gradient descent
      through the differentiable closed loop (adjoint gradients), or meta-train the MetaTune
      policy that schedules them.
    footer: |
      Examples:
        python train.py experiment=quick                      # short MetaTune run + artefact
        python train.py mode=adj_fixed trainer.steps=100      # direct fixed-gain tuning
        python train.py -m mode=adj_fixed,adj_adaptive,metatune   # a sweep (Hydra multirun)
        python train.py trainer.resume=outputs/train/metatune/<run>   # continue a killed run
      Outputs (run dir): checkpoint.pt, artefact.pt (for evaluate.py and px4_bridge), tb/ (TensorBoard).
      Unknown keys and bad values fail with a message naming the field.
    template: |
      ${hydra.help.header}
      == Configuration groups ==
      Compose your configuration from those groups (group=option)

      $APP_CONFIG_GROUPS

      == Config ==
      Override anything in the config (foo.bar=value)

      $CONFIG

      ${hydra.help.footer}

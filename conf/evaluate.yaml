# python evaluate.py [baseline=<artefact.pt>] [policy=<artefact.pt>] [backend=sim|px4] [grid.speeds=[2,4]] ...
# The paper's Table II grid on a backend (DESIGN.md §7). Outputs go to Hydra's run dir.
defaults:
  - vehicle: sih_quadx    # the airframe the backend flies (and the model of default gains)
  - backend: sim          # conf/backend/<name>.yaml, instantiated via its _target_
  - _self_

baseline: null            # artefact file; null: the default gains of gains.py
policy_artefact: null     # artefact file (command line: policy=<file>); null: the default gains
dt: 0.005                 # s, control period of default-gain stand-ins (an artefact brings its own)

grid:
  speeds: [2.0, 3.0, 4.0]       # m/s, mean speed of the reference
  wind_levels: [0, 1, 2]        # metatune_torch.evaluation.grid.WIND_LEVELS
  kinds: [circle_2d, circle_3d, figure8]
  seeds: 3                      # a count n (seeds 0..n-1) or a list of seeds
  duration: 10.0                # s per flight
  cells_per_batch: 9            # cells per batched Backend.fly call (the bar advances per batch;
                                # larger is faster: a batch costs about one flight on CPU)

noise:                          # sensor noise std (tasks.SensorNoise)
  pos: 0.005                    # m
  att: 0.002                    # rad
  rate: 0.01                    # rad/s

threads: 1                      # torch.set_num_threads: tiny ops are slower with more
progress: true                  # tqdm bar over grid cells (stderr)
plots: true                     # error_<kind>.png

hydra:
  job_logging:
    handlers:
      console:
        stream: ext://sys.stderr  # stdout carries only the final result line

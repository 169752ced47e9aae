# python evaluate.py [baseline=<artefact.pt>] [policy=<artefact.pt>] [backend=sim|px4] [grid.speeds=[2,4]] ...
# The paper's Table II grid on a backend (DESIGN.md §7). Outputs go to Hydra's run dir.
# Exit: 0 done; 2 a bad value or artefact (one line naming it, nothing flown); 1 the grid stopped
# early or a method flew no flight ok (report written); 130 Ctrl-C. With -m every job runs, then one
# summary line names the failed ones (exit: their code, 1 if they differ).
defaults:
  - vehicle: sih_quadx    # the airframe the backend flies (and the model of default gains)
  - backend: sim          # conf/backend/<name>.yaml, instantiated via its _target_
  - _self_

baseline: null            # artefact file; null: the default gains of gains.py
policy_artefact: null     # artefact file (command line: policy=<file>); null: the default gains
dt: 0.005                 # s, control period of default-gain stand-ins (an artefact brings its own)

grid:                           # every value is checked before anything flies (exit 2, one line)
  speeds: [2.0, 3.0, 4.0]       # m/s, mean speed of the reference, in (0, 50] and one the vehicle
                                # can fly on every kind at some size (its drag: SIH quad-X ~15 m/s)
  wind_levels: [0, 1, 2]        # metatune_torch.evaluation.grid.WIND_LEVELS
  kinds: [circle_2d, circle_3d, figure8]   # of tasks.KINDS (also double_eight, min_snap)
  seeds: 3                      # a count n in [1, 1000] (seeds 0..n-1) or a list of distinct seeds >= 0
  duration: 10.0                # s per flight, in (0, 600]
  cells_per_batch: 9            # cells per batched Backend.fly call (the bar advances per batch;
                                # larger is faster: a batch costs about one flight on CPU; a batch
                                # may take half the machine's memory, ~3 KB per flight and tick)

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
  hydra_logging:                  # Hydra's own lines and a multirun's summary line, after the jobs
    formatters:
      simple:
        format: '[%(asctime)s][%(name)s][%(levelname)s] - %(message)s'   # as the jobs' lines
    handlers:
      console:
        stream: ext://sys.stderr

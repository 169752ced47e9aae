# the MetaTune policy (policy.GainPolicy): one hidden layer of 128 ReLU units, 20 Hz
hidden: 128
period_steps: 10       # control steps per policy update (10 x 5 ms = 20 Hz)
init_scale: 0.01       # output-layer weight scale at start (policy starts at the default gains)
rate_limit: 0.05       # largest change of a gain per update, fraction of its bound span (0 = none)
init_from: null        # an adj_fixed artefact whose gains the policy starts from (null: gains.DEFAULT_GAINS)

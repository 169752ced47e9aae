# the task distribution of the PX4 presets (experiment=px4 / px4_fixed): quick's kinds, speeds
# and flights, with the evaluation grid's wind and references.
# Wind: one strength a ~ U[0, 1] per task scales all of grid level 2's magnitudes together
# (coupled_wind; a = 0, 1/2, 1 are levels 0, 1, 2): 2 N constant force, 0.04 N m torque, two
# 1-cos gusts of up to 2 N / 0.04 N m, turbulence 0.4 N / 0.008 N m. quick's wind stops at a
# 1 N gust and has no turbulence, and the policy trained on it ran the rotors into their limit
# in level-2 gusts on PX4 SITL (thrust at its cap 37 % of a 4 m/s circle).
# References: sized as the grid sizes them (evaluation.grid.GRID_REACH: <= 90 % of 4 T_max and
# <= 55 deg with 4 N of wind in reserve); the nominal sizes ask more than the rotors give at 4 m/s.
defaults:
  - quick
  - _self_
force: 2.0             # N
torque: 0.04           # N m
gusts: 2
gust_force: 2.0        # N, peak (each gust u x peak, u in [1/2, 1])
gust_torque: 0.04      # N m
noise_force: 0.4       # N, std per axis
noise_torque: 0.008    # N m
coupled_wind: true
flyable:               # trajectories.reach.ReachLimits
  thrust_fraction: 0.9
  tilt_max_deg: 55.0
  wind_force: 4.0      # N: grid level 2's 2 N constant + its strongest 2 N gust

# the task distribution of `make train` (experiment=quick / quick_fixed): the default one
# (domain randomisation on) with the evaluation grid's speed range and shorter flights
defaults:
  - default
  - _self_
kinds: [circle_2d, circle_3d, figure8, min_snap]
duration: 4.0          # s; the policy reads no clock, so 10 s evaluation flights are not extrapolation

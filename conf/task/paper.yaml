# the task distribution of experiment=paper / paper_fixed: the default one with domain
# randomisation, flights long enough for the ESO's transients to settle
defaults:
  - default
  - _self_
kinds: [circle_2d, circle_3d, figure8, double_eight, min_snap]
duration: 5.0

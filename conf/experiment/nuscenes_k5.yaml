# @package _global_
# nuScenes with a 5-mode model for K = 5 (the paper treats five candidates as the core nuScenes
# task), beside `+experiment=nuscenes`, whose K = 5 numbers are the 5 most probable modes of a
# 10-mode model. Not in the paper's code paths: which of the two its K = 5 rows used is unstated.
#   python -m mfp.run +experiment=nuscenes_k5 data.root=/data/nuscenes
defaults:
  - nuscenes
  - _self_

data:
  ks: [5]
  num_modes: 5
  main_metric: val/minADE_5

run_name: nuscenes_k5
tags: [table1, nuscenes, k5_model, not_in_paper]

# @package _global_
# The synthetic scenes at the nuScenes timing: 2 Hz, 4 past + current, 12 future, K = 5 and 10,
# nuScenes metric convention (independent minima, miss when the max error >= 2 m).
data:
  source:
    preset: nuscenes
  convention: nuscenes
  ks: [5, 10]
  num_modes: 10
  main_metric: val/minFDE_10
model:
  net:
    patch_len: 2
    patch_stride: 1

run_name: synthetic_nuscenes
tags: [table1, synthetic, nuscenes_timing]

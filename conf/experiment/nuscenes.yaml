# @package _global_
# Table 1, nuScenes column: 2 Hz, 4 past + current, 12 future, K = 5 and 10, nuScenes metrics
# (independent minima, miss when the max pointwise error >= 2 m).
#   python -m mfp.run +experiment=nuscenes data.root=/data/nuscenes
defaults:
  - override /data: nuscenes

model:
  net:
    patch_len: 2
    patch_stride: 1

run_name: nuscenes
tags: [table1, nuscenes]

# @package _global_
# Table 1, Argoverse 1 column: 10 Hz, 20 observed + 30 future, K = 6, Argoverse metrics
# (minADE of the min-endpoint mode, endpoint miss rate, brier-minFDE).
#   python -m mfp.run +experiment=argoverse data.root=/data/argoverse1
defaults:
  - override /data: argoverse

model:
  net:
    patch_len: 4
    patch_stride: 2

run_name: argoverse
tags: [table1, argoverse]

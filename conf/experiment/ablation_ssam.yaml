# @package _global_
# Table 4, row "w/o SSAM": the spatial (mode-query) attention is plain dense softmax attention.
model:
  net:
    spatial_attention: dense

run_name: ablation_ssam
tags: [table4, ablation_ssam, w/o SSAM]

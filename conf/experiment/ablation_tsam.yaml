# @package _global_
# Table 4, row "w/o TSAM": temporal attention is plain dense softmax attention.
model:
  net:
    temporal_attention: dense

run_name: ablation_tsam
tags: [table4, ablation_tsam, w/o TSAM]

# @package _global_
# Table 5, row "dense": temporal and spatial attention both use dense softmax attention
# (the full model's selective attention mixes the two with a pairwise gate).
defaults:
  - override /model/attention: dense

run_name: attention_dense
tags: [table5, attention_dense]

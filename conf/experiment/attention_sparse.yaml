# @package _global_
# Table 5, row "sparse": temporal and spatial attention both use sparse ReLU^2 attention
# (the full model's selective attention mixes the two with a pairwise gate).
defaults:
  - override /model/attention: sparse

run_name: attention_sparse
tags: [table5, attention_sparse]

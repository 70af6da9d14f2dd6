# @package _global_
# Table 5, row "weighted": temporal and spatial attention both use AST-style learnable scalar mix of dense and sparse
# (the full model's selective attention mixes the two with a pairwise gate).
defaults:
  - override /model/attention: weighted

run_name: attention_weighted
tags: [table5, attention_weighted]

# @package _global_
# Table 4, row "w/o frequency filter": the MoE filter is replaced by the identity on the same
# MLP embedding.
defaults:
  - override /model/filter: none

run_name: ablation_filter
tags: [table4, ablation_filter, w/o frequency filter]

# @package _global_
# Table 4, row "w/o patch loss": gamma = 0 (the patch term is still computed and logged).
defaults:
  - override /model/loss: no_patch

run_name: ablation_patch_loss
tags: [table4, ablation_patch_loss, w/o patch loss]

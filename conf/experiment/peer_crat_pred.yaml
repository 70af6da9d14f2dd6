# @package _global_
# CRAT-Pred (Schmidt et al. 2022), the fastest map-free peer, rebuilt from its published
# architecture (515K parameters): `python -m mfp.run task=bench bench.compare=[peer_crat_pred]`
# times it beside mfp in one process, so the ratio is measured on the user's own machine.
defaults:
  - override /model: crat_pred

run_name: peer_crat_pred
tags: [peer, crat_pred]

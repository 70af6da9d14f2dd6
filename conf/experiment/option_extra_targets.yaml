# @package _global_
# Not in the paper: up to two fully observed neighbours per training scene that move at least
# 5 m over the future become extra targets (the scene re-centred on each, mfp/data/targets.py;
# parked neighbours would otherwise be half of them); val and test still score the official
# target only. A training epoch then costs up to 3x one without them. An av1_real option
# measured over 3 seeds in experiments/RESULTS.md (`bash experiments/reproduce.sh av1_options`):
#   python -m mfp.run "+experiment=[av1_real_quick,option_extra_targets]"
defaults:
  - /data/extra_targets: all

data:
  extra_targets:
    max_per_scene: 2
    min_travel: 5.0

run_name: option_extra_targets
tags: [option_extra_targets, not_in_paper]

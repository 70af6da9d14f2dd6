# @package _global_
# Not in the paper: half the training scenes mirrored in the target frame (y -> -y for every
# agent, mfp/data/augment.py). An av1_real option measured over 3 seeds in
# experiments/RESULTS.md (`bash experiments/reproduce.sh av1_options`):
#   python -m mfp.run "+experiment=[av1_real_quick,option_mirror]"
data:
  augment_mirror: 0.5

run_name: option_mirror
tags: [option_mirror, not_in_paper]

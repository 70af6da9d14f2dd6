# @package _global_
# Not in the paper: the mode-score target mixed with the uniform distribution,
# (1 - 0.1) one-hot + 0.1 / K (mfp/losses.py). An av1_real option measured over 3 seeds in
# experiments/RESULTS.md (`bash experiments/reproduce.sh av1_options`):
#   python -m mfp.run "+experiment=[av1_real_quick,option_label_smoothing]"
model:
  loss:
    label_smoothing: 0.1

run_name: option_label_smoothing
tags: [option_label_smoothing, not_in_paper]

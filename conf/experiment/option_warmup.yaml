# @package _global_
# A longer learning-rate warm-up: 20 % of the steps instead of 5 % (mfp/lit.py's linear warm-up,
# then cosine decay). An av1_real option measured over 3 seeds in experiments/RESULTS.md
# (`bash experiments/reproduce.sh av1_options`):
#   python -m mfp.run "+experiment=[av1_real_quick,option_warmup]"
model:
  warmup_ratio: 0.2

run_name: option_warmup
tags: [option_warmup, not_in_paper]

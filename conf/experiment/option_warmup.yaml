# @package _global_
# A longer learning-rate warm-up: 20 % of the steps instead of 5 % (mfp/lit.py's linear warm-up,
# then cosine decay). Measured over 3 seeds on av1_real at the quick budget (experiments/RESULTS.md)
# and now part of the av1_real recipe, where this overlay changes nothing; on the other data
# settings (default 5 %) it is still an option:
#   python -m mfp.run "+experiment=[full,option_warmup]"
model:
  warmup_ratio: 0.2

run_name: option_warmup
tags: [option_warmup, not_in_paper]

# @package _global_
# Not in the paper: an exponential moving average of the weights (conf/callbacks/ema) is what
# validation, the checkpoints and the final test use. One of the av1_real options measured
# over 3 seeds in experiments/RESULTS.md (`bash experiments/reproduce.sh av1_options`):
#   python -m mfp.run "+experiment=[av1_real_quick,option_ema]"
defaults:
  - /callbacks/ema: default

# ~500-step memory: about 3 of av1_real's epochs (163 batches of 16)
callbacks:
  ema:
    decay: 0.998

run_name: option_ema
tags: [option_ema, not_in_paper]

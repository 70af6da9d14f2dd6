# @package _global_
# The ~2-minute smoke version of `+experiment=av1_real`: the same data, model and options, 4
# epochs (a check that the recipe runs and learns, not a result to report). Tables 4 and 5 on
# av1_real use it with each row's overlay (experiments/reproduce.sh av1_tables).
#   python -m mfp.run +experiment=av1_real_quick
defaults:
  - av1_real
  - _self_

trainer:
  max_epochs: 4

run_name: av1_real_quick
tags: [av1_real, real_data, quick]

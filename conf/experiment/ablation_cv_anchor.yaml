# @package _global_
# Not in the paper: every other config predicts each mode as an offset from the target's
# constant-velocity extrapolation (`model.net.cv_anchor=true`, mfp/model/network.py). This row
# predicts absolute positions, as the paper's decoder is written, to measure what the anchor does.
# Combine with a data set, e.g. on the real Argoverse 1 subset over 3 seeds:
#   python -m mfp.run -m +experiment=av1_real_quick seed=1,2,3                         (on)
#   python -m mfp.run -m "+experiment=[av1_real_quick,ablation_cv_anchor]" seed=1,2,3   (off)
model:
  net:
    cv_anchor: false

run_name: ablation_cv_anchor
tags: [ablation_cv_anchor, not_in_paper]

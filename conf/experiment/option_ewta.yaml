# @package _global_
# Not in the paper: evolving winner-takes-all (Makansi et al., CVPR 2019). L_reg is the mean
# term of the k modes closest to the ground truth, k falling from K to 1 over the first 30 % of
# the optimizer steps (mfp/losses.py), so every mode trains on every scene before the modes
# specialise, instead of a mode that wins few scenes early staying a fixed offset from the
# constant-velocity anchor. An av1_real option measured over seeds in experiments/RESULTS.md:
#   python -m mfp.run "+experiment=[av1_real,option_ewta]"
model:
  loss:
    ewta_fraction: 0.3

run_name: option_ewta
tags: [option_ewta, not_in_paper]

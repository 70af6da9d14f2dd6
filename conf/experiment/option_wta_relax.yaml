# @package _global_
# Not in the paper: relaxed winner-takes-all (Rupprecht et al., ICCV 2017). L_reg is
# (1 - 0.05) times the winning mode's term plus 0.05 times the other modes' mean term
# (mfp/losses.py), so a mode that wins few scenes still learns from every scene instead of
# staying a fixed offset from the constant-velocity anchor. An av1_real option measured over
# 3 seeds in experiments/RESULTS.md:
#   python -m mfp.run "+experiment=[av1_real,option_wta_relax]"
model:
  loss:
    wta_relax: 0.05

run_name: option_wta_relax
tags: [option_wta_relax, not_in_paper]

# @package _global_
# Not in the paper: the history features divided by fixed scales before the embedding MLP
# (x, y by 20 m, vx, vy by 5 m/s: about the spread of Argoverse 1 neighbours' positions and
# targets' speeds), so the first layer sees inputs of order one. An av1_real option measured over
# 3 seeds in experiments/RESULTS.md (`bash experiments/reproduce.sh av1_options`):
#   python -m mfp.run "+experiment=[av1_real_quick,option_input_scale]"
model:
  net:
    input_scale: [20.0, 20.0, 5.0, 5.0]

run_name: option_input_scale
tags: [option_input_scale, not_in_paper]

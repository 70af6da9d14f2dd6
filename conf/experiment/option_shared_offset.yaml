# @package _global_
# Not in the paper: a trajectory offset regressed from the target's node and added to every
# mode (mfp/model/network.py, `shared_offset`), so a mode that winner-takes-all rarely trains
# still moves with the scene. An av1_real option measured over 3 seeds in experiments/RESULTS.md:
#   python -m mfp.run "+experiment=[av1_real,option_shared_offset]"
model:
  net:
    shared_offset: true

run_name: option_shared_offset
tags: [option_shared_offset, not_in_paper]

# @package _global_
# ETH/UCY pedestrians, one Social-GAN leave-one-out fold (data.fold: eth | hotel | univ | zara1 |
# zara2), best-of-20 ADE/FDE in metres as the literature reports them:
#   python -m mfp.run -m +experiment=ethucy data.fold=eth,hotel,univ,zara1,zara2
# 2.5 Hz, 8 observed + 12 future steps. Scenes are rotated at random while training (every
# published ETH/UCY model augments this way; pedestrians have no preferred direction).
# The modes' offsets from the constant-velocity anchor scale with the pedestrian's speed
# (model.net.offset_speed_floor, m/s): each fold tests on a scene the model never saw, and the
# held-out walkers are often faster than the training folds' (ETH's most of all), so offsets in
# metres learnt on slower walkers would be too narrow for them (measured in RESULTS.md).
# A peak learning rate of 5e-4: at the default 2e-3 the best-of-20 on a held-out scene varies
# by up to 2x between seeds (ETH: 0.46-0.93 ADE over seeds 1-3 with 2 x 80 batches).
defaults:
  - override /data: ethucy

data:
  root: ${oc.env:MFP_ETHUCY,../shared/data/eth_ucy_sgan_splits}
  augment_rotation: true
model:
  lr: 5.0e-4
  net:
    patch_len: 2         # 0.8 s trend windows over the 3.2 s history
    patch_stride: 1
    offset_speed_floor: 0.5

run_name: ethucy
tags: [ethucy, real_data, best_of_20]

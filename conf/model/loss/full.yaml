# @package model.loss
# alpha * L_reg + beta * L_cls + gamma * L_patch (paper eq. for the total loss).
_target_: mfp.losses.TrajectoryLoss
alpha: 1.0
beta: 1.0
gamma: 1.0
reg_type: smooth_l1
vel_weight: 1.0
wta_relax: 0.0         # relaxed winner-takes-all: the other modes' mean L_reg weighs eps, the winner 1 - eps (mfp/losses.py); not in the paper
ewta_fraction: 0.0     # evolving winner-takes-all: L_reg on the k closest modes, k from K down to 1 over this fraction of training (mfp/losses.py); not in the paper
label_smoothing: 0.0    # mode-score target (1 - eps) one-hot + eps / K (mfp/losses.py); not in the paper
patch_len: null        # null: Fourier-adaptive patch length from the ground truth
patch_stride: null
scale: auto            # per-axis scale of the patch loss: auto = std of the training futures

# CRAT-Pred, the map-free peer, rebuilt from its published architecture (mfp/model/peers.py):
# timed beside mfp with `task=bench bench.compare=[peer_crat_pred]`. It trains through mfp's
# losses like any network here (not its own two-stage schedule). T_f, K and dt come from the data.
defaults:
  - loss: full
  - _self_

_target_: mfp.lit.TrajectoryLitModule
net:
  _target_: mfp.model.peers.CratPred
  hidden: 128            # the published latent size
  heads: 4
  graph_layers: 2        # crystal graph convolutions

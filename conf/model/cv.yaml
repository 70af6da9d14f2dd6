# Constant-velocity baseline: no parameters, so train/eval only evaluate it.
# spread > 0 gives K speed-scaled variants (e.g. 0.2 -> speeds from 0.8x to 1.2x).
defaults:
  - loss: full
  - _self_

_target_: mfp.lit.TrajectoryLitModule
net:
  _target_: mfp.model.baselines.ConstantVelocity
  spread: 0.0
  window: 5             # mean velocity of the last 5 observed steps (the usual Argoverse CV baseline)
group_metrics: true

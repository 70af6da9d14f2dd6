# @package model.loss
# w/o patch-level structural loss (Table 4): gamma = 0, the term is still logged.
defaults:
  - full
  - _self_
gamma: 0.0

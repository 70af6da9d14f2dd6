# @package _global_
# Constant-velocity baseline (no parameters): evaluated, never trained; sits beside every table.
defaults:
  - override /model: cv

run_name: baseline_cv
tags: [baseline, constant_velocity]

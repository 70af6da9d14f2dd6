# @package _global_
# Table 4, row "w/o temporal trends": the trend-patch branch of the temporal encoder is dropped.
model:
  net:
    trend: false

run_name: ablation_trend
tags: [table4, ablation_trend, w/o temporal trends]

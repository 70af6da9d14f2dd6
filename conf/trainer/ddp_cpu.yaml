# Two CPU processes with the gloo backend: checks distributed code paths without a GPU.
defaults:
  - default
strategy: ddp_spawn
accelerator: cpu
devices: 2
# the data module splits batches across ranks itself (size-bucketed batch sampler)
use_distributed_sampler: false

# Multi-GPU data parallel. Batch size is per device (data.batch_size).
defaults:
  - default
strategy: ddp
accelerator: gpu
devices: 4
num_nodes: 1
sync_batchnorm: true
# the data module splits batches across ranks itself (size-bucketed batch sampler)
use_distributed_sampler: false

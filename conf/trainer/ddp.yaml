# Multi-GPU data parallel, one process per device (Lightning's subprocess launcher; on SLURM or
# torchrun the scheduler starts the processes). Batch size is per device (data.batch_size).
defaults:
  - default
strategy: ddp
accelerator: gpu
devices: 4
num_nodes: 1
sync_batchnorm: true

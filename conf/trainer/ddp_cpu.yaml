# Two CPU processes with the gloo backend: the distributed code paths of trainer=ddp without a
# GPU, through the same launcher (the launching process is rank 0 and starts the others).
# Several "nodes" on one machine: trainer.devices=1 trainer.num_nodes=2 with MASTER_ADDR,
# MASTER_PORT and NODE_RANK set in each process's environment, as SLURM or torchrun would.
defaults:
  - default
strategy: ddp
accelerator: cpu
devices: 2
num_nodes: 1

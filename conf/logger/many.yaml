# CSV (always readable), TensorBoard and wandb (offline) together.
defaults:
  - csv
  - tensorboard
  - wandb

# @package _global_
# A small Optuna search: `python -m mfp.run -m hparams_search=optuna`.
defaults:
  - override /hydra/sweeper: optuna

optimized_metric: ${data.main_metric}

hydra:
  mode: MULTIRUN
  sweeper:
    _target_: hydra_plugins.hydra_optuna_sweeper.optuna_sweeper.OptunaSweeper
    storage: null
    study_name: mfp
    n_jobs: 1
    direction: minimize
    n_trials: 10
    sampler:
      _target_: optuna.samplers.TPESampler
      seed: 1234
      n_startup_trials: 5
    params:
      model.lr: interval(3e-4, 5e-3)
      model.net.hidden: choice(32, 64, 96)
      model.net.dropout: interval(0.0, 0.2)
      model.loss.gamma: choice(0.0, 0.5, 1.0, 2.0)

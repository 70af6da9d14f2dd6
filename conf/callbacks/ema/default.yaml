# @package callbacks.ema
# Exponential moving average of the weights (Lightning's EMAWeightAveraging): validation, the
# checkpoints' state_dict (so eval, predict, export and mfp.Predictor) and the final test use
# the averaged weights; the raw ones travel in the checkpoint as `current_model_state`, so a
# resumed run continues both. Not in the paper.
#   python -m mfp.run +experiment=av1_real +callbacks/ema=default callbacks.ema.decay=0.995
_target_: lightning.pytorch.callbacks.EMAWeightAveraging
decay: 0.99                   # ~100-step memory (option_ema sets 0.998 for av1_real's 163 steps per epoch)
update_every_n_steps: 1
update_starting_at_step: null # null: from the first step (the first update copies the weights)

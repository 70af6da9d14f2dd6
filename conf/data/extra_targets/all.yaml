# @package data.extra_targets
# Every sufficiently observed neighbour of a training scene is also a target: the scene is
# re-centred and re-rotated on it with the reader's frame and neighbour rules, and the loss sees
# its future (mfp/data/targets.py). Training batches only; val/test score the official target.
#   python -m mfp.run +experiment=av1_real +data/extra_targets=all
#   python -m mfp.run +experiment=av1_real +data/extra_targets=all data.extra_targets.max_per_scene=4
_target_: mfp.data.targets.TargetExpansion
min_hist: null         # observed history steps a new target needs (null: all T_h)
full_future: true      # every future step valid (false: the last one suffices)
max_per_scene: null    # a random subset of at most this many per scene and batch (null: all)
agent_types: null      # e.g. [vehicle, ego] (names of mfp.data.batch.AGENT_TYPES; null: any)
min_travel: null       # metres from the current to the last future position (null: any; parked cars pass)

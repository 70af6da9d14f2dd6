#!/usr/bin/env bash
# The reproduction runs behind experiments/RESULTS.md, one section per data setting.
#
#   bash experiments/reproduce.sh synthetic   # Tables 4 + 5 + CV on the synthetic default, 3 seeds
#   bash experiments/reproduce.sh av1_real    # the real Argoverse 1 subset: the recipe (3 seeds) and CV
#   bash experiments/reproduce.sh av1_tables  # Tables 4 + 5 on av1_real at the quick budget, 3 seeds
#                                             # (EPOCHS_AV1=24: at the recipe's budget, ~1.7 h)
#   bash experiments/reproduce.sh av1_options # the recipe's options (EMA, mirror, ...) at the same budget, 3 seeds
#                                             # (EPOCHS_AV1=24: at the recipe's budget)
#   bash experiments/reproduce.sh av1_long    # the av1_real full model with a 4x budget (mfp_long)
#   bash experiments/reproduce.sh ethucy      # ETH/UCY, five leave-one-out folds, best-of-20
#   bash experiments/reproduce.sh corruption  # full model vs ablation_filter (and CV) under outliers
#   bash experiments/reproduce.sh bench       # Table 3: latency of the trained av1_real model
#   bash experiments/reproduce.sh figures     # task=plot of the av1_real model (README figure)
#   bash experiments/reproduce.sh results     # experiments/RESULTS.md + README section from the runs
#
# Every run writes to logs/repro/<section>/ (REPRO_LOGS overrides); `results` reads only those
# folders, so older runs elsewhere in logs/ never leak into the tables. EPOCHS_SYNTHETIC,
# EPOCHS_AV1, EPOCHS_AV1_LONG, EPOCHS_ETH, ETH_BATCHES and ETH_NEIGHBORS set the training budget
# (stated in RESULTS.md's budget table from the runs themselves); SEEDS the seeds.
set -euo pipefail
cd "$(dirname "$0")/.."
LOGS=${REPRO_LOGS:-logs/repro}
PY=${PYTHON:-$([ -x .venv/bin/python ] && echo .venv/bin/python || echo python)}  # make install's venv when there is one
SEEDS=${SEEDS:-1,2,3}
# (option_warmup is not among them: the recipe has its 20 % warm-up)
OPTIONS="option_ema,option_mirror,option_extra_targets,option_label_smoothing,option_input_scale,option_shared_offset,option_wta_relax,option_ewta"
ROWS="full,ablation_filter,ablation_trend,ablation_tsam,ablation_ssam,ablation_patch_loss,attention_dense,attention_sparse,attention_weighted"
FOLDS="eth,hotel,univ,zara1,zara2"
AV1=${MFP_AV1_REAL:-../shared/data/argoverse1_dev/argoverse1_dev.tar.xz}
ETH=${MFP_ETHUCY:-../shared/data/eth_ucy_sgan_splits}

# one multirun of the overlays in $1 (comma-separated), each on the quick av1_real recipe, seeds
# SEEDS, two jobs at a time with one thread each (Hydra's joblib launcher), into av1_tables/;
# EPOCHS_AV1 overrides the quick recipe's epochs
quick_av1_sweep() {
  local sweep
  sweep=$(for r in ${1//,/ }; do printf '[av1_real_quick,%s],' "$r"; done)
  OMP_NUM_THREADS=1 $PY -m mfp.run -m "+experiment=${sweep%,}" \
    data=av1_real data.root="$AV1" seed="$SEEDS" ${EPOCHS_AV1:+trainer.max_epochs=$EPOCHS_AV1} \
    hydra/launcher=joblib hydra.launcher.n_jobs=2 paths.log_dir="$LOGS/av1_tables" || true
}

case "${1:-}" in
  synthetic)
    # seed-major order: every row has one seed before any row has two
    for s in ${SEEDS//,/ }; do
      $PY -m mfp.run -m "+experiment=$ROWS" seed="$s" trainer.max_epochs="${EPOCHS_SYNTHETIC:-2}" \
        paths.log_dir="$LOGS/synthetic" || true
    done
    $PY -m mfp.run +experiment=baseline_cv paths.log_dir="$LOGS/synthetic"
    ;;
  av1_real)
    # the recipe (+experiment=av1_real), one seed after the other so each run has both cores and
    # its wall time is the recipe's budget, then the constant-velocity baseline
    for s in ${SEEDS//,/ }; do
      $PY -m mfp.run +experiment=av1_real data.root="$AV1" seed="$s" paths.log_dir="$LOGS/av1_real" || true
    done
    $PY -m mfp.run data=av1_real data.root="$AV1" +experiment=baseline_cv paths.log_dir="$LOGS/av1_real"
    ;;
  av1_tables)
    # every Table 4 and Table 5 row (and the cv_anchor row) with the recipe's data and options at
    # the quick budget (+experiment=av1_real_quick)
    quick_av1_sweep "$ROWS,ablation_cv_anchor"
    ;;
  av1_options)
    # each training option of the recipe (conf/experiment/option_*.yaml) at the same budget; the
    # baseline is av1_tables' full-model row (`mfp`)
    quick_av1_sweep "$OPTIONS"
    ;;
  av1_long)
    # how far the full model gets with more budget than the 20-CPU-minute comparison
    $PY -m mfp.run data=av1_real data.root="$AV1" +experiment=full run_name=mfp_long seed=1 \
      trainer.max_epochs="${EPOCHS_AV1_LONG:-16}" paths.log_dir="$LOGS/av1_real"
    ;;
  ethucy)
    # budget: EPOCHS_ETH epochs of ETH_BATCHES random batches of 64 (a fold trains on ~30k
    # windows), each target with its ETH_NEIGHBORS nearest pedestrians (the experiment's default
    # is 64; crowded UNIV frames cost ~3x more per step with it)
    # (seed-major, two jobs at a time with one thread each: every fold has seed 1 before any
    # has seed 2)
    OMP_NUM_THREADS=1 $PY -m mfp.run -m +experiment=ethucy data.root="$ETH" seed="$SEEDS" \
      data.fold="$FOLDS" trainer.max_epochs="${EPOCHS_ETH:-6}" \
      +trainer.limit_train_batches="${ETH_BATCHES:-80}" \
      data.source.max_neighbors="${ETH_NEIGHBORS:-16}" hydra/launcher=joblib hydra.launcher.n_jobs=2 \
      paths.log_dir="$LOGS/ethucy" || true
    $PY -m mfp.run -m data=ethucy data.root="$ETH" data.fold="$FOLDS" +experiment=baseline_cv \
      data.source.max_neighbors="${ETH_NEIGHBORS:-16}" paths.log_dir="$LOGS/ethucy"
    ;;
  corruption)
    # every trained seed of the full model and of ablation_filter, evaluated with outliers / noise
    # injected into the observed histories (eval.corruption; futures are left untouched)
    RATES=${RATES:-0,0.05,0.1,0.2,0.3}
    NOISE=${NOISE:-0.1,0.3}
    for m in "$LOGS"/synthetic/train/multiruns/*/*/metrics.json; do
      read -r name seed ckpt < <($PY -c 'import json, sys; m = json.load(open(sys.argv[1]))
print(m["run_name"], m["seed"], m.get("best_checkpoint") or "-")' "$m")
      case "$name" in mfp) exp=full ;; ablation_filter) exp=ablation_filter ;; *) continue ;; esac
      case ",$SEEDS," in *",$seed,"*) ;; *) continue ;; esac   # SEEDS=3: only the runs of seed 3
      [ "$ckpt" = "-" ] && continue
      common=(task=eval "+experiment=$exp" seed="$seed" ckpt_path="$ckpt" 'tags=[corruption_study]'
              paths.log_dir="$LOGS/corruption")
      $PY -m mfp.run -m "${common[@]}" eval.corruption.outlier_rate="$RATES" || true
      $PY -m mfp.run -m "${common[@]}" eval.corruption.noise_std="$NOISE" || true
    done
    if [ -z "${SKIP_CV:-}" ]; then  # CV has no seed dependence: once is enough
      common=(task=eval +experiment=baseline_cv 'tags=[corruption_study]' paths.log_dir="$LOGS/corruption")
      $PY -m mfp.run -m "${common[@]}" eval.corruption.outlier_rate="$RATES"
      $PY -m mfp.run -m "${common[@]}" eval.corruption.noise_std="$NOISE"
    fi
    ;;
  bench|figures)
    # the trained av1_real recipe (the first finished seed of the av1_real section)
    ckpt=$($PY -c 'import glob, json, sys
for f in sorted(glob.glob(sys.argv[1] + "/av1_real/train/**/metrics.json", recursive=True)):
    m = json.load(open(f))
    if m["run_name"] == "av1_real" and m.get("status") == "ok" and m.get("best_checkpoint"):
        print(m["best_checkpoint"]); break' "$LOGS")
    [ -n "$ckpt" ] || { echo "no finished av1_real recipe run under $LOGS; run the av1_real section first" >&2; exit 1; }
    if [ "$1" = bench ]; then
      # run it on an idle machine, 2 threads: one task=bench per backend (BENCH_BACKENDS), each
      # in its own process and beside eager, so one row of Table 3 per backend. The first also
      # times eager under bf16 autocast (and its accuracy), the three other attention mechanisms
      # (random weights; only their speed counts), training throughput and the agent sweep.
      first=1
      for backend in ${BENCH_BACKENDS:-aoti compile onnxruntime}; do
        extras=()
        if [ "$first" = 1 ]; then
          extras=(bench.bf16=true bench.train=true 'bench.sweep_agents=[10,25,50,100,200,300]'
                  '+bench.variants={dense: {temporal_attention: dense, spatial_attention: dense}, sparse: {temporal_attention: sparse, spatial_attention: sparse}, weighted: {temporal_attention: weighted, spatial_attention: weighted}}')
        fi
        first=0
        # CRAT-Pred (rebuilt, mfp/model/peers.py) in every run: the ratio to the fastest
        # map-free peer is measured in the same process as each backend
        $PY -m mfp.run task=bench data=av1_real data.root="$AV1" ckpt_path="$ckpt" run_name=av1_real \
          bench.backend="$backend" 'bench.batch_sizes=[1,32,64]' 'bench.compare=[peer_crat_pred]' "${extras[@]}" \
          paths.log_dir="$LOGS/bench" || true
      done
    else
      $PY -m mfp.run task=plot data=av1_real data.root="$AV1" ckpt_path="$ckpt" \
        plot.num_scenes=4 plot.cols=2 paths.log_dir="$LOGS/figures"
    fi
    ;;
  results)
    $PY experiments/tables.py "$LOGS" --results-md experiments/RESULTS.md \
      --readme README.md --figures docs/figures
    ;;
  *)
    sed -n '2,13p' "$0"; exit 2 ;;
esac

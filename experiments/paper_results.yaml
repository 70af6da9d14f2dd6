# Published numbers of the paper (shared/paper/paper.tex, "MoE-Enhanced Multi-Domain Feature
# Selection and Fusion for Fast Map-Free Trajectory Prediction"), transcribed by hand from the
# LaTeX source. Every value carries the paper.tex line it comes from. experiments/tables.py reads
# this file and prints these numbers beside ours.
#
# Metric names are mapped to mfp's (the names our metrics.json uses, without the `val/` prefix):
#   ADE / minADE_K -> minADE_K      FDE / minFDE_K -> minFDE_K
#   MR / MR_K      -> MR_K          b-minFDE_K / b-FDE_K -> brierFDE_K
# A value the paper leaves out ("/" in its tables) is `null`.
#
# All of these are measured on the REAL data sets (nuScenes prediction challenge, Argoverse 1
# motion forecasting). Numbers measured by mfp on its synthetic scenes are not comparable to them.
#
# Conventions (paper.tex:512-524): minADE_K, minFDE_K over K modes; b-minFDE_K adds (1 - p)^2 of
# the chosen mode to its endpoint error; MR counts a miss when the endpoint is more than 2 m off.
# The paper does not state which evaluator; mfp follows the official ones (conf/data/*.yaml:
# nuScenes counts a miss on the max pointwise error >= 2 m, Argoverse on the best mode's endpoint).
# The paper does not say whether the nuScenes / Argoverse numbers are on the val or test split.

source: shared/paper/paper.tex

datasets:
  nuscenes:
    name: nuScenes
    timing: {hz: 2, observed_s: 2, future_s: 6}   # paper.tex:506-510
    ks: [5, 10]
  argoverse:
    name: Argoverse 1
    timing: {hz: 10, observed_s: 2, future_s: 3}  # paper.tex:501-506
    ks: [6]

# ------------------------------------------------------------------------------------------------
# Table 1 (paper.tex:534-572, label tab:map_free_exp): "Experimental Results on NuScenes and
# Argoverse Datasets (Map-free)". `*` = a map-based method with the map information removed
# (paper.tex:532-533); kept in the method name as the paper prints it.
table1:
  label: tab:map_free_exp
  caption: Experimental Results on NuScenes and Argoverse Datasets (Map-free)
  nuscenes:
    metrics: [minADE_5, minFDE_5, MR_5, minADE_10, minFDE_10, MR_10]
    rows:
      - {method: Agentformer*, pub: ICCV 21', minADE_5: 1.97, minFDE_5: 4.21, MR_5: null, minADE_10: 1.58, minFDE_10: 3.14, MR_10: null}  # paper.tex:549
      - {method: Map-free, pub: TIV 24', minADE_5: 1.70, minFDE_5: 3.67, MR_5: 0.65, minADE_10: 1.30, minFDE_10: 2.58, MR_10: 0.52}  # paper.tex:550
      - {method: Laformer*, pub: CVPR 24', minADE_5: 1.57, minFDE_5: null, MR_5: null, minADE_10: 1.32, minFDE_10: null, MR_10: null}  # paper.tex:551
      - {method: HeteGraph*, pub: ITSC 23', minADE_5: null, minFDE_5: null, MR_5: null, minADE_10: 1.31, minFDE_10: 2.43, MR_10: 0.60}  # paper.tex:552
      - {method: EA-Net, pub: ITS 24', minADE_5: 1.50, minFDE_5: null, MR_5: 0.58, minADE_10: 1.26, minFDE_10: null, MR_10: 0.54}  # paper.tex:553
      - {method: MLB, pub: IoTJ 25', minADE_5: 1.48, minFDE_5: 3.13, MR_5: 0.52, minADE_10: 1.18, minFDE_10: 2.27, MR_10: 0.36}  # paper.tex:554
      - {method: MTR*, pub: NeurIPS 22', minADE_5: 1.39, minFDE_5: 3.01, MR_5: 0.48, minADE_10: 1.13, minFDE_10: 2.27, MR_10: 0.42}  # paper.tex:555
      - {method: Ours (paper), pub: /, ours: true, minADE_5: 1.34, minFDE_5: 2.89, MR_5: 0.51, minADE_10: 1.13, minFDE_10: 2.28, MR_10: 0.39}  # paper.tex:556
  argoverse:
    metrics: [minADE_6, minFDE_6, MR_6]
    rows:
      - {method: mmTrans.*, pub: CVPR 21', minADE_6: 0.83, minFDE_6: 1.42, MR_6: 0.17}  # paper.tex:562
      - {method: STAM-P, pub: IoTJ 24', minADE_6: 0.82, minFDE_6: 1.30, MR_6: 0.15}  # paper.tex:563
      - {method: EBMP*, pub: ITS 23', minADE_6: 0.76, minFDE_6: 1.43, MR_6: null}  # paper.tex:564
      - {method: Crat-Pred, pub: ICRA 22', minADE_6: 0.85, minFDE_6: 1.44, MR_6: 0.17}  # paper.tex:565
      - {method: HSTI, pub: ITS 25', minADE_6: 0.80, minFDE_6: 1.35, MR_6: 0.16}  # paper.tex:566
      - {method: HiVT64*, pub: CVPR 22', minADE_6: 0.77, minFDE_6: 1.25, MR_6: 0.14}  # paper.tex:567
      - {method: MLB, pub: IoTJ 25', minADE_6: 0.77, minFDE_6: 1.25, MR_6: 0.14}  # paper.tex:568
      - {method: Ours (paper), pub: /, ours: true, minADE_6: 0.75, minFDE_6: 1.18, MR_6: 0.12}  # paper.tex:569

# ------------------------------------------------------------------------------------------------
# Table 2 (paper.tex:604-641, label tab:map_based): map-based methods for reference. mfp has no
# map-based model; tables.py does not print this table. The "Ours" rows repeat Table 1's.
table2:
  label: tab:map_based
  caption: Experimental Results on NuScenes and Argoverse Datasets (Map-based)
  nuscenes:
    metrics: [minADE_5, minFDE_5, MR_5, minADE_10, minFDE_10, MR_10]
    rows:
      - {method: Trajectron++, pub: ECCV 20', minADE_5: 1.88, minFDE_5: null, MR_5: 0.70, minADE_10: 1.51, minFDE_10: null, MR_10: 0.57}  # paper.tex:619
      - {method: Autobot, pub: ICLR 22', minADE_5: 1.45, minFDE_5: 2.79, MR_5: 0.53, minADE_10: 1.11, minFDE_10: 1.88, MR_10: 0.30}  # paper.tex:620
      - {method: G2LTraj, pub: arxiv 24', minADE_5: 1.40, minFDE_5: null, MR_5: 0.63, minADE_10: 0.96, minFDE_10: null, MR_10: 0.39}  # paper.tex:621
      - {method: TGD, pub: TIV 24', minADE_5: 1.36, minFDE_5: 2.75, MR_5: null, minADE_10: 1.08, minFDE_10: 1.93, MR_10: null}  # paper.tex:622
      - {method: DSCAM, pub: ITS 24', minADE_5: 1.34, minFDE_5: null, MR_5: 0.45, minADE_10: null, minFDE_10: null, MR_10: null}  # paper.tex:623
      - {method: ContextVAE, pub: RAL 23', minADE_5: 1.59, minFDE_5: 3.28, MR_5: null, minADE_10: null, minFDE_10: null, MR_10: null}  # paper.tex:624
      - {method: LAFormer, pub: CVPR 24', minADE_5: 1.19, minFDE_5: null, MR_5: 0.48, minADE_10: 0.93, minFDE_10: null, MR_10: 0.33}  # paper.tex:625
      - {method: GC-GAT, pub: RAL 25', minADE_5: 1.19, minFDE_5: null, MR_5: 0.52, minADE_10: 1.06, minFDE_10: null, MR_10: 0.49}  # paper.tex:626
      - {method: Ours (paper), pub: /, ours: true, minADE_5: 1.34, minFDE_5: 2.89, MR_5: 0.51, minADE_10: 1.13, minFDE_10: 2.28, MR_10: 0.39}  # paper.tex:627
  argoverse:
    metrics: [minADE_6, minFDE_6, MR_6]
    rows:
      - {method: HGO, pub: RAL 23', minADE_6: 0.78, minFDE_6: 1.45, MR_6: null}  # paper.tex:633
      - {method: I2T, pub: ITS 24', minADE_6: 0.76, minFDE_6: 1.20, MR_6: 0.12}  # paper.tex:634
      - {method: MacFormer, pub: RAL 23', minADE_6: 0.71, minFDE_6: 1.05, MR_6: 0.10}  # paper.tex:635
      - {method: HiVT, pub: CVPR 22', minADE_6: 0.66, minFDE_6: 0.96, MR_6: 0.10}  # paper.tex:636
      - {method: LAFormer, pub: CVPR 24', minADE_6: 0.64, minFDE_6: 0.92, MR_6: 0.08}  # paper.tex:637
      - {method: Ours (paper), pub: /, ours: true, minADE_6: 0.75, minFDE_6: 1.18, MR_6: 0.12}  # paper.tex:638

# ------------------------------------------------------------------------------------------------
# Table 3 (paper.tex:689-705, label tab:eff_comparison): "Comparison of Model Efficiency".
# Inference time in ms; minFDE_6 is Argoverse's (the values repeat Table 1's Argoverse column;
# HIVT is the map-based 0.96 of Table 2). The paper gives no hardware, batch size or timing
# protocol, and no parameter counts for any method (parameters: null throughout).
# paper.tex:678-679 says 8 ms is "70% faster" than MLB's 27 ms (i.e. 70% less time: 8/27 = 0.30).
table3:
  label: tab:eff_comparison
  caption: Comparison of Model Efficiency
  dataset: argoverse
  metrics: [inference_ms, minFDE_6]
  rows:
    - {method: HIVT, category: map-based, inference_ms: 65, minFDE_6: 0.96, parameters: null}  # paper.tex:697
    - {method: HSTI, category: map-free, inference_ms: 10, minFDE_6: 1.35, parameters: null}  # paper.tex:698
    - {method: HIVT*, category: map-free, inference_ms: 35, minFDE_6: 1.25, parameters: null}  # paper.tex:699
    - {method: CRAT-Pred, category: map-free, inference_ms: 178, minFDE_6: 1.44, parameters: null}  # paper.tex:700
    - {method: MLB, category: map-free, inference_ms: 27, minFDE_6: 1.25, parameters: null}  # paper.tex:701
    - {method: Ours (paper), category: map-free, ours: true, inference_ms: 8, minFDE_6: 1.18, parameters: null}  # paper.tex:702

# ------------------------------------------------------------------------------------------------
# Table 4 (paper.tex:728-749, label tab:ablation_components): "Ablation Study on Core Network
# Components". K = 5, so nuScenes: the paper does not name the data set, but row 1 repeats the
# nuScenes K=5 numbers of Table 1 (1.34 / 2.89 / 0.51). `run_name` is the mfp experiment that
# reproduces the row (conf/experiment/<run_name>.yaml; the full model is the default, run_name mfp).
# The row-3 source comment says "w/o Sliding Patches" while the column header says "Temporal
# Trends"; both name the trend-patch branch (conf/experiment/ablation_trend.yaml).
table4:
  label: tab:ablation_components
  caption: Ablation Study on Core Network Components
  dataset: nuscenes
  k: 5
  components: [frequency_filter, temporal_trends, tsam, ssam, patch_loss]
  metrics: [minADE_5, minFDE_5, MR_5, brierFDE_5]
  rows:
    - {id: 1, run_name: mfp, label: full model, removed: null, minADE_5: 1.34, minFDE_5: 2.89, MR_5: 0.51, brierFDE_5: 3.47}  # paper.tex:739
    - {id: 2, run_name: ablation_filter, label: w/o frequency filter, removed: frequency_filter, minADE_5: 1.37, minFDE_5: 2.93, MR_5: 0.52, brierFDE_5: 3.50}  # paper.tex:740
    - {id: 3, run_name: ablation_trend, label: w/o temporal trends, removed: temporal_trends, minADE_5: 1.37, minFDE_5: 2.94, MR_5: 0.51, brierFDE_5: 3.50}  # paper.tex:741
    - {id: 4, run_name: ablation_tsam, label: w/o TSAM, removed: tsam, minADE_5: 1.35, minFDE_5: 2.94, MR_5: 0.53, brierFDE_5: 3.50}  # paper.tex:742
    - {id: 5, run_name: ablation_ssam, label: w/o SSAM, removed: ssam, minADE_5: 1.36, minFDE_5: 2.96, MR_5: 0.52, brierFDE_5: 3.52}  # paper.tex:743
    - {id: 6, run_name: ablation_patch_loss, label: w/o patch loss, removed: patch_loss, minADE_5: 1.36, minFDE_5: 2.96, MR_5: 0.52, brierFDE_5: 3.52}  # paper.tex:744

# ------------------------------------------------------------------------------------------------
# Table 5 (paper.tex:757-775, label tab:attention), captioned "Comparison of Map-free prediction
# methods" in the paper; it compares attention mechanisms (paper.tex:752-756). K = 5 and row 1
# repeats Table 1's nuScenes numbers, so nuScenes as for Table 4. Row 1 (both checkmarks) is the
# proposed selective attention; row 4 ("\checkmark -" in both columns) is the weighted mix
# (paper.tex:754: "ID 4 denotes Weighted Attention"). The last column is printed as b-FDE_5.
table5:
  label: tab:attention
  caption: Comparison of attention mechanisms (paper caption "Comparison of Map-free prediction methods")
  dataset: nuscenes
  k: 5
  metrics: [minADE_5, minFDE_5, MR_5, brierFDE_5]
  rows:
    - {id: 1, run_name: mfp, label: selective, dense: true, sparse: true, minADE_5: 1.34, minFDE_5: 2.89, MR_5: 0.51, brierFDE_5: 3.47}  # paper.tex:767
    - {id: 2, run_name: attention_dense, label: dense, dense: true, sparse: false, minADE_5: 1.41, minFDE_5: 3.02, MR_5: 0.53, brierFDE_5: 3.57}  # paper.tex:768
    - {id: 3, run_name: attention_sparse, label: sparse, dense: false, sparse: true, minADE_5: 1.43, minFDE_5: 3.05, MR_5: 0.53, brierFDE_5: 3.64}  # paper.tex:769
    - {id: 4, run_name: attention_weighted, label: weighted, dense: weighted, sparse: weighted, minADE_5: 1.37, minFDE_5: 2.95, MR_5: 0.51, brierFDE_5: 3.50}  # paper.tex:770

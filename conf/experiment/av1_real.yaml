# @package _global_
# The small real Argoverse 1 benchmark that ships beside the repository (3,000 real sequences,
# train 2,600 / val 400; see ../shared/data/README.md). Not comparable to published Argoverse
# numbers, which train on about 206,000 sequences.
#   python -m mfp.run +experiment=av1_real          (data.root defaults to the shared archive)
defaults:
  - override /data: av1_real

data:
  root: ${oc.env:MFP_AV1_REAL,../shared/data/argoverse1_dev/argoverse1_dev.tar.xz}
model:
  net:
    patch_len: 4
    patch_stride: 2

run_name: av1_real
tags: [table1, av1_real, real_data]

# The third training stage, whose weights ship (salsa_core/weights/salsa.pt; `make weights`): one
# more epoch from the second stage's weights (config/train_salsa_stage2.yaml,
# runs/train_salsa_stage2/checkpoints/final.pt) on six new city worlds (seeds 23-28; two with the
# 70-degree Livox-like sensor) at a lower learning rate. 225 steps, 55 min on one core.
# Held-out sensors (hdl64, os1_128) and world seeds (0, 101-104) stay out of training.
# Chosen on the validation sets (make evaluate-validation), SALSA + SGV Recall@1 at 5 m:
#   world 103 os1_128: stage 1 95.5, stage 2 96.4, stage 3 95.5%;
#   world 104 Livox-like: stage 1 52.5, stage 2 57.9, stage 3 62.4%.
# A variant with positives only from another pass (min_positive_time_gap_s 30, positive_radius_m
# 5.0) tied with it (95.8 and 62.0%) and is not kept.
# Reproduce:  .venv/bin/salsa train --config config/train_salsa.yaml --out runs/train_salsa
#             .venv/bin/salsa train --config config/train_salsa_stage2.yaml --out runs/train_salsa_stage2
#             .venv/bin/salsa train --config config/train_salsa_stage3.yaml --out runs/train_salsa_stage3
#             .venv/bin/salsa fit-pca runs/train_salsa_stage3/checkpoints/final.pt --config config/whitening.yaml --out runs/train_salsa_stage3/salsa_pca.pt
#             (the learned whitening since 2026-12-18; before it, a PCA: --max-frames 1000 without --config)
#             make evaluate-weights evaluate-validation   (then salsa export-weights: see the Makefile's weights target)
seed: 2
num_threads: 1
checkpoint_every_subsets: 1
init_weights: runs/train_salsa_stage2/checkpoints/final.pt
data:
  - {kind: sim, preset: demo, seed: 23, sensor: vlp16, step: 6}
  - {kind: sim, preset: demo, seed: 24, sensor: hdl32, step: 6}
  - {kind: sim, preset: demo, seed: 25, sensor: os1_64, step: 6}
  - {kind: sim, preset: demo, seed: 26, sensor: livox_avia, step: 6}
  - {kind: sim, preset: demo, seed: 27, sensor: livox_avia, step: 6}
  - {kind: sim, preset: demo, seed: 28, sensor: os1_64, step: 6}
preprocess:
  voxel_size_m: 0.5
  ground_height_m: -1.5
  crop_radius_m: 50.0
  max_voxels: 2500
triplets:
  positive_radius_m: 4.0
  negative_radius_m: 15.0
  queries_per_subset: 400
  negatives_per_subset: 800
  self_positive: true
optim:
  epochs: 1
  batch_size: 8
  lr: 2.0e-4
  max_lr: 1.0e-3
  pct_start: 0.2

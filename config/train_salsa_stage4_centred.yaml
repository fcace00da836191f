# Stage 4 with the triplet loss on batch-centred descriptors (loss.global_space: centred), otherwise the
# same as config/train_salsa_stage4.yaml (same start, data, seed, schedule): does the global head
# train when its loss sees the directions PCA whitening compares? NOT SHIPPED.
# 225 steps, 29 min on one core.
# The centred triplet loss fell from ~0.30 to ~0.15-0.21 (train_log.csv); the plain one sits at
# the margin, 0.100. Validation (make evaluate-validation, 180-degree query view), SALSA /
# SALSA + SGV Recall@1 at 5 m:
#   world 103 os1_128:    stage 3 (shipped) 98.0 / 98.4, stage 4 97.3 / 99.1, this 98.2 / 99.1%;
#   world 104 Livox-like: stage 3 38.9 / 62.4, stage 4 33.0 / 63.3, this 31.7 / 65.2%.
# Re-ranked, the best of the three (mean 82.2 against 80.4); raw on the Livox-like set, worse.
# The evaluation sets (make evaluate-weights), stage 3 -> this, SALSA / SALSA + SGV:
#   world 101 95.6 / 95.6 -> 94.3 / 95.0;  world 102 86.9 / 94.8 -> 80.2 / 92.1 (F1max 84.6 -> 74.6);
#   world 0 95.4 / 92.4 -> 94.5 / 94.5;  hku2 58.1 / 61.3 -> 54.8 / 64.5.
# Raw SALSA is worse on every set, re-ranked mixed: not shipped.
# Reproduce:  .venv/bin/salsa train --config config/train_salsa_stage4_centred.yaml --out runs/train_salsa_stage4_centred
#             .venv/bin/salsa fit-pca runs/train_salsa_stage4_centred/checkpoints/final.pt --out runs/train_salsa_stage4_centred/salsa_pca.pt --max-frames 1000
#             make evaluate-validation CHECKPOINT=runs/train_salsa_stage4_centred/salsa_pca.pt EVAL_OUT=runs/eval_stage4_centred
seed: 3
num_threads: 1
checkpoint_every_subsets: 1
init_weights: runs/train_salsa_stage3/checkpoints/final.pt
data:
  - {kind: sim, preset: demo, seed: 29, sensor: livox_avia, step: 6}
  - {kind: sim, preset: demo, seed: 30, sensor: vlp16, step: 6}
  - {kind: sim, preset: demo, seed: 31, sensor: livox_avia, step: 6}
  - {kind: sim, preset: demo, seed: 32, sensor: hdl32, step: 6}
  - {kind: sim, preset: demo, seed: 33, sensor: livox_avia, step: 6}
  - {kind: sim, preset: demo, seed: 34, sensor: os1_64, step: 6}
preprocess:
  voxel_size_m: 0.5
  ground_height_m: -1.5
  crop_radius_m: 50.0
  max_voxels: 2500
loss:
  global_space: centred
triplets:
  positive_radius_m: 4.0
  negative_radius_m: 15.0
  queries_per_subset: 400
  negatives_per_subset: 800
  self_positive: true
optim:
  epochs: 1
  batch_size: 8
  lr: 1.5e-4
  max_lr: 7.5e-4
  pct_start: 0.2

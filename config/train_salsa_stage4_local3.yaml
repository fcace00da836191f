# Stage 4 with three times the local consistency loss (loss.local_weight: 3), otherwise the recipe of
# config/train_salsa_stage4.yaml (same data, seed and schedule), started from the shipped weights
# (salsa_core/weights/salsa.pt: stage 3, float16). SpectralGV and RANSAC rank and align loop
# candidates on the local features, and re-ranked Recall@1 is where SALSA trails Scan Context on
# the Livox-like world 104: do better local features lift it? NOT SHIPPED.
# 225 steps, 34 min on one core (2026-12-18, beside tests and evaluations on the other). The local
# loss did not fall (train_log.csv: a mean of 2.04 over the first 25 steps and over the last 25); the triplet loss sat
# at its margin, 0.100, as in every raw-loss stage. Validation (salsa evaluate --rerank --descriptor
# salsa, the commands of make evaluate-validation), SALSA / SALSA + SGV Recall@1 at 5 m, shipped ->
# this: world 104 Livox-like 38.5 / 64.7 -> 35.3 / 65.6%; world 103 os1_128 97.6 / 99.3 -> 96.2 / 99.1%.
# Raw SALSA worse on both, re-ranked +2 queries on world 104 and -1 on world 103: no clear gain,
# so the evaluation sets were not run on it.
# Reproduce:  .venv/bin/salsa train --config config/train_salsa_stage4_local3.yaml --out runs/train_salsa_stage4_local3
#             .venv/bin/salsa fit-pca runs/train_salsa_stage4_local3/checkpoints/final.pt --out runs/train_salsa_stage4_local3/salsa_pca.pt --max-frames 1000
#             .venv/bin/salsa evaluate --sim-preset demo --step 4 --set route.duration_s=360 --map-duration 180 --seed 104 --sensor livox_avia --rerank --descriptor salsa --checkpoint runs/train_salsa_stage4_local3/salsa_pca.pt --out runs/eval_l3/validation_world104_livox
#             (and --seed 103 --sensor os1_128 ... --out runs/eval_l3/validation_world103_os1_128)
seed: 3
num_threads: 1
checkpoint_every_subsets: 1
init_weights: salsa_core/weights/salsa.pt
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
  local_weight: 3.0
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

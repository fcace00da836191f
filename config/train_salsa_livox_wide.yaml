# The Livox-like specialist of config/train_salsa_livox.yaml on three times the worlds: one epoch
# from the shipped weights on 24 Livox-like city worlds (20, 26, 27, 29, 31, 33 seen before in the
# mixed stages, 35-52 new), centred triplet loss, its own learned whitening. Does more variety
# carry the specialist's small validation gain further?
# Held-out sensors and world seeds (0, 101-105) stay out of training.
# NOT SHIPPED. 900 steps, 43.6 min on the 2 cores (2026-12-24, beside a CI run for its first 8
# min); centred triplet loss 0.754 -> 0.511, local loss 1.934 -> 1.861 (mean of the first and last
# 25 steps). Whitening: learned, on the run's 7200 frames and 5393 pairs.
# Validation, SALSA / SALSA + SGV Recall@1 at 5 m (--rerank), shipped -> train_salsa_livox.yaml -> this:
#   world 104 Livox-like, single sweeps:       38.5 / 67.0 -> 39.4 / 69.2 -> 39.4 / 69.2% (Scan Context 75.6);
#   world 104, 4 merged sweeps, Livox config:  78.7 / 81.0 -> 79.2 / 81.0 -> 79.2 / 79.6% (Scan Context 77.8).
# No gain over the 8-world run on validation, and a wash against the shipped weights: not shipped.
# For the record (run after the decision, not a ground for it), hku2 (31 queries), shipped -> this:
#   single 48.4 / 61.3 -> 54.8 / 71.0%; 4 merged keyframes with the Livox config 35.5 / 71.0 -> 45.2 / 74.2%
#   (Scan Context 71.0 on both). A later run that wants to ship a Livox checkpoint should first name
#   a second Livox-like validation world (a seed never used) and decide on it.
# That world, named after the hku2 run and evaluated once (2026-12-24): world 106, livox_avia, 226
# queries, Scan Context / SALSA / SALSA + SGV Recall@1 at 5 m, shipped -> this:
#   single sweeps:                     77.0 / 63.7 / 77.0 -> 77.0 / 66.8 / 80.1% (MRR 79.3 -> 82.0);
#   4 merged sweeps, Livox config:     80.1 / 79.6 / 83.2 -> 80.1 / 78.8 / 83.2%.
# With single sweeps it gains on both validation worlds (+2.2 and +3.1 re-ranked); with the merged
# keyframes the pipeline's Livox config uses, it does not (-1.4 and 0). Not shipped this session.
# Reproduce:  .venv/bin/salsa train --config config/train_salsa_livox_wide.yaml --out runs/train_salsa_livox_wide
#             .venv/bin/salsa fit-pca runs/train_salsa_livox_wide/checkpoints/final.pt --config config/train_salsa_livox_wide.yaml --out runs/train_salsa_livox_wide/salsa_pca.pt
#             then the evaluate commands of config/train_salsa_livox.yaml's header with this checkpoint
seed: 5
num_threads: 2
checkpoint_every_subsets: 1
init_weights: salsa_core/weights/salsa.pt
data:
  - {kind: sim, preset: demo, seed: 20, sensor: livox_avia, step: 6}
  - {kind: sim, preset: demo, seed: 26, sensor: livox_avia, step: 6}
  - {kind: sim, preset: demo, seed: 27, sensor: livox_avia, step: 6}
  - {kind: sim, preset: demo, seed: 29, sensor: livox_avia, step: 6}
  - {kind: sim, preset: demo, seed: 31, sensor: livox_avia, step: 6}
  - {kind: sim, preset: demo, seed: 33, sensor: livox_avia, step: 6}
  - {kind: sim, preset: demo, seed: 35, sensor: livox_avia, step: 6}
  - {kind: sim, preset: demo, seed: 36, sensor: livox_avia, step: 6}
  - {kind: sim, preset: demo, seed: 37, sensor: livox_avia, step: 6}
  - {kind: sim, preset: demo, seed: 38, sensor: livox_avia, step: 6}
  - {kind: sim, preset: demo, seed: 39, sensor: livox_avia, step: 6}
  - {kind: sim, preset: demo, seed: 40, sensor: livox_avia, step: 6}
  - {kind: sim, preset: demo, seed: 41, sensor: livox_avia, step: 6}
  - {kind: sim, preset: demo, seed: 42, sensor: livox_avia, step: 6}
  - {kind: sim, preset: demo, seed: 43, sensor: livox_avia, step: 6}
  - {kind: sim, preset: demo, seed: 44, sensor: livox_avia, step: 6}
  - {kind: sim, preset: demo, seed: 45, sensor: livox_avia, step: 6}
  - {kind: sim, preset: demo, seed: 46, sensor: livox_avia, step: 6}
  - {kind: sim, preset: demo, seed: 47, sensor: livox_avia, step: 6}
  - {kind: sim, preset: demo, seed: 48, sensor: livox_avia, step: 6}
  - {kind: sim, preset: demo, seed: 49, sensor: livox_avia, step: 6}
  - {kind: sim, preset: demo, seed: 50, sensor: livox_avia, step: 6}
  - {kind: sim, preset: demo, seed: 51, sensor: livox_avia, step: 6}
  - {kind: sim, preset: demo, seed: 52, sensor: livox_avia, step: 6}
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
whitening:
  method: learned
  pair_radius_m: 4.0
  min_pair_time_gap_s: 30.0
  shrinkage: 1.0e-3

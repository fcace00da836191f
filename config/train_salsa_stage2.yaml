# The second of the three training stages of the shipped weights (salsa_core/weights/salsa.pt;
# `make weights` runs them all): one more epoch from stage 1's weights (config/train_salsa.yaml,
# runs/train_salsa/checkpoints/final.pt) on six new city worlds (seeds 17-22, a 70-degree
# Livox-like sensor among them) at a lower learning rate.
# On its own (tried 2026-12-15, not shipped then) it raised raw SALSA Recall@1 at 5 m on worlds 101
# (74.2 -> 77.4%) and 0 (83.6 -> 85.3%) and hdl64's F1max (65.3 -> 77.5%), but SALSA + SpectralGV
# fell on the real Livox hku2 (77.4 -> 67.7%, 3 of 31 queries). Validation (make
# evaluate-validation, 2026-12-15): SALSA + SGV Recall@1 at 5 m world 103 os1_128 96.4%
# (stage 1: 95.5), world 104 Livox-like 57.9% (stage 1: 52.5).
# Reproduce:  .venv/bin/salsa train --config config/train_salsa.yaml --out runs/train_salsa
#             .venv/bin/salsa train --config config/train_salsa_stage2.yaml --out runs/train_salsa_stage2
seed: 1
num_threads: 1
checkpoint_every_subsets: 1
init_weights: runs/train_salsa/checkpoints/final.pt
data:
  - {kind: sim, preset: demo, seed: 17, sensor: vlp16, step: 5}
  - {kind: sim, preset: demo, seed: 18, sensor: hdl32, step: 5}
  - {kind: sim, preset: demo, seed: 19, sensor: os1_64, step: 5}
  - {kind: sim, preset: demo, seed: 20, sensor: livox_avia, step: 5}
  - {kind: sim, preset: demo, seed: 21, sensor: vlp16, step: 5}
  - {kind: sim, preset: demo, seed: 22, sensor: os1_64, step: 5}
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
  lr: 4.0e-4
  max_lr: 2.0e-3
  pct_start: 0.2

# Stage 4 with the triplet loss on PCA-whitened descriptors (loss.global_space: whitened), from the
# shipped weights (the third stage), on config/train_salsa_stage4.yaml's data.
# NOT SHIPPED. In whitened space about half of each subset's queries had no negative closer than
# their positive plus the margin and were skipped, so only 99 of the 225 scheduled steps trained
# (under 20 min on one core). Triplet loss (whitened) 0.68 over the first 20 steps, 0.53 over the
# last 20; local loss 1.82 -> 1.85.
# Validation (make evaluate-validation), SALSA / SALSA + SGV Recall@1 at 5 m:
#   world 103 os1_128:    98.0 / 98.0%   (stage 3, shipped: 98.0 / 98.4 in the README table);
#   world 104 Livox-like: 36.2 / 66.1%   (shipped, measured the same day: 38.5 / 62.9);
#   world 104 with the PCA fitted on the five Livox-like training worlds only (26, 27, 29, 31, 33;
#   fit-pca --config with just those): 38.0 / 69.2%.
# Re-ranked better on the Livox-like set, raw worse and world 103 no better: not shipped.
# Reproduce:  .venv/bin/salsa train --config config/train_salsa_stage4_whitened.yaml --out runs/train_salsa_stage4_whitened
#             .venv/bin/salsa fit-pca runs/train_salsa_stage4_whitened/checkpoints/final.pt --out runs/train_salsa_stage4_whitened/salsa_pca.pt --max-frames 1000
#             make evaluate-validation CHECKPOINT=runs/train_salsa_stage4_whitened/salsa_pca.pt EVAL_OUT=runs/eval_stage4_whitened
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
triplets:
  positive_radius_m: 4.0
  negative_radius_m: 15.0
  queries_per_subset: 400
  negatives_per_subset: 800
  self_positive: true
loss:
  global_space: whitened
optim:
  epochs: 1
  batch_size: 8
  lr: 1.5e-4
  max_lr: 7.5e-4
  pct_start: 0.2

# Stage 4 with the triplet loss on PCA-whitened descriptors (loss.global_space: whitened), from the
# shipped weights (the third stage), on config/train_salsa_stage4.yaml's data at 2.7x its learning rate.
# NOT SHIPPED. 101 of 225 scheduled steps trained (the rest had no mined triplet, as in
# config/train_salsa_stage4_whitened.yaml). Triplet loss (whitened) 0.75 -> 0.51 (first / last 20
# steps), local loss 1.85 -> 2.01: the higher rate trades the local features for the global loss.
# Validation (make evaluate-validation), SALSA / SALSA + SGV Recall@1 at 5 m:
#   world 103 os1_128:    96.2 / 98.0%;  world 104 Livox-like: 33.5 / 62.4%. Worse than the slower
#   run and than the shipped weights: not shipped.
# Reproduce:  .venv/bin/salsa train --config config/train_salsa_stage4_whitened_fast.yaml --out runs/train_salsa_stage4_whitened_fast
#             .venv/bin/salsa fit-pca runs/train_salsa_stage4_whitened_fast/checkpoints/final.pt --out runs/train_salsa_stage4_whitened_fast/salsa_pca.pt --max-frames 1000
#             make evaluate-validation CHECKPOINT=runs/train_salsa_stage4_whitened_fast/salsa_pca.pt EVAL_OUT=runs/eval_stage4_whitened_fast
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
  lr: 4.0e-4
  max_lr: 2.0e-3
  pct_start: 0.2

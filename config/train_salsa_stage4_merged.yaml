# Stage 4 on merged Livox-like sweeps: config/train_salsa_stage4.yaml's worlds, with each
# Livox-like cloud merged from its last 4 sweeps (accumulate: 4), as the pipeline describes a
# keyframe with config/pipeline_livox.yaml; from the shipped weights, with the plain triplet loss.
# NOT SHIPPED. 225 steps, 63 min on one core (beside evaluations and a test run). The triplet loss
# sat at the margin, 0.100, over all 225 steps (the collapse the README describes); local loss
# 2.149 -> 2.128 (mean of the first and last 20 steps).
# Validation (make evaluate-validation), SALSA / SALSA + SGV Recall@1 at 5 m, shipped weights
# (measured the same day) -> this:
#   world 103 os1_128:                      97.6 / 98.7 -> 96.7 / 98.4%;
#   world 104 Livox-like, single sweeps:    38.5 / 62.9 -> 29.9 / 55.2%;
#   world 104 Livox-like, 4 merged sweeps:  75.6 / 81.0 -> 75.6 / 81.0% (F1max 75.7 -> 78.3).
# A tie where it was aimed, worse elsewhere: not shipped.
# Reproduce:  .venv/bin/salsa train --config config/train_salsa_stage4_merged.yaml --out runs/train_salsa_stage4_merged
#             .venv/bin/salsa fit-pca runs/train_salsa_stage4_merged/checkpoints/final.pt --out runs/train_salsa_stage4_merged/salsa_pca.pt --max-frames 1000
#             make evaluate-validation CHECKPOINT=runs/train_salsa_stage4_merged/salsa_pca.pt EVAL_OUT=runs/eval_stage4_merged
seed: 3
num_threads: 1
checkpoint_every_subsets: 1
init_weights: salsa_core/weights/salsa.pt
data:
  - {kind: sim, preset: demo, seed: 29, sensor: livox_avia, step: 6, accumulate: 4}
  - {kind: sim, preset: demo, seed: 30, sensor: vlp16, step: 6}
  - {kind: sim, preset: demo, seed: 31, sensor: livox_avia, step: 6, accumulate: 4}
  - {kind: sim, preset: demo, seed: 32, sensor: hdl32, step: 6}
  - {kind: sim, preset: demo, seed: 33, sensor: livox_avia, step: 6, accumulate: 4}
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
optim:
  epochs: 1
  batch_size: 8
  lr: 1.5e-4
  max_lr: 7.5e-4
  pct_start: 0.2

# Stage 4 with 8x sharper attention pooling (model.pooling_logit_scale: 8) and the triplet loss on
# batch-centred descriptors, from the shipped weights (the third stage), on config/train_salsa_stage4.yaml's data.
# With the upstream scale each pooling query spreads its weight over ~94% of a cloud's voxels.
# EXPERIMENT, figures below once measured.
# Reproduce:  .venv/bin/salsa train --config config/train_salsa_stage4_sharp8.yaml --out runs/train_salsa_stage4_sharp8
#             .venv/bin/salsa fit-pca runs/train_salsa_stage4_sharp8/checkpoints/final.pt --out runs/train_salsa_stage4_sharp8/salsa_pca.pt --max-frames 1000
#             make evaluate-validation CHECKPOINT=runs/train_salsa_stage4_sharp8/salsa_pca.pt EVAL_OUT=runs/eval_stage4_sharp8
seed: 3
num_threads: 1
checkpoint_every_subsets: 1
init_weights: salsa_core/weights/salsa.pt
model:
  pooling_logit_scale: 8.0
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
  global_space: centred
optim:
  epochs: 1
  batch_size: 8
  lr: 1.5e-4
  max_lr: 7.5e-4
  pct_start: 0.2

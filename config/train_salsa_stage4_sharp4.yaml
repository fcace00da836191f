# Stage 4 with 4x sharper attention pooling (model.pooling_logit_scale: 4) and the triplet loss on
# batch-centred descriptors, from the shipped weights (the third stage), on config/train_salsa_stage4.yaml's data.
# With the upstream scale each pooling query spreads its weight over ~94% of a cloud's voxels.
# NOT SHIPPED. 225 steps, 55 min on one core beside a second training run. Centred triplet loss
# 0.41 -> 0.17 (first / last 20 steps), local loss 2.10 -> 2.11.
# Each pooling query now weighs 45% of a cloud's voxels; median squared distance between the 4
# KITTI scans' descriptors 0.00028 raw, 0.183 whitened (bench/bench_descriptor.py --spread-checkpoint).
# Validation, SALSA / SALSA + SGV Recall@1 at 5 m: world 104 Livox-like 37.6 / 63.8% (F1max 43.1);
# the shipped weights, measured the same day: 38.5 / 62.9% (F1max 38.1). World 103 was not run:
# no clear gain on the Livox-like set, the one it was meant for.
# Reproduce:  .venv/bin/salsa train --config config/train_salsa_stage4_sharp4.yaml --out runs/train_salsa_stage4_sharp4
#             .venv/bin/salsa fit-pca runs/train_salsa_stage4_sharp4/checkpoints/final.pt --out runs/train_salsa_stage4_sharp4/salsa_pca.pt --max-frames 1000
#             make evaluate-validation CHECKPOINT=runs/train_salsa_stage4_sharp4/salsa_pca.pt EVAL_OUT=runs/eval_stage4_sharp4
seed: 3
num_threads: 1
checkpoint_every_subsets: 1
init_weights: salsa_core/weights/salsa.pt
model:
  pooling_logit_scale: 4.0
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

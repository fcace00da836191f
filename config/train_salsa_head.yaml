# The fourth training stage: the aggregator alone (frozen_backbone), from the third stage's weights,
# on local features of the frozen backbone cached once per view (the scan as seen plus two augmented
# copies), with the triplet loss on batch-centred descriptors. Worlds 23-34: the third stage's six
# and the six of config/train_salsa_stage4.yaml (five Livox-like among them). Every query is mined
# against every frame each epoch, since describing cached features is cheap.
# Why: the raw triplet loss sits at its margin (0.100) in every full-network stage, and 225 CPU steps
# of the whole network barely move the global head. Trained alone on the raw loss (a one-off run on
# worlds 29-34), the head shrank the descriptors' spread instead: median squared distance between
# frames 0.00066 -> 0.00018 in 3 epochs, the loss at 0.1000 throughout. Hardest negatives lie closer
# than the positives, so scaling every distance down lowers the hinge towards the margin
# (test_train_losses); the centred loss does not change with that scale.
# Measured 2026-12-17 from the shipped weights (--init-weights salsa_core/weights/salsa.pt), not shipped:
#   61 min on one core beside other jobs: rendering, caching 3 views of 3600 frames (28 min), 2250 steps (29 min).
#   The triplet loss (centred space) fell from 0.232 (first epoch's mean) to 0.11 (epochs 9-15), where it stayed;
#   mining kept 3598 of 3600 queries every epoch.
#   Validation, SALSA / SALSA + SGV Recall@1 at 5 m, shipped -> this:
#     world 104, single sweeps: 38.5 / 62.9 -> 34.8 / 59.7;
#     world 104, 4 merged sweeps: 75.6 / 81.0 -> 74.7 / 80.1;
#     world 103: 97.6 / 98.7 (shipped, measured 2026-12-17 in session 8) -> 95.8 / 98.2.
#   Worse everywhere. A one-off run trained on worlds 23-28 alone held out worlds 29-34 and scored
#   their cached scans per epoch (top-1 within 5 m, same drive, 30 s away): 50.7% before, 49.7-50.8% over
#   epochs 1-4 while its training loss fell 0.168 -> 0.117. The head fits its training worlds, but
#   that does not carry over to new ones, so the head's training budget is not what holds SALSA back.
# Reproduce: .venv/bin/salsa train --config config/train_salsa_head.yaml --out runs/train_salsa_head --init-weights salsa_core/weights/salsa.pt
#            .venv/bin/salsa fit-pca runs/train_salsa_head/checkpoints/final.pt --out runs/train_salsa_head/salsa_pca.pt --max-frames 1000
#            then make evaluate-validation CHECKPOINT=runs/train_salsa_head/salsa_pca.pt
seed: 4
num_threads: 1
checkpoint_every_subsets: 1
init_weights: runs/train_salsa_stage3/checkpoints/final.pt
data:
  - {kind: sim, preset: demo, seed: 23, sensor: vlp16, step: 6}
  - {kind: sim, preset: demo, seed: 24, sensor: hdl32, step: 6}
  - {kind: sim, preset: demo, seed: 25, sensor: os1_64, step: 6}
  - {kind: sim, preset: demo, seed: 26, sensor: livox_avia, step: 6}
  - {kind: sim, preset: demo, seed: 27, sensor: livox_avia, step: 6}
  - {kind: sim, preset: demo, seed: 28, sensor: os1_64, step: 6}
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
  queries_per_subset: 3600
  negatives_per_subset: 3600
  mining_batch_size: 64
  self_positive: true
loss:
  global_space: centred
frozen_backbone:
  enabled: true
  views: 3
optim:
  epochs: 15
  batch_size: 24
  lr: 4.0e-5
  max_lr: 1.0e-3
  pct_start: 0.1
  final_div_factor: 100.0

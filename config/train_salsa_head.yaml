# The fourth training stage: the aggregator alone (frozen_backbone), from the third stage's weights,
# on local features of the frozen backbone cached once per view (the scan as seen plus two augmented
# copies), with the triplet loss on batch-centred descriptors. Worlds 23-34: the third stage's six
# and the six of config/train_salsa_stage4.yaml (five Livox-like among them). Every query is mined
# against every frame each epoch, since describing cached features is cheap.
# Why: with the whole network in training, the raw triplet loss sits at its margin (0.100) while the
# descriptors' spread shrinks, and 225 CPU steps of the full network cannot move the global head.
# Reproduce (after the third stage; see the Makefile's weights target):
#   .venv/bin/salsa train --config config/train_salsa_head.yaml --out runs/train_salsa_head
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

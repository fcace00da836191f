# A stage for a CUDA machine (NOT RUN YET: no session has been lent one): one epoch from the shipped
# weights on 24 city worlds never used before (53-76; vlp16, hdl32, os1_64 and the Livox-like
# sensor, six each), with the centred triplet loss and its own learned whitening, the recipe of
# config/train_salsa_livox_wide.yaml (the only CPU variant that gained on every Livox-like set
# with single sweeps) over every training sensor. The shipped preprocessing (2500 voxels within
# 50 m) keeps the pipeline's CPU cost. About 900 steps; sized by guess: the run's first lines time a
# training step on the device (bench/bench_train.py), and --time-limit ends it with a resumable
# checkpoint if the budget runs out first.
# Held-out sensors and world seeds (hdl64, os1_128; 0, 101-106) stay out of training.
# Run:        make offline-wheels   (here, for a machine without the package registries)
#             tools/train_on_offline_gpu.sh config/train_salsa_gpu.yaml SECONDS OUT
# Validate:   make evaluate-validation CHECKPOINT=OUT/salsa.pt EVAL_OUT=runs/eval_gpu (on the CPU)
seed: 7
num_threads: 8
checkpoint_every_subsets: 1
init_weights: salsa_core/weights/salsa.pt
data:
  - {kind: sim, preset: demo, seed: 53, sensor: vlp16, step: 6}
  - {kind: sim, preset: demo, seed: 54, sensor: hdl32, step: 6}
  - {kind: sim, preset: demo, seed: 55, sensor: os1_64, step: 6}
  - {kind: sim, preset: demo, seed: 56, sensor: livox_avia, step: 6}
  - {kind: sim, preset: demo, seed: 57, sensor: vlp16, step: 6}
  - {kind: sim, preset: demo, seed: 58, sensor: hdl32, step: 6}
  - {kind: sim, preset: demo, seed: 59, sensor: os1_64, step: 6}
  - {kind: sim, preset: demo, seed: 60, sensor: livox_avia, step: 6}
  - {kind: sim, preset: demo, seed: 61, sensor: vlp16, step: 6}
  - {kind: sim, preset: demo, seed: 62, sensor: hdl32, step: 6}
  - {kind: sim, preset: demo, seed: 63, sensor: os1_64, step: 6}
  - {kind: sim, preset: demo, seed: 64, sensor: livox_avia, step: 6}
  - {kind: sim, preset: demo, seed: 65, sensor: vlp16, step: 6}
  - {kind: sim, preset: demo, seed: 66, sensor: hdl32, step: 6}
  - {kind: sim, preset: demo, seed: 67, sensor: os1_64, step: 6}
  - {kind: sim, preset: demo, seed: 68, sensor: livox_avia, step: 6}
  - {kind: sim, preset: demo, seed: 69, sensor: vlp16, step: 6}
  - {kind: sim, preset: demo, seed: 70, sensor: hdl32, step: 6}
  - {kind: sim, preset: demo, seed: 71, sensor: os1_64, step: 6}
  - {kind: sim, preset: demo, seed: 72, sensor: livox_avia, step: 6}
  - {kind: sim, preset: demo, seed: 73, sensor: vlp16, step: 6}
  - {kind: sim, preset: demo, seed: 74, sensor: hdl32, step: 6}
  - {kind: sim, preset: demo, seed: 75, sensor: os1_64, step: 6}
  - {kind: sim, preset: demo, seed: 76, sensor: livox_avia, step: 6}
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

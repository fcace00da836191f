# The first of the three training stages of the shipped SALSA weights (salsa_core/weights/salsa.pt),
# sized for 2 CPU cores; config/train_salsa_stage2.yaml and then config/train_salsa_stage3.yaml
# continue from its final.pt. Reproduce all three, the PCA, the evaluation and the export with
# make weights.
# Training worlds are city seeds 11-16 with 16-, 32- and 64-beam sensors. Held out for
# evaluation: every other world seed (the demo's world 0, 101, 102; 103 and 104 for validation),
# the hdl64 and os1_128 sensors, and the real Livox sequence in ../shared/data/hku2.
# Reduced for the CPU (stated in the checkpoint): at most 2500 voxels per cloud within 50 m,
# every 4th sweep, one epoch, mining subsets of 400 queries and 800 negatives.
seed: 0
num_threads: 2
checkpoint_every_subsets: 1
data:
  - {kind: sim, preset: demo, seed: 11, sensor: vlp16, step: 4}
  - {kind: sim, preset: demo, seed: 12, sensor: hdl32, step: 4}
  - {kind: sim, preset: demo, seed: 13, sensor: os1_64, step: 4}
  - {kind: sim, preset: demo, seed: 14, sensor: vlp16, step: 4}
  - {kind: sim, preset: demo, seed: 15, sensor: hdl32, step: 4}
  - {kind: sim, preset: demo, seed: 16, sensor: os1_64, step: 4}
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

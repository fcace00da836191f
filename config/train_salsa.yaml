# The recipe of the shipped SALSA weights (salsa_core/weights/salsa.pt), sized for 2 CPU cores.
# Reproduce:  make weights   (train, fit the PCA, evaluate on the held-out sets, export), i.e.
#             .venv/bin/salsa train --config config/train_salsa.yaml --out runs/train_salsa
#             .venv/bin/salsa fit-pca runs/train_salsa/checkpoints/final.pt --out runs/train_salsa/salsa_pca.pt --max-frames 1000
#             make evaluate-weights
#             .venv/bin/salsa export-weights runs/train_salsa/salsa_pca.pt --out salsa_core/weights/salsa.pt --evaluation runs/eval/SET/retrieval.json ...
# Training worlds are city seeds 11-16 with 16-, 32- and 64-beam sensors. Held out for
# evaluation: every other world seed (the demo's world 0, 101, 102), the hdl64 and os1_128
# sensors, and the real Livox sequence in ../shared/data/hku2.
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

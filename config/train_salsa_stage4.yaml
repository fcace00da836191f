# A fourth training stage (not shipped unless its header says so): one more epoch from the third
# stage's weights (config/train_salsa_stage3.yaml, runs/train_salsa_stage3/checkpoints/final.pt)
# on six new city worlds (seeds 29-34), three of them with the 70-degree Livox-like sensor, the
# set where SALSA trails Scan Context most, at a lower learning rate again. 225 steps, 32 min
# on one core (beside evaluations and tests on the other).
# NOT SHIPPED. Validation (make evaluate-validation, with the 180-degree query view), SALSA /
# SALSA + SGV Recall@1 at 5 m, stage 3 (shipped) -> stage 4:
#   world 103 os1_128: 98.0 / 98.4 -> 97.3 / 99.1%;  world 104 Livox-like: 38.9 / 62.4 -> 33.0 / 63.3%.
# Re-ranked it is 0.8 points better on the mean (2-3 queries per set), raw 3.3 points worse: no
# clear gain, so the evaluation sets were not run on it.
# Held-out sensors (hdl64, os1_128) and world seeds (0, 101-104) stay out of training.
# Reproduce:  (the three earlier stages, see config/train_salsa_stage3.yaml)
#             .venv/bin/salsa train --config config/train_salsa_stage4.yaml --out runs/train_salsa_stage4
#             .venv/bin/salsa fit-pca runs/train_salsa_stage4/checkpoints/final.pt --out runs/train_salsa_stage4/salsa_pca.pt --max-frames 1000
#             make evaluate-validation CHECKPOINT=runs/train_salsa_stage4/salsa_pca.pt EVAL_OUT=runs/eval_stage4
seed: 3
num_threads: 1
checkpoint_every_subsets: 1
init_weights: runs/train_salsa_stage3/checkpoints/final.pt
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
optim:
  epochs: 1
  batch_size: 8
  lr: 1.5e-4
  max_lr: 7.5e-4
  pct_start: 0.2

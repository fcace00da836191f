# The 24-world Livox-like specialist (config/train_salsa_livox_wide.yaml) fine-tuned on clouds as
# config/pipeline_livox.yaml describes a Livox keyframe: each cloud merged from its last 4 sweeps
# (accumulate: 4) and cropped at 100 m, with the centred triplet loss (the merged stage 4 of
# config/train_salsa_stage4_merged.yaml used the plain loss, which sat at its margin) and its own
# learned whitening. Does the wide specialist's single-sweep gain carry to merged keyframes when it
# trains on them? Eight of the wide run's worlds (20, 26, 27, 29, 31, 33, 35, 36), one epoch.
# Held-out sensors and world seeds (0, 101-106) stay out of training.
# Rule, stated before the run: it ships as the Livox config's checkpoint only if SALSA + SGV
# Recall@1 at 5 m with 4 merged sweeps and config/pipeline_livox.yaml is at least the shipped
# weights' on both validation worlds 104 and 106 (81.0 and 83.2%) and above it on one of them;
# hku2 is measured after the decision.
# NOT SHIPPED. 300 steps, 80.1 min wall on the 2 cores (rendering included; beside one-off tests for
# its first 20 min), 2026-12-24; centred triplet loss 0.539 -> 0.342, local loss 2.105 -> 2.085 (mean
# of the first and last 25 steps). Whitening: learned, on the run's 2400 frames and 1462 pairs.
# Validation, 4 merged sweeps with config/pipeline_livox.yaml, SALSA / SALSA + SGV Recall@1 at 5 m,
# shipped -> this:
#   world 104: 78.7 / 81.0 -> 77.4 / 80.1% (Scan Context 77.8);
#   world 106: 79.6 / 83.2 -> 79.6 / 83.2% (Scan Context 80.1).
# Two queries fewer on world 104 and the same on world 106: the rule is not met, not shipped.
# For the record (run after the decision), hku2 with 4 merged keyframes and the Livox config:
#   shipped 35.5 / 71.0 -> 24-world specialist 45.2 / 74.2 -> this 41.9 / 67.7% (Scan Context 71.0).
# Reproduce:  (config/train_salsa_livox_wide.yaml's run first)
#             .venv/bin/salsa train --config config/train_salsa_livox_merged.yaml --out runs/train_salsa_livox_merged
#             .venv/bin/salsa fit-pca runs/train_salsa_livox_merged/checkpoints/final.pt --config config/train_salsa_livox_merged.yaml --out runs/train_salsa_livox_merged/salsa_pca.pt
#             .venv/bin/salsa evaluate --sim-preset demo --step 4 --set route.duration_s=360 --map-duration 180 --seed 104 --sensor livox_avia --accumulate 4 --config config/pipeline_livox.yaml --descriptor salsa --rerank --checkpoint runs/train_salsa_livox_merged/salsa_pca.pt
seed: 6
num_threads: 2
checkpoint_every_subsets: 1
init_weights: runs/train_salsa_livox_wide/checkpoints/final.pt
data:
  - {kind: sim, preset: demo, seed: 20, sensor: livox_avia, step: 6, accumulate: 4}
  - {kind: sim, preset: demo, seed: 26, sensor: livox_avia, step: 6, accumulate: 4}
  - {kind: sim, preset: demo, seed: 27, sensor: livox_avia, step: 6, accumulate: 4}
  - {kind: sim, preset: demo, seed: 29, sensor: livox_avia, step: 6, accumulate: 4}
  - {kind: sim, preset: demo, seed: 31, sensor: livox_avia, step: 6, accumulate: 4}
  - {kind: sim, preset: demo, seed: 33, sensor: livox_avia, step: 6, accumulate: 4}
  - {kind: sim, preset: demo, seed: 35, sensor: livox_avia, step: 6, accumulate: 4}
  - {kind: sim, preset: demo, seed: 36, sensor: livox_avia, step: 6, accumulate: 4}
preprocess:
  voxel_size_m: 0.5
  ground_height_m: -1.5
  crop_radius_m: 100.0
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

# A Livox-like specialist: one epoch from the shipped weights on eight Livox-like city worlds only
# (70-degree rosette scanner; seeds 20, 26, 27, 29, 31, 33 seen before in the mixed stages, 35 and
# 36 new), with the triplet loss on batch-centred descriptors (the loss that trains the global
# head; see config/train_salsa_stage4_centred.yaml). Would config/pipeline_livox.yaml do better
# with weights of its own sensor family than with the shipped generalist?
# Held-out sensors and world seeds (0, 101-105) stay out of training.
# NOT SHIPPED. 300 steps, 12.7 min on the 2 cores (2026-12-24; rendering and mining included); the
# centred triplet loss fell from 0.804 to 0.576 (mean of the first and last 25 steps of
# train_log.csv), the local loss from 2.05 to 1.98. Whitening: learned, fitted on the run's 2400
# frames and 1462 pairs (the whitening: section below).
# Validation, SALSA / SALSA + SGV Recall@1 at 5 m (--rerank), shipped weights -> this:
#   world 104 Livox-like, single sweeps:             38.5 / 67.0 -> 39.4 / 69.2% (Scan Context 75.6);
#   world 104, 4 merged sweeps, Livox config:        78.7 / 81.0 -> 79.2 / 81.0% (Scan Context 77.8).
# A few queries at most on validation, still below Scan Context with single sweeps: not shipped.
# For the record (not a ground for the choice), hku2: single 48.4 / 61.3 -> 45.2 / 58.1%,
# 4 merged keyframes with the Livox config 35.5 / 71.0 -> 41.9 / 71.0% (Scan Context 71.0 on both).
# Trained again on 2026-12-24 (12 min) and measured with that day's SpectralGV ranking, the protocol's top 20 and --verify
# (make evaluate-livox CHECKPOINT=runs/train_salsa_livox/salsa_pca.pt EVAL_OUT=runs/eval_livox), SALSA + SGV Recall@1 at 5 m,
# shipped -> this: world 104 single sweeps 71.9 -> 75.1% (Scan Context 75.6), world 106 single 79.6 -> 81.4% (77.0),
# world 104 / 106 with 4 merged sweeps and the Livox config 81.0 / 83.2 -> 81.0 / 83.2%; revisits closed by the verifier
# with the Livox config 180 -> 180 and 191 -> 190, with single sweeps on world 104 66 -> 60. It met the rule set after this
# validation run (at least the shipped weights on both merged Livox-config sets, the most single-sweep queries), but on the
# real hku2 it lost: single keyframes 77.4 -> 64.5%, Livox config 71.0 -> 71.0% with 25 revisits closed instead of 27.
# NOT SHIPPED (docs/EXPERIMENTS.md).
# Reproduce:  .venv/bin/salsa train --config config/train_salsa_livox.yaml --out runs/train_salsa_livox
#             .venv/bin/salsa fit-pca runs/train_salsa_livox/checkpoints/final.pt --config config/train_salsa_livox.yaml --out runs/train_salsa_livox/salsa_pca.pt
#             .venv/bin/salsa evaluate --sim-preset demo --step 4 --set route.duration_s=360 --map-duration 180 --seed 104 --sensor livox_avia --descriptor salsa --rerank --checkpoint runs/train_salsa_livox/salsa_pca.pt
#             (and with --accumulate 4 --config config/pipeline_livox.yaml)
seed: 4
num_threads: 2
checkpoint_every_subsets: 1
init_weights: salsa_core/weights/salsa.pt
data:
  - {kind: sim, preset: demo, seed: 20, sensor: livox_avia, step: 6}
  - {kind: sim, preset: demo, seed: 26, sensor: livox_avia, step: 6}
  - {kind: sim, preset: demo, seed: 27, sensor: livox_avia, step: 6}
  - {kind: sim, preset: demo, seed: 29, sensor: livox_avia, step: 6}
  - {kind: sim, preset: demo, seed: 31, sensor: livox_avia, step: 6}
  - {kind: sim, preset: demo, seed: 33, sensor: livox_avia, step: 6}
  - {kind: sim, preset: demo, seed: 35, sensor: livox_avia, step: 6}
  - {kind: sim, preset: demo, seed: 36, sensor: livox_avia, step: 6}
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

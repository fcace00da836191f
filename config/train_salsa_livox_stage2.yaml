# The Livox-like specialist's second stage: one more epoch from config/train_salsa_livox.yaml's
# weights (runs/train_salsa_livox/checkpoints/final.pt) on eight Livox-like worlds it has not seen
# (37-44), hard negatives mined again with its own descriptors, the centred triplet loss, its own
# learned whitening. The first stage's centred triplet loss was still falling when it ended
# (means over 50-step windows of train_log.csv: 0.75, 0.73, 0.77, 0.63, 0.59, 0.61).
# Held-out sensors and world seeds (0, 101-106) stay out of training.
# NOT SHIPPED. 300 steps, 12 min on the 2 cores (2026-12-24); centred triplet loss 0.65 -> 0.57 (means of the first and
# last 50 steps), local loss 2.10 -> 1.92. Whitening: learned, on the run's 2400 frames and 2081 pairs.
# Validation, SALSA / SALSA + SGV Recall@1 at 5 m (salsa evaluate ... --descriptor salsa --rerank, the protocol's top 20),
# shipped salsa.pt -> config/train_salsa_livox.yaml (its first stage) -> this:
#   world 104, single sweeps:                 38.5 / 71.9 -> 39.4 / 75.1 -> 39.4 / 76.5% (Scan Context 75.6);
#   world 106, single sweeps:                 63.7 / 79.6 -> 65.9 / 81.4 -> 66.8 / 81.0% (Scan Context 77.0);
#   world 104, 4 merged sweeps, Livox config: 78.7 / 81.0 -> 79.2 / 81.0 -> 79.2 / 80.5% (Scan Context 77.8);
#   world 106, 4 merged sweeps, Livox config: 79.6 / 83.2 -> 78.3 / 83.2 -> 78.8 / 83.2% (Scan Context 80.1).
# The rule for a Livox checkpoint, set after the first stage's validation run: at least salsa.pt's SALSA + SGV on both
# merged validation sets with the Livox config, which describes keyframes that way, and the most single-sweep queries.
# This stage loses one query of world 104's merged set, so the first stage was the candidate. The first stage then lost
# on hku2 and does not ship either (docs/EXPERIMENTS.md). For the record, run after both decisions and a ground for
# neither (make evaluate-hku2 CHECKPOINT=runs/train_salsa_livox_stage2/salsa_pca.pt EVAL_OUT=runs/eval_livox2), hku2,
# SALSA + SGV Recall@1 at 5 m, shipped -> this: single keyframes 77.4 -> 71.0%, 4 merged 61.3 -> 61.3%, Livox config
# 71.0 -> 77.4% (Scan Context 71.0); revisits the verifier closed with the Livox config 27 -> 24 of 31, none wrong.
# Reproduce:  .venv/bin/salsa train --config config/train_salsa_livox.yaml --out runs/train_salsa_livox
#             .venv/bin/salsa train --config config/train_salsa_livox_stage2.yaml --out runs/train_salsa_livox_stage2
#             .venv/bin/salsa fit-pca runs/train_salsa_livox_stage2/checkpoints/final.pt --config config/train_salsa_livox_stage2.yaml --out runs/train_salsa_livox_stage2/salsa_pca.pt
seed: 6
num_threads: 2
checkpoint_every_subsets: 1
init_weights: runs/train_salsa_livox/checkpoints/final.pt
data:
  - {kind: sim, preset: demo, seed: 37, sensor: livox_avia, step: 6}
  - {kind: sim, preset: demo, seed: 38, sensor: livox_avia, step: 6}
  - {kind: sim, preset: demo, seed: 39, sensor: livox_avia, step: 6}
  - {kind: sim, preset: demo, seed: 40, sensor: livox_avia, step: 6}
  - {kind: sim, preset: demo, seed: 41, sensor: livox_avia, step: 6}
  - {kind: sim, preset: demo, seed: 42, sensor: livox_avia, step: 6}
  - {kind: sim, preset: demo, seed: 43, sensor: livox_avia, step: 6}
  - {kind: sim, preset: demo, seed: 44, sensor: livox_avia, step: 6}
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

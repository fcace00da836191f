# The shipped weights' whitening: `salsa fit-pca CHECKPOINT --config config/whitening.yaml` fits it on
# every frame the three training stages used (worlds 11-28, 6660 frames), the learned whitening on
# pairs of frames of one place (revisits within 4 m, at least 30 s apart). Only data: and
# whitening: are read by fit-pca; the model's own preprocessing applies.
# Chosen on the validation worlds 103, 104 and 105 (docs/EXPERIMENTS.md, "Whitening").
data:
  - {kind: sim, preset: demo, seed: 11, sensor: vlp16, step: 4}
  - {kind: sim, preset: demo, seed: 12, sensor: hdl32, step: 4}
  - {kind: sim, preset: demo, seed: 13, sensor: os1_64, step: 4}
  - {kind: sim, preset: demo, seed: 14, sensor: vlp16, step: 4}
  - {kind: sim, preset: demo, seed: 15, sensor: hdl32, step: 4}
  - {kind: sim, preset: demo, seed: 16, sensor: os1_64, step: 4}
  - {kind: sim, preset: demo, seed: 17, sensor: vlp16, step: 5}
  - {kind: sim, preset: demo, seed: 18, sensor: hdl32, step: 5}
  - {kind: sim, preset: demo, seed: 19, sensor: os1_64, step: 5}
  - {kind: sim, preset: demo, seed: 20, sensor: livox_avia, step: 5}
  - {kind: sim, preset: demo, seed: 21, sensor: vlp16, step: 5}
  - {kind: sim, preset: demo, seed: 22, sensor: os1_64, step: 5}
  - {kind: sim, preset: demo, seed: 23, sensor: vlp16, step: 6}
  - {kind: sim, preset: demo, seed: 24, sensor: hdl32, step: 6}
  - {kind: sim, preset: demo, seed: 25, sensor: os1_64, step: 6}
  - {kind: sim, preset: demo, seed: 26, sensor: livox_avia, step: 6}
  - {kind: sim, preset: demo, seed: 27, sensor: livox_avia, step: 6}
  - {kind: sim, preset: demo, seed: 28, sensor: os1_64, step: 6}
whitening:
  method: learned
  pair_radius_m: 4.0
  min_pair_time_gap_s: 30.0
  shrinkage: 1.0e-3

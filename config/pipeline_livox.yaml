# Pipeline settings for a forward-looking non-repetitive scanner (Livox Avia / Mid-70 style):
# one sweep covers only part of the field of view, and a different part in the next sweep, so
# each keyframe is described from its last 4 sweeps merged through odometry (0.4 s at 10 Hz).
# `salsa replay BAG --config config/pipeline_livox.yaml`; on the node,
# `--ros-args -p descriptor:=salsa -p keyframes.accumulate_scans:=4`. Other settings: defaults.
descriptor: salsa
keyframes:
  accumulate_scans: 4

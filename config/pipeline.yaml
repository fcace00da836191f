# salsa_core pipeline settings (overrides of the defaults in salsa_core/config/).
# `salsa replay ... --config config/pipeline.yaml`; every run writes the full effective config
# beside its results. Units are in the names: _m metres, _deg degrees, _s seconds.
descriptor: scan_context      # scan_context | salsa
odometry:
  voxel_size_m: 1.0
  max_range_m: 100.0
  deskew: true
keyframes:
  min_distance_m: 2.0
  min_rotation_deg: 15.0
database:
  top_k: 5                    # Scan Context's candidates; SALSA takes salsa_gates.rerank_top_k (20)
  exclude_recent_s: 30.0
pose_graph:
  robust_kernel: cauchy

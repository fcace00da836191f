"""Metrics: retrieval (recall@k, MRR, F1max), trajectories (ATE, RPE, KITTI), 6-DoF
localisation, and accepted loops against ground truth."""

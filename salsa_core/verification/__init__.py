"""Loop verification: which retrieval candidates become loop factors, with which relative pose.

Modules, in the order a candidate meets them:
- base: the Verifier protocol (``verify(query, candidates, T_match_query_odom) -> [LoopDecision]``).
- spectral_gv: SpectralGV re-ranking on keypoints + local features (SALSA).
- matching, sampling, ransac, kabsch: mutual nearest neighbours in feature space, uniform
  subsampling and vectorised 3-point RANSAC.
- icp: point-to-plane / point-to-point ICP and alignment quality.
- gates: post-ICP, odometry-agreement and ambiguity gates shared by both verifiers.
- icp_verifier (Scan Context baseline) and salsa_verifier (SALSA): the two Verifier classes.
- session_loops: loops to another session held back until nearby keyframes confirm them.
- loop_acceptance: verifier -> confirmation -> ``max_accepted``, the decisions the pose graph takes.
- fpfh: hand-crafted local features standing in for SALSA's where no trained model exists.

The SALSA modules import torch; ``salsa_core.verification.icp_verifier`` does not.
"""

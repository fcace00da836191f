"""Loop verification: which retrieval candidates become loop factors, with which relative pose.

Modules, in the order a candidate meets them:
- base: the Verifier protocol (``verify(query, candidates, T_match_query_odom) -> [LoopDecision]``).
- spectral_gv: SpectralGV re-ranking on keypoints + local features (SALSA).
- matching, ransac, kabsch: mutual nearest neighbours and vectorised 3-point RANSAC.
- icp: point-to-plane / point-to-point ICP and alignment quality.
- gates: post-ICP and odometry-agreement gates shared by both verifiers.
- icp_verifier (Scan Context baseline) and salsa_verifier (SALSA): the two Verifier classes.

The SALSA modules import torch; ``salsa_core.verification.icp_verifier`` does not.
"""

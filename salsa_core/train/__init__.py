"""SALSA training: datasets with poses, triplets and hard negative mining, losses, trainer, PCA.

The data flow, one module per step:
- datasets.py: ScanSequence (scans + T_world_sensor poses), ArraySequence, KittiScanSequence,
  TrainingSet; bag_data.py: bags with a reference trajectory, or KISS-ICP odometry as weak labels;
  sources.py: the ``data:`` recipe of a TrainConfig and ``run_training``.
- triplets.py: positives / negatives from the poses; mining.py: partial hard negative mining.
- augmentation.py, correspondences.py, batches.py: augmented, voxelized triplet batches with
  corresponding voxels from the relative pose.
- losses.py: triplet loss and the local hardest-contrastive loss.
- trainer.py: Adam + one-cycle, checkpoints (checkpoint.py), CSV log and curves (curves.py),
  torchrun data parallelism (distributed.py).
- pca.py: PCA whitening fitted on the training descriptors; evaluate.py: retrieval figures.
- toy.py: a tiny stand-in model and world for tests and benchmarks of the loop itself.
"""

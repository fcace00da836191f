"""Place descriptors: SALSA (learned, global + local) and the Scan Context baseline.

SALSA, stage by stage (files in data-flow order):
  preprocess.py        points -> zero/ground removal -> one point per voxel (VoxelizedCloud)
  sparse_tensor.py     voxels of one U-Net level and their cached neighbour maps (SparseLevel)
  sparse_conv.py       submanifold / strided / inverse sparse convolutions
  window_attention.py  cubic and radial window attention with relative position encoding
  sphereformer.py      the SphereFormer transformer block
  backbone.py          sparse U-Net -> 16-d local descriptor per voxel
  aggregator.py        attention pooling, token fuser, mixer -> 512-d global descriptor
  pca.py               PCA whitening -> 256-d
  model.py             SalsaModel (VoxelBatch -> SalsaOutput), its config, parameter count
  checkpoint.py        one-file checkpoints (config, weights, PCA, metadata)
  convert_upstream.py  import of the released SALSA checkpoint
  extractor.py         DescriptorExtractor.compute(points) -> SalsaDescriptor (the scan and its
                       turned query views, described in one pass)
  salsa_descriptor.py  SalsaDescriptor: compared through the closest view; SalsaView

Nothing is imported here, so that Scan Context users do not load torch.
"""

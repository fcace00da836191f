"""SALSA training settings: data, triplets and mining, losses, augmentation, optimisation.

Lengths are in metres (``_m``), angles in degrees (``_deg``), times in seconds (``_s``).
Defaults follow the upstream SALSA recipe (see design/SALSA_SPEC.md) unless a field says
otherwise. ``TrainConfig`` is the one object ``salsa_core.train.trainer.train`` needs.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import Field, model_validator

from salsa_core.config.base import Section


class TrainPreprocessConfig(Section):
    """How a raw scan becomes the network input (stored in the checkpoint; inference must match)."""

    voxel_size_m: float = Field(0.5, gt=0.01, le=5.0, description="input voxel size (m)")
    ground_height_m: float | None = Field(-1.5, ge=-10.0, le=10.0, description="points with z below this (sensor frame) are removed (m); None keeps all")
    crop_radius_m: float | None = Field(None, gt=1.0, le=1000.0, description="points farther than this from the sensor are removed (m); None = no crop")
    max_voxels: int | None = Field(None, ge=100, description="cap on input voxels per cloud (uniform subsample); None = no cap")


class TripletConfig(Section):
    """Positives, negatives and partial hard negative mining."""

    positive_radius_m: float = Field(2.0, gt=0.0, le=100.0, description="frames of the same place closer than this are positives (m)")
    negative_radius_m: float = Field(10.0, gt=0.0, le=1000.0, description="frames of the same place farther than this (or of another place) are negatives (m)")
    queries_per_subset: int = Field(1000, ge=1, le=1_000_000, description="queries mined together with one set of current-model descriptors")
    negatives_per_subset: int = Field(4000, ge=1, le=10_000_000, description="negatives sampled per subset, among which each query's hardest is taken")
    mining_margin: float = Field(0.1, ge=0.0, le=4.0, description="a query is kept only if its hardest negative is closer than its positive plus this (squared L2 of unit vectors)")
    mining_batch_size: int = Field(16, ge=1, le=4096, description="clouds per forward pass while computing mining descriptors")
    min_positive_time_gap_s: float = Field(0.0, ge=0.0, le=1e6, description="positives must be at least this far in time from the query (s); 0 allows neighbours in time")
    max_positive_time_gap_s: float | None = Field(None, gt=0.0, le=1e6, description="positives must be at most this far in time from the query (s); None = any time (weak labels set it)")
    max_negative_time_gap_s: float | None = Field(None, gt=0.0, le=1e6, description="negatives must come from the query's sequence within this time (s); None = any frame (weak labels set it: far in odometry is only trusted where drift is small)")
    self_positive: bool = Field(False, description="a query with no positive uses an independently augmented view of itself as its positive")

    @model_validator(mode="after")
    def _ordered(self) -> TripletConfig:
        if self.negative_radius_m < self.positive_radius_m:
            raise ValueError(
                f"negative_radius_m ({self.negative_radius_m}) must be at least positive_radius_m ({self.positive_radius_m})"
            )
        if self.max_positive_time_gap_s is not None and self.max_positive_time_gap_s <= self.min_positive_time_gap_s:
            raise ValueError("max_positive_time_gap_s must be larger than min_positive_time_gap_s")
        return self


class LossConfig(Section):
    """Global triplet loss plus the local hardest-contrastive consistency loss."""

    triplet_margin: float = Field(0.1, ge=0.0, le=4.0, description="triplet margin on squared L2 distances of unit descriptors")
    global_space: Literal["raw", "centred", "whitened"] = Field(
        "raw",
        description="where the triplet loss compares global descriptors: raw = the unit descriptors before PCA, which lie almost on one "
        "point (median squared distance ~1e-4, bench/bench_descriptor.py) far inside the margin; centred = those minus the batch mean, "
        "re-normalised; whitened = those centred and projected by the model's PCA whitening (the space retrieval compares), "
        "refitted on each subset's mining descriptors, which are whitened for mining too",
    )
    local_weight: float = Field(1.0, ge=0.0, le=100.0, description="weight of the local consistency loss added to the triplet loss")
    local_positive_margin: float = Field(0.1, ge=0.0, le=10.0, description="corresponding voxels' squared feature distance below this costs nothing")
    local_negative_margin: float = Field(2.0, ge=0.0, le=10.0, description="hardest non-corresponding feature distance (L2) above this costs nothing")
    local_negative_weight: float = Field(1.0, ge=0.0, le=100.0, description="weight of the negative term (mu_n)")
    correspondence_radius_m: float = Field(0.1, gt=0.0, le=5.0, description="voxels closer than this after the relative pose correspond (m)")
    negative_exclusion_radius_m: float = Field(1.0, ge=0.0, le=50.0, description="voxels closer than this to a voxel's true match are not its negatives (m)")
    max_positive_pairs: int = Field(1024, ge=1, le=1_000_000, description="corresponding pairs sampled per triplet for the local loss")
    hard_negative_samples: int = Field(1024, ge=1, le=1_000_000, description="voxels per cloud sampled as hardest-negative candidates")


class AugmentConfig(Section):
    """Random perturbations applied independently to every training cloud."""

    enabled: bool = Field(True, description="augment training clouds (mining descriptors are never augmented)")
    max_yaw_deg: float = Field(180.0, ge=0.0, le=180.0, description="uniform random yaw about the sensor z axis in [-max, max] (deg)")
    occlusion_probability: float = Field(0.5, ge=0.0, le=1.0, description="chance a cloud loses one random azimuth sector")
    max_occlusion_deg: float = Field(30.0, ge=0.0, le=360.0, description="widest removed sector (deg)")
    max_dropout: float = Field(0.2, ge=0.0, le=0.95, description="a uniform random fraction up to this of the points is dropped")
    noise_sigma_m: float = Field(0.02, ge=0.0, le=1.0, description="Gaussian noise per point coordinate (m)")
    max_height_jitter_m: float = Field(0.2, ge=0.0, le=5.0, description="uniform random sensor height change in [-max, max] (m)")


class FrozenBackboneConfig(Section):
    """Train the aggregator alone, on local features of a frozen backbone computed once per view.

    A training step on cached features costs about 1/29 of a full step per cloud (bench/bench_train.py:
    13.7 against 402 ms at 2500 voxels, one thread), so one CPU trains the global head for many
    epochs: mining describes every frame's cached scan as seen, and each training cloud is one of
    its cached views. The local loss does not apply (the local features are fixed).
    """

    enabled: bool = Field(False, description="freeze everything but the aggregator (and the PCA, fitted later) and train on cached local features")
    views: int = Field(
        3, ge=1, le=64,
        description="cached views per frame: the scan as seen plus views - 1 independently augmented copies (augment: section); "
        "training draws one per cloud, a self positive another than its query's",
    )


class WhiteningConfig(Section):
    """How ``salsa fit-pca`` fits the whitening of the global descriptors (salsa_core.descriptor.pca)."""

    method: Literal["pca", "learned"] = Field(
        "pca",
        description="pca: PCA whitening of the descriptors; learned: the supervised whitening of Radenovic et al., fitted on "
        "pairs of frames of one place (needs reference poses with revisits)",
    )
    pair_radius_m: float = Field(4.0, gt=0.0, le=100.0, description="learned: frames of one place closer than this form a pair (m)")
    min_pair_time_gap_s: float = Field(
        30.0, ge=0.0, le=1e6, description="learned: two frames of one sequence pair only this far apart in time or more, so that pairs are revisits (s)"
    )
    shrinkage: float = Field(
        1e-3, ge=0.0, le=10.0, description="learned: added to the pairs' difference covariance, as a fraction of its mean eigenvalue"
    )


class OptimConfig(Section):
    """Adam with a one-cycle cosine learning-rate schedule."""

    epochs: int = Field(50, ge=1, le=10_000, description="passes over every query")
    batch_size: int = Field(12, ge=1, le=4096, description="triplets per optimisation step (over all processes)")
    lr: float = Field(1e-3, gt=0.0, le=1.0, description="initial learning rate of the one-cycle schedule (max_lr / div_factor)")
    max_lr: float = Field(5e-3, gt=0.0, le=1.0, description="peak learning rate")
    pct_start: float = Field(0.3, gt=0.0, lt=1.0, description="fraction of the steps spent increasing the learning rate")
    final_div_factor: float = Field(1e4, ge=1.0, le=1e8, description="final learning rate is lr / this")
    weight_decay: float = Field(0.0, ge=0.0, le=1.0, description="Adam L2 weight decay")
    grad_clip_norm: float | None = Field(None, gt=0.0, le=1e6, description="clip the gradient norm to this; None = no clipping")

    @model_validator(mode="after")
    def _lr_order(self) -> OptimConfig:
        if self.max_lr < self.lr:
            raise ValueError(f"max_lr ({self.max_lr}) must be at least lr ({self.lr})")
        return self


class DataSourceConfig(Section):
    """One training sequence: a KITTI-format folder, a bag with a reference trajectory, a bag
    labelled by its own KISS-ICP odometry (weak labels), or a simulated drive rendered in memory."""

    kind: Literal["kitti", "bag", "bag_weak", "sim"] = Field(
        ..., description="kitti: velodyne/ + poses.txt + calib.txt; bag: bag + TUM reference; bag_weak: bag only, odometry as labels; sim: a simulated drive"
    )
    path: str | None = Field(None, min_length=1, description="KITTI sequence folder, or bag folder / file (not for sim)")
    reference: str | None = Field(None, description="TUM trajectory of the clouds' frame (kind bag only)")
    topic: str = Field("/points", min_length=1, description="PointCloud2 topic (bags)")
    name: str | None = Field(None, description="sequence name; default the folder / bag name (sim: preset, sensor and seed)")
    place: str | None = Field(None, description="sequences with the same place share one world frame; default the name")
    max_points: int | None = Field(None, ge=100, description="per-cloud point cap when reading bags; None = all")
    preset: str = Field("demo", min_length=1, description="sim: simulation preset (demo, corridor)")
    seed: int = Field(0, ge=0, description="sim: world, route and noise seed")
    sensor: str | None = Field(None, description="sim: sensor preset (vlp16, hdl32, hdl64, os1_64, os1_128, livox_avia); None = the preset's")
    step: int = Field(1, ge=1, le=1000, description="sim: render every step-th sweep of the drive")
    accumulate: int = Field(
        1, ge=1, le=50,
        description="each cloud merged with the scans just before it through the poses, this many in all, as the pipeline's "
        "keyframes.accumulate_scans does (scans; sim renders every sweep, then keeps every step-th); 1 = single scans",
    )
    overrides: dict[str, Any] = Field(default_factory=dict, description="sim: SimulationConfig overrides (nested keys), applied after seed and sensor")

    @model_validator(mode="after")
    def _fields_match_kind(self) -> DataSourceConfig:
        if (self.kind == "bag") != (self.reference is not None):
            raise ValueError("a reference trajectory is required for kind 'bag' and only allowed there (use 'bag_weak' without one)")
        if (self.kind == "sim") == (self.path is not None):
            raise ValueError(f"kind {self.kind!r}: " + ("a simulated drive takes no path" if self.kind == "sim" else "give the path of the folder or bag"))
        return self


RESUMABLE_CHANGES = ("device", "num_threads", "render_workers", "describe_workers", "checkpoint_every_subsets", "keep_checkpoints", "progress", "distributed_backend", "whitening")
"""TrainConfig fields a resumed run may change: where and how it runs, and the whitening that
``salsa fit-pca`` reads after it. The others make up its recipe."""


def training_recipe(config: dict[str, Any]) -> dict[str, Any]:
    """A TrainConfig's JSON dump (``model_dump(mode="json")``, as checkpoints store it) without the
    fields in :data:`RESUMABLE_CHANGES`: two runs with the same recipe train the same steps."""
    return {key: value for key, value in config.items() if key not in RESUMABLE_CHANGES}


class TrainConfig(Section):
    """Everything one training run needs besides its data and model."""

    seed: int = Field(0, ge=0, le=2**31 - 1, description="seed of every random choice (shuffling, mining samples, augmentation)")
    device: str = Field("cpu", pattern=r"^(cpu|cuda(:\d+)?)$", description="torch device; under torchrun each process uses cuda:LOCAL_RANK")
    num_threads: int | None = Field(None, ge=1, le=256, description="torch CPU threads per process; None = torch default")
    render_workers: int = Field(
        0,
        ge=0,
        le=256,
        description="processes that render the simulated drives of data (0 = one per CPU core; 1 = none, the training process renders them; the clouds are the same whatever the number; under torchrun each process renders the whole recipe, 0 = one per core of its share of the node's cores)",
    )
    describe_workers: int = Field(
        0,
        ge=0,
        le=256,
        description="processes that describe the frames of each mining pass, and with frozen_backbone cache its local features, on the CPU (0 = one per CPU core; 1 = none, the training process does it; the results are the same whatever the number; under torchrun per process, 0 = one per core of its share of the node's cores; unused on CUDA)",
    )
    checkpoint_every_subsets: int = Field(1, ge=1, le=1_000_000, description="write a resumable checkpoint after this many mined subsets")
    keep_checkpoints: int = Field(3, ge=1, le=1000, description="periodic checkpoints kept on disk (the final one is always kept)")
    progress: bool = Field(True, description="show a tqdm progress bar with the running losses (rank 0 only)")
    distributed_backend: Literal["auto", "gloo", "nccl"] = Field("auto", description="torch.distributed backend under torchrun; auto = nccl on CUDA, gloo on CPU")
    model: dict[str, Any] = Field(
        default_factory=dict,
        description="overrides of SalsaModelConfig fields (e.g. channels, num_tokens); unknown keys are refused when the model is built",
    )
    init_weights: str | None = Field(
        None, description="start from the weights of this model checkpoint or training state (fine-tuning, e.g. salsa_core/weights/salsa.pt) instead of random ones; its architecture must be config.model's"
    )
    data: list[DataSourceConfig] = Field(default_factory=list, description="training sequences used by run_training (the data recipe)")
    weak_positive_window_s: float = Field(10.0, gt=0.0, le=1e5, description="with any bag_weak source: positives come from within this time of the query, where odometry drift is small (s)")
    weak_negative_window_s: float = Field(60.0, gt=0.0, le=1e5, description="with any bag_weak source: negatives come from within this time of the query, so a drifted revisit is never a negative (s)")
    preprocess: TrainPreprocessConfig = TrainPreprocessConfig()
    triplets: TripletConfig = TripletConfig()
    loss: LossConfig = LossConfig()
    augment: AugmentConfig = AugmentConfig()
    frozen_backbone: FrozenBackboneConfig = FrozenBackboneConfig()
    optim: OptimConfig = OptimConfig()
    whitening: WhiteningConfig = WhiteningConfig()

    @model_validator(mode="after")
    def _self_positive_view(self) -> TrainConfig:
        if self.frozen_backbone.enabled and self.triplets.self_positive and self.frozen_backbone.views < 2:
            raise ValueError("triplets.self_positive with a frozen backbone needs frozen_backbone.views >= 2 (a self positive is another view of its query)")
        return self

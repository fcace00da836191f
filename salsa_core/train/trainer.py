"""The SALSA training loop: mine a subset, train on its triplets, checkpoint, repeat.

Each epoch shuffles the queries and splits them into subsets of ``queries_per_subset``. For a
subset: the current model describes the subset's queries, one positive per query and a sample
of negatives; every query keeps its hardest negative if that violates the margin (see
:mod:`salsa_core.train.mining`); the kept triplets are trained in batches of ``batch_size``
with Adam under a one-cycle schedule. The schedule advances one step per ``batch_size``
queries of the subset, trained or skipped, so its length is known before training starts.

Every random choice is seeded from ``(seed, epoch, subset, batch, rank)``, so a run resumed from
a checkpoint (written between subsets) continues exactly as the uninterrupted run would. A run
given a :class:`~salsa_core.stopping.StopRequest` (a time limit, SIGINT, SIGTERM) stops
after the step where it asks, writing a checkpoint that also holds the subset's mined triplets
and torch's random states, so that resuming it is exact too; asked during a subset's mining, it
stops there and the checkpoint is the subset's start (a time limit only once the call has
trained a step, so that every call makes progress).

With ``frozen_backbone.enabled`` only the aggregator trains, with the triplet loss alone, on local
features cached once per view (:mod:`salsa_core.train.feature_cache`); mining describes the cached
scans as seen. Subsets, schedule, checkpoints and logs are the same.
"""

from __future__ import annotations

import logging
import math
import warnings
from contextlib import nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.nn.parallel import DistributedDataParallel
from tqdm import tqdm

from salsa_core.config.io import dump_config
from salsa_core.config.train import RESUMABLE_CHANGES, TrainConfig, training_recipe
from salsa_core.descriptor.checkpoint import load_checkpoint, load_weights
from salsa_core.descriptor.model import SalsaModelConfig, build_model
from salsa_core.stopping import StopRequest
from salsa_core.train.batches import TripletBatch, build_triplet_batch
from salsa_core.train.checkpoint import (
    SubsetResume,
    TrainProgress,
    TrainState,
    load_train_state,
    model_config_of,
    periodic_checkpoints,
    periodic_path,
    prune_checkpoints,
    save_train_state,
)
from salsa_core.train.curves import StepRecord, TrainingLog, plot_curves
from salsa_core.train.datasets import TrainingSet
from salsa_core.train.distributed import (
    DistributedContext,
    all_true,
    gather_objects,
    gather_rows,
    init_distributed,
    mean_over_processes,
    shard,
    shutdown_distributed,
)
from salsa_core.train.feature_cache import (
    CachedPick,
    LocalFeatureCache,
    cache_local_features,
    cached_picks_loss,
    describe_cached,
    draw_cached_triplets,
)
from salsa_core.train.frame_descriptors import DescriptionInterrupted, describe_frames
from salsa_core.train.losses import hardest_contrastive_loss, stacked_triplet_loss
from salsa_core.train.mining import MiningResult, Triplet, mine_triplets, plan_subset
from salsa_core.train.triplets import build_triplet_index

logger = logging.getLogger(__name__)

FINAL_CHECKPOINT = "final.pt"
_RUNNING_DECAY = 0.9  # exponential running mean of the losses shown on the progress bar


@dataclass(frozen=True)
class TrainResult:
    """What a training run produced.

    Attributes:
        out_dir: the run folder.
        checkpoint: the final training state (``out_dir/checkpoints/final.pt``); for a run stopped
            early, the periodic one that ``resume`` continues from.
        log_csv: one row per optimisation step.
        curves_png: the loss and learning-rate curves.
        steps: scheduler steps of the whole schedule.
        trained_steps: steps that ran an optimisation (others had no violating triplet).
        final_loss: mean total loss of the last epoch's trained steps (None when none trained).
        model: the trained model (unwrapped from DDP), on the training device.
        stopped: why the run stopped before the end of its schedule (a signal, the time limit);
            None when it finished. A stopped run writes no ``final.pt``.
    """

    out_dir: Path
    checkpoint: Path
    log_csv: Path
    curves_png: Path
    steps: int
    trained_steps: int
    final_loss: float | None
    model: nn.Module
    stopped: str | None = None


@dataclass(frozen=True)
class _Pause:
    """A subset left before its end because the run was asked to stop.

    Attributes:
        subset: what a mid-subset checkpoint holds; None when the stop came during the subset's
            mining, before any of its batches (the checkpoint is then the subset's start).
    """

    subset: SubsetResume | None


@dataclass(frozen=True)
class StepLosses:
    """Losses of one optimisation step (python floats)."""

    total: float
    triplet: float
    local: float
    local_pairs: float


def _subsets(queries: np.ndarray, config: TrainConfig, epoch: int) -> list[np.ndarray]:
    """The epoch's shuffled queries split into subsets of at most ``queries_per_subset``."""
    order = np.random.default_rng([config.seed, epoch]).permutation(queries)
    count = max(1, math.ceil(len(queries) / config.triplets.queries_per_subset))
    return np.array_split(order, count)


def _budget(subset: np.ndarray, batch_size: int) -> int:
    """Scheduler steps of one subset: one per ``batch_size`` queries."""
    return max(1, math.ceil(len(subset) / batch_size))


def _total_steps(queries: np.ndarray, config: TrainConfig) -> int:
    return sum(_budget(s, config.optim.batch_size) for e in range(config.optim.epochs) for s in _subsets(queries, config, e))


def make_optimizer(model: nn.Module, config: TrainConfig, total_steps: int) -> tuple[torch.optim.Optimizer, torch.optim.lr_scheduler.OneCycleLR]:
    """Adam over the trainable parameters and its one-cycle cosine schedule of ``total_steps``."""
    parameters = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.Adam(parameters, lr=config.optim.lr, weight_decay=config.optim.weight_decay)
    scheduler = torch.optim.lr_scheduler.OneCycleLR(
        optimizer,
        max_lr=config.optim.max_lr,
        total_steps=total_steps,
        pct_start=config.optim.pct_start,
        anneal_strategy="cos",
        div_factor=config.optim.max_lr / config.optim.lr,
        final_div_factor=config.optim.final_div_factor,
        cycle_momentum=False,
    )
    return optimizer, scheduler


def build_training_model(config: TrainConfig) -> nn.Module:
    """The SALSA model of ``config.model`` overrides, initialised from ``config.seed``, or with the
    weights of ``config.init_weights``.

    Raises:
        FileNotFoundError / CheckpointError: ``init_weights`` is missing, unreadable, or holds
            weights of another architecture (the mismatched keys are named).
    """
    model = build_model(SalsaModelConfig.from_dict(dict(config.model)), seed=config.seed)
    if config.init_weights is not None:
        loaded = load_checkpoint(config.init_weights)
        load_weights(model, loaded.model.state_dict(), config.init_weights)
        logger.info("training starts from the weights of %s (%s)", config.init_weights, loaded.metadata.trained_on)
    return model


def _unwrapped(model: nn.Module) -> nn.Module:
    """The model inside a DistributedDataParallel wrapper (or the model itself)."""
    return getattr(model, "module", model)


def batch_losses(model: nn.Module, batch: TripletBatch, config: TrainConfig, generator: torch.Generator) -> tuple[torch.Tensor, StepLosses]:
    """Forward a triplet batch and compute ``triplet + local_weight * local``.

    Returns:
        The total loss tensor (for backward) and its terms as floats.
    """
    output = model(batch.voxels)
    size = batch.size
    global_term = stacked_triplet_loss(output.raw_global, config.loss, _unwrapped(model).pca.weight)
    features = output.local_features_per_cloud()
    xyz = torch.split(batch.voxels.points, list(batch.voxels.cloud_sizes))
    local_terms = [
        hardest_contrastive_loss(features[i], xyz[i], features[size + i], xyz[size + i], batch.pairs[i], config.loss, generator)
        for i in range(size)
    ]
    local_term = torch.stack([term.total for term in local_terms]).mean()
    total = global_term + config.loss.local_weight * local_term
    pairs = float(np.mean([term.num_pairs for term in local_terms]))
    return total, StepLosses(float(total.detach()), float(global_term.detach()), float(local_term.detach()), pairs)


def _refit_whitening(model: nn.Module, raw: np.ndarray) -> np.ndarray:
    """Fit ``model.pca`` on a subset's (F, D) raw mining descriptors; returns them whitened (F, pca_dim).

    Every process fits on the same gathered descriptors, so the whitening stays identical.

    Raises:
        ValueError: F is not above the PCA output size.
    """
    pca_dim = model.pca.weight.shape[0]
    if raw.shape[0] <= pca_dim:
        raise ValueError(
            f"loss.global_space 'whitened' refits the {pca_dim}-d PCA on each subset's {raw.shape[0]} mining descriptors, which "
            f"must be more than {pca_dim}: raise triplets.queries_per_subset / negatives_per_subset, or use global_space 'centred'"
        )
    model.pca.fit(raw)
    with torch.no_grad():
        return model.pca(torch.from_numpy(raw).to(model.pca.weight)).cpu().numpy()


def _rng_state(device: torch.device) -> dict[str, torch.Tensor]:
    """torch's random state of this process: the CPU generator's, and the device's on CUDA."""
    state = {"cpu": torch.get_rng_state()}
    if device.type == "cuda":
        state["cuda"] = torch.cuda.get_rng_state(device)
    return state


def _set_rng_state(state: dict[str, torch.Tensor], device: torch.device) -> None:
    """Restore :func:`_rng_state`'s state; a state saved on another kind of device restores only
    the CPU generator (the rest of the subset then draws other drop-path masks)."""
    torch.set_rng_state(state["cpu"])
    if ("cuda" in state) != (device.type == "cuda"):
        logger.info("the interrupted subset ran on another kind of device; its random state is restored for the CPU only")
    elif "cuda" in state:
        torch.cuda.set_rng_state(state["cuda"], device)


def _batches(triplets: tuple[Triplet, ...], batch_size: int, world_size: int, rng: np.random.Generator) -> list[list[Triplet]]:
    """Shuffled batches of ``batch_size``; a last batch smaller than ``world_size`` is dropped."""
    order = [triplets[i] for i in rng.permutation(len(triplets))]
    batches = [order[i : i + batch_size] for i in range(0, len(order), batch_size)]
    return [b for b in batches if len(b) >= world_size]


class _Trainer:
    """One run's state; :func:`train` is the public entry point."""

    def __init__(
        self, config: TrainConfig, training_set: TrainingSet, out_dir: Path, model: nn.Module, context: DistributedContext, stop: StopRequest | None
    ):
        self.config = config
        self.stop = stop
        self.training_set = training_set
        self.out_dir = out_dir
        self.context = context
        self.checkpoints = out_dir / "checkpoints"
        self.model = model.to(context.device)
        self.index = build_triplet_index(training_set, config.triplets)
        self.queries = self.index.queries
        if self.queries.size == 0:
            raise ValueError(
                f"no frame has a positive within {config.triplets.positive_radius_m} m; "
                "use sequences with revisits or nearby frames, raise positive_radius_m, or set self_positive"
            )
        self.cache: LocalFeatureCache | None = None
        trained: nn.Module = self.model
        if config.frozen_backbone.enabled:
            for name, parameter in self.model.named_parameters():
                parameter.requires_grad_(name.startswith("aggregator."))
            self.cache = cache_local_features(
                self.model, training_set, config, context.device, progress=config.progress and context.is_main, workers=config.describe_workers
            )
            trained = self.model.aggregator
        self.total_steps = _total_steps(self.queries, config)
        self.optimizer, self.scheduler = make_optimizer(self.model, config, self.total_steps)
        self.network = trained
        if context.enabled:
            device_ids = [context.device.index] if context.device.type == "cuda" else None
            self.network = DistributedDataParallel(trained, device_ids=device_ids)
        self.progress = TrainProgress()
        self.pending: SubsetResume | None = None
        self.stopped: str | None = None
        self.first_step = 0  # progress.step when this call started training
        self.trained_steps = 0
        self.running: dict[str, float] = {}
        self.epoch_losses: list[float] = []

    def resume(self, metadata: dict[str, Any]) -> None:
        """Continue from ``out_dir``'s final checkpoint when the run has one (it then trains
        nothing more), else from its newest periodic checkpoint when there is one."""
        final = self.checkpoints / FINAL_CHECKPOINT
        found = [final] if final.is_file() else periodic_checkpoints(self.checkpoints)
        if not found:
            return
        state = load_train_state(found[-1], map_location=self.context.device)
        own = self.config.model_dump(mode="json")
        if training_recipe(state.train_config) != training_recipe(own):
            changed = sorted(key for key in training_recipe(own) if state.train_config.get(key) != own[key])
            raise ValueError(
                f"{found[-1]} was written with another TrainConfig (changed: {', '.join(changed) or 'fields removed'}); "
                "use a new out_dir, or pass resume=False to start over"
            )
        moved = {key: (state.train_config.get(key), own[key]) for key in RESUMABLE_CHANGES if state.train_config.get(key) != own[key]}
        if moved:
            logger.info("resuming with other run settings: %s", ", ".join(f"{key} {old} -> {new}" for key, (old, new) in moved.items()))
        if state.subset is not None and len(state.subset.rng_states) != self.context.world_size:
            processes = len(state.subset.rng_states)
            raise ValueError(
                f"{found[-1]} was written mid-subset by {processes} process(es) and this run has {self.context.world_size}; "
                f"resume it with torchrun --nproc_per_node {processes}, or delete it to resume from the checkpoint before it"
            )
        self.model.load_state_dict(state.model_state)
        self.optimizer.load_state_dict(state.optimizer_state)
        self.scheduler.load_state_dict(state.scheduler_state)
        self.progress = state.progress
        self.pending = state.subset
        self.epoch_losses = list(state.epoch_losses)
        self.trained_steps = int(state.metadata.get("trained_steps", 0))
        metadata.update({k: v for k, v in state.metadata.items() if k not in metadata})
        logger.info(
            "resumed from %s at epoch %d subset %d batch %d step %d",
            found[-1], self.progress.epoch, self.progress.subset, self.progress.batch, self.progress.step,
        )

    def _state(self, metadata: dict[str, Any], subset: SubsetResume | None = None) -> TrainState:
        return TrainState(
            model_state=self.model.state_dict(),
            model_config=model_config_of(self.model),
            optimizer_state=self.optimizer.state_dict(),
            scheduler_state=self.scheduler.state_dict(),
            progress=self.progress,
            train_config=self.config.model_dump(mode="json"),
            metadata={**metadata, "trained_steps": self.trained_steps, "total_steps": self.total_steps},
            subset=subset,
            epoch_losses=tuple(self.epoch_losses),
        )

    def _save_periodic(self, metadata: dict[str, Any], subset: SubsetResume | None = None) -> None:
        """Write the periodic checkpoint of the current progress (main process) and prune old ones."""
        if self.context.is_main:
            save_train_state(periodic_path(self.checkpoints, self.progress.step), self._state(metadata, subset))
            prune_checkpoints(self.checkpoints, self.config.keep_checkpoints)

    def _stop_reason(self) -> str | None:
        """Why the run stops now, agreed by every process (one process's reason stops them all)."""
        if self.stop is None:
            return None
        return self._agreed(self.stop.reason() is not None)

    def _agreed(self, stopping: bool) -> str | None:
        """Every process's say on ``stopping`` reduced: the reason when any of them stops, else None
        (called only with a ``stop``)."""
        if all_true(not stopping, self.context):
            return None
        self.stopped = self.stop.reason() or "another process stopped"
        return self.stopped

    def _interrupts_mining(self) -> bool:
        """Whether the stop ends a mining pass: a signal always (the run loses nothing: its state is
        still the subset's start), a time limit only once this call has trained a step, so that every
        call makes progress however short its limit."""
        if self.stop is None:
            return False
        if self.stop.signal_number is not None:
            return True
        return self.progress.step > self.first_step and self.stop.reason() is not None

    def _mine(self, subset: np.ndarray, rng: np.random.Generator) -> MiningResult | None:
        """Describe the subset's frames (a shard per process, gathered) and mine its triplets; None
        when a stop interrupted the description on any process.

        With ``loss.global_space: centred`` mining still compares the raw descriptors, so nearly
        every query passes the mining margin there: mining on descriptors centred on the subset
        trained worse (docs/EXPERIMENTS.md, "The 180° query view, and the training and retrieval variants")."""
        plan = plan_subset(self.index, subset, self.config.triplets.negatives_per_subset, rng)
        frames = plan.frames
        try:
            rows, interrupted = self._describe(shard(frames, self.context)), False
        except DescriptionInterrupted:
            rows, interrupted = np.zeros((0, 0), dtype=np.float32), True  # still joins the gather below
        descriptors = gather_rows(rows, len(frames), self.context)
        if self.stop is not None and self._agreed(interrupted) is not None:
            return None
        if self.config.loss.global_space == "whitened":
            descriptors = _refit_whitening(self.model, descriptors)
        return mine_triplets(plan, self.index, descriptors, frames, self.config.triplets.mining_margin)

    def _describe(self, frames: np.ndarray) -> np.ndarray:
        """(F, D) raw mining descriptors of ``frames`` (the scans as seen).

        Raises:
            DescriptionInterrupted: the stop ended the description (see ``_interrupts_mining``).
        """
        batch_size = self.config.triplets.mining_batch_size
        if self.cache is not None:
            return describe_cached(self.model.aggregator, self.cache, frames, batch_size, self.context.device)
        label = "mine" if self.config.progress and self.context.is_main else None
        return describe_frames(
            self.model, self.training_set, frames, self.config.preprocess, batch_size, self.context.device,
            progress=label, interrupted=self._interrupts_mining, workers=self.config.describe_workers,
        )

    def _prepare(self, share: list[Triplet], rng: np.random.Generator) -> TripletBatch | list[CachedPick] | None:
        """This process's share of a batch ready for the network (augmented and voxelized, or drawn
        from the cache), or None when none of it is usable."""
        if self.cache is not None:
            return draw_cached_triplets(self.cache, share, rng) or None
        return build_triplet_batch(
            self.training_set, share, self.config.preprocess, self.config.augment, self.config.loss.correspondence_radius_m, rng, self.context.device
        )

    def _losses(self, prepared: TripletBatch | list[CachedPick], generator: torch.Generator) -> tuple[torch.Tensor, StepLosses]:
        """The loss of a prepared share (:meth:`_prepare`)."""
        if self.cache is not None:
            loss = cached_picks_loss(self.network, self.cache, prepared, self.config, self.model.pca.weight, self.context.device)
            return loss, StepLosses(float(loss.detach()), float(loss.detach()), 0.0, 0.0)
        return batch_losses(self.network, prepared, self.config, generator)

    def _step(self, batch: list[Triplet], rng: np.random.Generator, generator: torch.Generator) -> StepLosses | None:
        """One optimisation step on this process's share of ``batch``; None when skipped everywhere.

        Every process agrees to skip before any of them runs the network: a DistributedDataParallel
        forward is a collective (it broadcasts the model's buffers, e.g. BatchNorm's statistics), so
        a forward on some processes only would hang them all.

        Each process's loss (a mean over its share) is weighed by ``world_size * share / batch``,
        so that DistributedDataParallel's mean of the gradients, and the logged mean of the losses,
        are those of the mean over the whole batch also when it does not split evenly.
        """
        share = batch[self.context.rank :: self.context.world_size]
        prepared = self._prepare(share, rng)
        if not all_true(prepared is not None, self.context):
            return None
        loss, terms = self._losses(prepared, generator)
        weight = self.context.world_size * len(share) / len(batch)
        self.optimizer.zero_grad(set_to_none=True)
        (loss * weight).backward()
        if self.config.optim.grad_clip_norm is not None:
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.config.optim.grad_clip_norm)
        self.optimizer.step()
        averaged = mean_over_processes(
            {"total": terms.total, "triplet": terms.triplet, "local": terms.local, "local_pairs": terms.local_pairs}, self.context, weight
        )
        return StepLosses(averaged["total"], averaged["triplet"], averaged["local"], averaged["local_pairs"])

    def _train_subset(
        self, epoch: int, index: int, subset: np.ndarray, log: TrainingLog | None, bar: tqdm | None, resumed: SubsetResume | None
    ) -> _Pause | None:
        """Mine a subset and train its batches, or with ``resumed`` (a mid-subset checkpoint's) train
        its batches from ``progress.batch`` on.

        Returns:
            None once the subset is done, or how it was left when the run was asked to stop: during
            its mining, or after a batch (``progress.batch`` then names the next one).
        """
        seed = (self.config.seed, epoch, index)
        if resumed is None:
            torch.manual_seed(int(np.random.default_rng([*seed, self.context.rank]).integers(2**31)))
            mined = self._mine(subset, np.random.default_rng([*seed, 0]))
            if mined is None:
                return _Pause(None)
            start = 0
        else:
            mined, start = resumed.mined, self.progress.batch
            _set_rng_state(resumed.rng_states[self.context.rank], self.context.device)
        batches = _batches(mined.triplets, self.config.optim.batch_size, self.context.world_size, np.random.default_rng([*seed, 1]))
        budget = _budget(subset, self.config.optim.batch_size)
        trained = min(budget, len(batches))
        self.network.train()
        for number in range(start, trained):
            rng = np.random.default_rng([*seed, 2, number, self.context.rank])
            generator = torch.Generator().manual_seed(int(rng.integers(2**31)))
            lr = self.scheduler.get_last_lr()[0]
            losses = self._step(batches[number], rng, generator)
            self._advance_schedule(1)
            self.progress = TrainProgress(epoch, index, self.progress.step + 1)
            if losses is not None:
                self._record(losses, epoch, index, lr, len(batches[number]), mined, log, bar)
            elif bar is not None:
                bar.update(1)
            if number + 1 < trained and self._stop_reason() is not None:
                self.progress = TrainProgress(epoch, index, self.progress.step, number + 1)
                return _Pause(SubsetResume(mined, gather_objects(_rng_state(self.context.device), self.context)))
        skipped_steps = budget - trained
        self._advance_schedule(skipped_steps)
        self.progress = TrainProgress(epoch, index, self.progress.step + skipped_steps)
        if bar is not None and skipped_steps:
            bar.update(skipped_steps)
        logger.debug("epoch %d subset %d: %d mined, %d skipped queries, %d idle steps", epoch, index, len(mined.triplets), mined.num_skipped, skipped_steps)
        return None

    def _advance_schedule(self, steps: int) -> None:
        """Step the one-cycle schedule ``steps`` times, trained batches and skipped ones alike.

        A skipped batch (no hard negative) takes no optimizer step but keeps its place in the
        schedule, so torch's warning about a scheduler step before the first optimizer step is
        expected when a run's first batches are skipped, and is silenced here only.
        """
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=r"Detected call of `lr_scheduler\.step\(\)` before `optimizer\.step\(\)`")
            for _ in range(steps):
                self.scheduler.step()

    def _record(
        self, losses: StepLosses, epoch: int, index: int, lr: float, triplets: int, mined: MiningResult, log: TrainingLog | None, bar: tqdm | None
    ) -> None:
        """Count a trained step: running losses, the CSV log row, the progress bar."""
        self.trained_steps += 1
        self.epoch_losses.append(losses.total)
        for key, value in (("loss", losses.total), ("triplet", losses.triplet), ("local", losses.local)):
            self.running[key] = value if key not in self.running else _RUNNING_DECAY * self.running[key] + (1 - _RUNNING_DECAY) * value
        if log is not None:
            log.append(
                StepRecord(
                    step=self.progress.step, epoch=epoch, subset=index, lr=lr, loss=losses.total,
                    triplet_loss=losses.triplet, local_loss=losses.local, triplets=triplets,
                    local_pairs=losses.local_pairs, mined=len(mined.triplets), skipped=mined.num_skipped,
                )
            )
        if bar is not None:
            bar.set_postfix({k: f"{v:.4f}" for k, v in self.running.items()} | {"mined": len(mined.triplets)})
            bar.update(1)

    def _train_epochs(self, metadata: dict[str, Any], log: TrainingLog | None, bar: tqdm | None) -> str | None:
        """Train from ``progress`` to the end of the schedule; returns why it stopped early, or None."""
        since_checkpoint = 0
        for epoch in range(self.progress.epoch, self.config.optim.epochs):
            first = self.progress.subset if epoch == self.progress.epoch else 0
            if first == 0 and self.pending is None:  # a new epoch, not the rest of a resumed one
                self.epoch_losses = []
            subsets = _subsets(self.queries, self.config, epoch)
            for index in range(first, len(subsets)):
                resumed, self.pending = self.pending, None
                paused = self._train_subset(epoch, index, subsets[index], log, bar, resumed)
                if paused is not None:
                    self._save_periodic(metadata, paused.subset)
                    return self.stopped
                following = (epoch, index + 1) if index + 1 < len(subsets) else (epoch + 1, 0)
                self.progress = TrainProgress(*following, self.progress.step)
                since_checkpoint += 1
                finished = following[0] >= self.config.optim.epochs
                reason = None if finished else self._stop_reason()
                if since_checkpoint >= self.config.checkpoint_every_subsets or reason is not None:
                    self._save_periodic(metadata)
                    since_checkpoint = 0
                if reason is not None:
                    return reason
            if bar is not None:
                bar.write(f"epoch {epoch + 1}/{self.config.optim.epochs}: mean loss {np.mean(self.epoch_losses) if self.epoch_losses else float('nan'):.4f}")
        return None

    def run(self, metadata: dict[str, Any]) -> TrainResult:
        main = self.context.is_main
        log_csv = self.out_dir / "train_log.csv"
        log = TrainingLog(log_csv, resume_step=self.progress.step) if main else None
        bar = tqdm(total=self.total_steps, initial=self.progress.step, desc="train", unit="step") if main and self.config.progress else None
        self.first_step = self.progress.step
        try:
            stopped = self._train_epochs(metadata, log, bar)
        finally:
            if bar is not None:
                bar.close()
        checkpoint = self.checkpoints / FINAL_CHECKPOINT if stopped is None else periodic_path(self.checkpoints, self.progress.step)
        curves = self.out_dir / "train_curves.png"
        if main:
            if stopped is None:
                save_train_state(checkpoint, self._state(metadata))
            else:
                logger.warning("training stopped at step %d of %d (%s); resumable from %s", self.progress.step, self.total_steps, stopped, checkpoint)
            plot_curves(log_csv, curves)
        return TrainResult(
            out_dir=self.out_dir,
            checkpoint=checkpoint,
            log_csv=log_csv,
            curves_png=curves,
            steps=self.total_steps,
            trained_steps=self.trained_steps,
            final_loss=float(np.mean(self.epoch_losses)) if self.epoch_losses else None,
            model=self.model,
            stopped=stopped,
        )


def train(
    config: TrainConfig,
    training_set: TrainingSet,
    out_dir: str | Path,
    model: nn.Module | None = None,
    resume: bool = True,
    metadata: dict[str, Any] | None = None,
    stop: StopRequest | None = None,
) -> TrainResult:
    """Train SALSA (or any model with its interface) on ``training_set``.

    Launch with ``torchrun --nproc_per_node N`` for data-parallel training (one process per
    GPU, or CPU processes on gloo); a plain call trains in this process.

    Args:
        config: the training settings; written to ``out_dir/train_config.yaml``.
        training_set: sequences with poses.
        out_dir: run folder: ``checkpoints/`` (periodic ``step_*.pt`` and ``final.pt``),
            ``train_log.csv``, ``train_curves.png``, ``train_config.yaml``.
        model: the network (``VoxelBatch -> SalsaOutput``); None builds ``SalsaModel`` from
            ``config.model`` and ``config.seed``.
        resume: continue from the newest checkpoint in ``out_dir`` if there is one: the final
            one of a finished run (nothing more is trained), else the newest periodic one.
        metadata: run description stored in every checkpoint (data recipe, command line).
        stop: when to stop before the end of the schedule (time limit; SIGINT and SIGTERM are
            caught while it trains); None = run to the end.

    Returns:
        Paths, step counts, the trained model and why it stopped early (if it did).

    Raises:
        ValueError: no frame has a positive, ``out_dir`` holds a checkpoint of another config, or
            one written mid-subset by another number of processes.
    """
    out_dir = Path(out_dir)
    context = init_distributed(config.device, config.distributed_backend)
    try:
        if config.num_threads is not None:
            torch.set_num_threads(config.num_threads)
        metadata = {"data": training_set.describe(), "seed": config.seed, "world_size": context.world_size, **(metadata or {})}
        trainer = _Trainer(config, training_set, out_dir, model if model is not None else build_training_model(config), context, stop)
        if resume:
            trainer.resume(metadata)
        if context.is_main:
            dump_config(config, out_dir / "train_config.yaml")
        with stop.signals_caught() if stop is not None else nullcontext():
            return trainer.run(metadata)
    finally:
        shutdown_distributed(context)

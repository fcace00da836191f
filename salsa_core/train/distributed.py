"""Data-parallel training through torch.distributed, launched by ``torchrun``.

``torchrun --nproc_per_node N ...`` (or a cluster launcher that sets the same environment:
``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``, ``MASTER_ADDR``, ``MASTER_PORT``) starts one process per
device; without those variables training runs in a single process. Every process mines the same
triplets (descriptors are computed on a shard each and gathered), then trains on its share of
each batch, its loss weighed by the share's size; DistributedDataParallel averages the gradients.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.distributed as dist

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class DistributedContext:
    """Where this process stands in a (possibly single-process) run.

    Attributes:
        rank: global process index, 0 for the main process.
        world_size: number of processes.
        local_rank: process index on this machine (selects the CUDA device).
        device: the torch device this process computes on.
    """

    rank: int
    world_size: int
    local_rank: int
    device: torch.device

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1


def _env_int(name: str, default: int) -> int:
    value = os.environ.get(name)
    if value is None:
        return default
    try:
        return int(value)
    except ValueError:
        raise ValueError(f"environment variable {name}={value!r} must be an integer (set by torchrun)") from None


def init_distributed(device: str = "cpu", backend: str = "auto") -> DistributedContext:
    """Join the process group when launched by torchrun; otherwise return a single-process context.

    Args:
        device: ``cpu`` or ``cuda[:k]``; under torchrun a CUDA run uses ``cuda:LOCAL_RANK``.
        backend: ``auto`` (nccl on CUDA, gloo on CPU), ``gloo`` or ``nccl``.

    Raises:
        ValueError: CUDA requested but not available, or nccl requested for a CPU run.
    """
    world_size = _env_int("WORLD_SIZE", 1)
    rank = _env_int("RANK", 0)
    local_rank = _env_int("LOCAL_RANK", 0)
    use_cuda = device.startswith("cuda")
    if use_cuda and not torch.cuda.is_available():
        raise ValueError(f"device {device!r} requested but CUDA is not available here; use device: cpu (or salsa train --device cpu)")
    if use_cuda:
        torch_device = torch.device(f"cuda:{local_rank}") if world_size > 1 else torch.device(device)
        torch.cuda.set_device(torch_device)
    else:
        torch_device = torch.device("cpu")
    if world_size > 1:
        chosen = ("nccl" if use_cuda else "gloo") if backend == "auto" else backend
        if chosen == "nccl" and not use_cuda:
            raise ValueError("the nccl backend needs CUDA devices; use distributed_backend: gloo for CPU training")
        if not dist.is_initialized():
            dist.init_process_group(backend=chosen, rank=rank, world_size=world_size)
        logger.info("distributed training: rank %d of %d on %s (%s)", rank, world_size, torch_device, chosen)
    return DistributedContext(rank=rank, world_size=world_size, local_rank=local_rank, device=torch_device)


def shutdown_distributed(context: DistributedContext) -> None:
    """Leave the process group (no-op for a single process)."""
    if context.enabled and dist.is_initialized():
        dist.destroy_process_group()


def shard(items: np.ndarray, context: DistributedContext) -> np.ndarray:
    """This process's contiguous share of ``items`` (``np.array_split`` order, rank by rank)."""
    return np.array_split(np.asarray(items), context.world_size)[context.rank]


def gather_rows(rows: np.ndarray, total: int, context: DistributedContext) -> np.ndarray:
    """Concatenate every process's ``rows`` (its :func:`shard` of ``total`` items) in rank order.

    Args:
        rows: (n_r, D) float32 rows of this process.
        total: number of items sharded.

    Returns:
        (total, D) float32 on every process.
    """
    if not context.enabled:
        return rows
    sizes = [len(part) for part in np.array_split(np.arange(total), context.world_size)]
    width = torch.tensor([rows.shape[1] if rows.ndim == 2 and len(rows) else 0], device=context.device)
    dist.all_reduce(width, op=dist.ReduceOp.MAX)
    padded = torch.zeros((max(sizes), int(width)), dtype=torch.float32, device=context.device)
    if len(rows):
        padded[: len(rows)] = torch.from_numpy(np.asarray(rows, dtype=np.float32)).to(context.device)
    gathered = [torch.empty_like(padded) for _ in range(context.world_size)]
    dist.all_gather(gathered, padded)
    return torch.cat([part[:size] for part, size in zip(gathered, sizes)]).cpu().numpy()


def all_true(flag: bool, context: DistributedContext) -> bool:
    """True when ``flag`` holds on every process (so that all of them take the same branch)."""
    if not context.enabled:
        return flag
    value = torch.tensor([1 if flag else 0], device=context.device)
    dist.all_reduce(value, op=dist.ReduceOp.MIN)
    return bool(value.item())


def gather_objects(value: Any, context: DistributedContext) -> list[Any]:
    """Every process's ``value`` (picklable), in rank order, on every process."""
    if not context.enabled:
        return [value]
    gathered: list[Any] = [None] * context.world_size
    dist.all_gather_object(gathered, value)
    return gathered


def mean_over_processes(values: dict[str, float], context: DistributedContext, weight: float = 1.0) -> dict[str, float]:
    """Average named scalars over the processes (for logging), each process's scaled by its
    ``weight`` (weights that sum to the number of processes give a weighted mean)."""
    if not context.enabled or not values:
        return values
    keys = sorted(values)
    tensor = torch.tensor([values[k] * weight for k in keys], dtype=torch.float64, device=context.device)
    dist.all_reduce(tensor)
    return {k: float(v) / context.world_size for k, v in zip(keys, tensor.tolist())}

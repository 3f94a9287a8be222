"""Multi-process training with torchrun / DistributedDataParallel, and per-sample RNG streams.

``torchrun --nproc_per_node=G -m odinseg train ...`` sets RANK / WORLD_SIZE / LOCAL_RANK /
MASTER_ADDR / MASTER_PORT; :func:`init_distributed` reads them and joins the process group
(nccl on CUDA, gloo on CPU). Without them training runs in one process.

Exact equivalence with one process on the concatenated batch rests on three things:
:class:`GlobalBatchSampler` cuts one global batch per step and hands rank r its slice, every
sample carries its own seed (its augmentations and point sampling depend on nothing else),
and the loss normalisers are summed over ranks (:mod:`odinseg.train.criterion`).
"""

from __future__ import annotations

import functools
import itertools
import os
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import torch
import torch.distributed as dist

from odinseg.errors import InputError


@dataclass(frozen=True)
class DistributedContext:
    """This process's place in the job."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1


def _env_int(name: str, default: int) -> int:
    value = os.environ.get(name)
    if value is None or value == "":
        return default
    try:
        return int(value)
    except ValueError:
        raise InputError(f"environment variable {name}: expected an integer, got {value!r}") from None


def init_distributed(device: str = "auto", *, backend: str | None = None,
                     timeout_s: float | None = None) -> DistributedContext:
    """Join the torchrun process group if the environment describes one.

    device: "auto" (CUDA when available, else CPU), "cpu", "cuda". Each process uses
    cuda:LOCAL_RANK on CUDA. Backend: nccl on CUDA, gloo on CPU, unless ``backend`` names
    one (``odinseg evaluate`` exchanges only CPU flags: gloo). timeout_s: how long a
    collective (a barrier) waits for the slowest rank (default: torch's).
    """
    world_size = _env_int("WORLD_SIZE", 1)
    rank = _env_int("RANK", 0)
    local_rank = _env_int("LOCAL_RANK", 0)
    if device not in ("auto", "cpu", "cuda"):
        raise InputError(f"device: expected auto, cpu or cuda, got {device!r}")
    use_cuda = torch.cuda.is_available() if device == "auto" else device == "cuda"
    if use_cuda and not torch.cuda.is_available():
        raise InputError("device: cuda requested but no CUDA device is available")
    if use_cuda:
        torch.cuda.set_device(local_rank)
        where = torch.device("cuda", local_rank)
    else:
        where = torch.device("cpu")
    if world_size > 1 and not dist.is_initialized():
        import datetime

        extra = {} if timeout_s is None else {"timeout": datetime.timedelta(seconds=timeout_s)}
        dist.init_process_group(backend=backend or ("nccl" if use_cuda else "gloo"), rank=rank,
                                world_size=world_size, **extra)
    return DistributedContext(rank=rank, world_size=world_size, local_rank=local_rank, device=where)


def shutdown_distributed() -> None:
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def all_reduce_sum(tensor: torch.Tensor) -> None:
    """Sum ``tensor`` over all processes, in place (no-op in one process)."""
    if dist.is_available() and dist.is_initialized():
        dist.all_reduce(tensor, op=dist.ReduceOp.SUM)


def barrier() -> None:
    if dist.is_available() and dist.is_initialized():
        dist.barrier()


def wrap_model(model: torch.nn.Module, context: DistributedContext) -> torch.nn.Module:
    """DistributedDataParallel around ``model`` when running several processes.

    ``find_unused_parameters``: a 2D batch leaves the 3D layers unused.
    """
    if not context.distributed:
        return model
    device_ids = [context.device.index] if context.device.type == "cuda" else None
    return torch.nn.parallel.DistributedDataParallel(model, device_ids=device_ids,
                                                     find_unused_parameters=True)


def derive_seed(*keys: int) -> int:
    """A 63-bit seed that is a pure function of integer ``keys`` (numpy SeedSequence)."""
    state = np.random.SeedSequence([int(k) & 0xFFFFFFFF for k in keys] + [len(keys)]).generate_state(2)
    return int((int(state[0]) << 31) ^ int(state[1])) & ((1 << 63) - 1)


@dataclass(frozen=True)
class SampleKey:
    """What a dataset needs to build one training sample deterministically."""

    index: int  # dataset item
    seed: int  # the sample's own RNG stream (augmentation, view choice, point sampling)
    num_views: int  # views to keep after camera drop (0 = all)


class GlobalBatchSampler:
    """Infinite stream of global batches, each cut into per-rank slices (a DataLoader batch sampler).

    Global batch k holds ``batch_size * world_size`` items of an endless sequence of seeded
    epoch permutations; rank r takes items ``[r*batch_size, (r+1)*batch_size)``. Sample seeds
    and the per-batch camera-drop count depend only on (seed, k, position), so a run with G
    processes sees exactly the samples of one process with a G times larger batch, and
    resuming at batch k (``start``) continues the same stream.

    camera_drop: (probability, max_views): with that probability a batch keeps
    n ~ U{1..max_views} views per scene, else all (num_views = 0).
    """

    def __init__(self, dataset_size: int, batch_size: int, *, seed: int, rank: int = 0,
                 world_size: int = 1, start: int = 0, camera_drop: tuple[float, int] = (0.0, 0)):
        if dataset_size <= 0:
            raise InputError("dataset: expected at least one training item, got none")
        if batch_size <= 0:
            raise InputError(f"batch_size: expected a positive integer, got {batch_size}")
        self.dataset_size = dataset_size
        self.batch_size = batch_size
        self.seed = seed
        self.rank = rank
        self.world_size = world_size
        self.start = start
        self.camera_drop = camera_drop

    @functools.lru_cache(maxsize=4)  # noqa: B019 (a few epochs per sampler, freed with it)
    def _epoch_order(self, epoch: int) -> np.ndarray:
        return np.random.default_rng(derive_seed(self.seed, 1, epoch)).permutation(self.dataset_size)

    def _item(self, flat: int) -> int:
        epoch, offset = divmod(flat, self.dataset_size)
        return int(self._epoch_order(epoch)[offset])

    def batch(self, k: int) -> list[SampleKey]:
        """This rank's slice of global batch ``k``."""
        probability, max_views = self.camera_drop
        rng = np.random.default_rng(derive_seed(self.seed, 2, k))
        num_views = int(rng.integers(1, max_views + 1)) if max_views > 0 and rng.random() < probability else 0
        global_size = self.batch_size * self.world_size
        first = k * global_size + self.rank * self.batch_size
        return [SampleKey(index=self._item(first + j),
                          seed=derive_seed(self.seed, 3, k, self.rank * self.batch_size + j),
                          num_views=num_views) for j in range(self.batch_size)]

    def __iter__(self) -> Iterator[list[SampleKey]]:
        """Batches ``start, start + 1, ...`` (the caller counts what it consumed: DataLoader
        workers prefetch ahead)."""
        for k in itertools.count(self.start):
            yield self.batch(k)

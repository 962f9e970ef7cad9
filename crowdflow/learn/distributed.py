"""Training across processes: `crowdflow train` under `torchrun --nproc-per-node N` (torch.distributed).

Under torchrun (WORLD_SIZE > 1 in the environment) every rank runs the same training: the same
seed, so the same model, the same epochs and the same clips drawn for each epoch. Each batch's
clips are dealt out over the ranks (rank r takes clips r, r + N, ...; the union is the batch of a
single process), each rank's loss is summed over its clips, and the gradients of the sum are
all-reduced (SUM) and divided by the batch's count of clips, so every rank takes the optimiser
step a single process takes on the whole batch, up to float summation order.

Why an explicit all-reduce rather than DistributedDataParallel: the model is never called through
its `forward` (the engine's rollout calls its networks from inside the MPM time loop), the
trainable parameter set changes between the staged schedule's stages (requires_grad toggled), and
a rank may have no clip with observed frames in a batch; DDP's reducer expects one forward per
backward over a fixed set of parameters that every rank uses. The all-reduce of all trainable
gradients after each backward is what DDP does, without those assumptions.

Validation and the CVAE stage run whole on every rank (the same numbers everywhere, no speed-up):
the batch loss is what is sharded. Only rank 0 writes: `RankStore` gives the other ranks the
shared cache to read and a private scratch folder (removed at exit) to write, and each key's
lock is followed by a barrier, so every rank agrees whether the entry is already there.
Backend: gloo on CPU, nccl on CUDA (each rank on the device of its LOCAL_RANK).
"""

from __future__ import annotations

import atexit
import contextlib
import os
import shutil
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import torch

from crowdflow.cache.store import Entry, Store


@dataclass(frozen=True)
class Ranks:
    """This process's place among the training processes (rank 0 of 1: no distribution)."""

    rank: int = 0
    world: int = 1

    @property
    def writer(self) -> bool:
        """Rank 0 writes the checkpoint, the cache entry and -o; the others write nothing there."""
        return self.rank == 0

    def mine(self, n: int) -> list[int]:
        """Indices of a batch of n clips this rank computes: rank, rank + world, ..."""
        return list(range(self.rank, n, self.world))

    def barrier(self) -> None:
        if self.world > 1:
            torch.distributed.barrier()

    def sync(self, model: torch.nn.Module) -> None:
        """Rank 0's parameters and buffers on every rank (the same seed gives them already; this makes sure)."""
        if self.world == 1:
            return
        with torch.no_grad():
            for t in list(model.parameters()) + list(model.buffers()):
                torch.distributed.broadcast(t.data, src=0)

    def backward(self, model: torch.nn.Module, total: torch.Tensor, count: int) -> tuple[float, int, bool]:
        """Gradients of (sum of every rank's `total`) / (every rank's `count` summed), on every rank.

        Args:
            total: this rank's summed clip loss (0-d; no graph where it has no clip).
            count: how many of this rank's clips count.
        Returns:
            (the batch's summed loss, its count of clips, whether there are gradients to step on), the
            same on every rank; one process: exactly `(total / count).backward()`.
        """
        has_grad = bool(count) and total.requires_grad
        if self.world == 1:
            if has_grad:
                (total / count).backward()
            return float(total.detach()), count, has_grad
        dev = total.device
        stats = torch.tensor([float(total.detach()), float(count), float(has_grad)], dtype=torch.float64, device=dev)
        torch.distributed.all_reduce(stats)
        n, any_grad = int(stats[1]), bool(stats[2] > 0)
        if has_grad:
            (total / n).backward()
        if any_grad:
            for p in model.parameters():
                if p.requires_grad:
                    if p.grad is None:
                        p.grad = torch.zeros_like(p)
                    torch.distributed.all_reduce(p.grad)
        return float(stats[0]), n, any_grad


_current = Ranks()


def current() -> Ranks:
    return _current


def init(device: str = "cpu") -> Ranks:
    """The process group of a torchrun launch (WORLD_SIZE > 1), joined once; Ranks() otherwise."""
    global _current
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return _current
    if not torch.distributed.is_initialized():
        cuda = str(device).startswith("cuda")
        if cuda:
            torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
        torch.distributed.init_process_group(backend="nccl" if cuda else "gloo")
        _current = Ranks(rank=torch.distributed.get_rank(), world=torch.distributed.get_world_size())
    return _current


class RankStore(Store):
    """The cache as one rank sees it: rank 0 the shared cache; the others read it and write scratch.

    Each key's lock is followed by a barrier of every rank, so the entry every rank then looks up is
    the one rank 0 sees under its lock (no other process can commit that key meanwhile).
    """

    def __init__(self, shared: Store, ranks: Ranks) -> None:
        self.shared, self.ranks = shared, ranks
        if ranks.writer:
            root = shared.root
        else:
            root = Path(tempfile.mkdtemp(prefix=f"crowdflow-rank{ranks.rank}-"))
            atexit.register(shutil.rmtree, root, True)
        super().__init__(root)

    def load(self, stage: str, key: str, *, deep: bool = False, fast: bool = True) -> Entry | None:
        return self.shared.load(stage, key, deep=deep, fast=fast)

    def entries(self, stage: str | None = None) -> list[Entry]:
        return self.shared.entries(stage)

    @contextlib.contextmanager
    def lock(self, stage: str, key: str) -> Iterator[None]:
        if self.ranks.writer:
            with super().lock(stage, key):
                self.ranks.barrier()
                yield
        else:
            self.ranks.barrier()
            yield


def for_this_rank(store: Store, output: Path | None, device: str = "cpu") -> tuple[Store, Path | None]:
    """The store and `-o` of this rank: as given on rank 0 (or without torchrun), else RankStore and none.

    Ranks other than 0 also print nothing (the console is quiet), so the terminal shows rank 0's lines.
    """
    ranks = init(device)
    if ranks.world == 1:
        return store, output
    if not ranks.writer:
        from crowdflow import ui

        ui.console.quiet = True
    return RankStore(store, ranks), output if ranks.writer else None

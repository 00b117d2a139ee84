"""Training on several processes under ``torchrun`` (PyTorch DistributedDataParallel).

Why: a course project that outgrows one laptop reaches for the engine it already has;
``torchrun --nproc_per_node N -m labkit train ...`` runs :func:`labkit.training.train` in N
processes. Each takes a share of every batch (the global batch stays the recipe's), gradients are
averaged by DDP (gloo on the CPU, nccl on GPUs), and only rank 0 validates, writes checkpoints
and history, and prints. A plain ``python -m labkit train`` never touches any of this.

What differs from one process: BatchNorm normalizes each share with its own statistics (PyTorch's
SyncBatchNorm runs on GPUs only), so losses agree closely but not bit for bit.

On the CPU the processes share the machine's cores: each runs ``cores // local processes`` threads
(:func:`cpu_threads`), whatever thread counts the environment asks for. Measured on a 2-core
machine: two processes that each kept the notebooks' 2 MKL threads took 9 s per epoch of a tiny run
that takes 0.7 s with one thread each.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist

__all__ = ["Group", "cpu_threads", "join", "leave"]


@dataclass(frozen=True)
class Group:
    """This process's place among the training processes (rank 0 of 1 without torchrun)."""

    rank: int = 0
    size: int = 1

    @property
    def main(self) -> bool:
        """The process that validates, saves and prints."""
        return self.rank == 0

    def share(self, indices):
        """This process's part of a batch's indices (every process gets at least one when it can)."""
        return indices[self.rank::self.size]

    def barrier(self) -> None:
        if self.size > 1:
            dist.barrier()

    def sum(self, values: torch.Tensor) -> torch.Tensor:
        """``values`` summed over the processes (the same tensor back with one process)."""
        if self.size > 1:
            dist.all_reduce(values, op=dist.ReduceOp.SUM)
        return values


def cpu_threads(local_size: int, cores: int | None = None) -> int:
    """Intra-op threads for one of ``local_size`` CPU training processes on this machine (at least 1)."""
    if cores is None:
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, cores // max(1, local_size))


def join(device: torch.device, batch_size: int) -> tuple[Group, torch.device]:
    """The process group torchrun describes in the environment (WORLD_SIZE, RANK, LOCAL_RANK), joined.

    Returns the group and the device this process trains on (its own GPU under nccl). Refuses,
    before joining, more processes than a batch has transitions (each needs a share).
    """
    size = int(os.environ.get("WORLD_SIZE", "1"))
    if size > batch_size:
        raise ValueError(f"{size} processes but a batch of {batch_size}: the global batch is the recipe's, "
                         f"so use at most {batch_size} processes")
    if size <= 1:
        return Group(), device
    rank = int(os.environ["RANK"])
    if device.type == "cuda":
        device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
        torch.cuda.set_device(device)
    else:  # torch.set_num_threads sets OpenMP's and MKL's counts, which the environment may set apart
        torch.set_num_threads(cpu_threads(int(os.environ.get("LOCAL_WORLD_SIZE", str(size)))))
    if not dist.is_initialized():
        # nccl is Linux-only (no Windows or macOS build has it): gloo elsewhere, which also reduces CUDA tensors
        dist.init_process_group("nccl" if device.type == "cuda" and dist.is_nccl_available() else "gloo")
    return Group(rank, size), device


def leave(group: Group) -> None:
    """Leave the process group :func:`join` joined (after the last collective call)."""
    if group.size > 1 and dist.is_initialized():
        dist.destroy_process_group()

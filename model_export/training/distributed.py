"""Data-parallel training under torchrun: which process this is, and the collective calls.

`torchrun --nproc-per-node N -m model_export train ...` starts N processes with RANK, WORLD_SIZE
and the rendezvous in the environment. Each wraps the model in DistributedDataParallel (gloo on a
CPU, nccl on CUDA), which averages the gradients; each reads its own rows of every global batch
(batches.PairBatches) and draws the augmentations of the whole batch (augment.Draws), so N
processes take the steps one process takes. Run alone, without torchrun, nothing here does anything.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass

import torch
import torch.distributed as dist
from torch import nn

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class Ranks:
    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        """Rank 0 writes the checkpoints, the logs and the config."""
        return self.rank == 0

    def rows(self, batch_size: int) -> slice:
        """This process's rows of a global batch of `batch_size` pairs."""
        share = batch_size // self.world
        return slice(self.rank * share, (self.rank + 1) * share)


def start(device: str, batch_size: int) -> tuple[Ranks, torch.device]:
    """Join the process group torchrun set up (if any); returns the ranks and this process's device."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world == 1:
        return Ranks(), torch.device(device)
    if batch_size % world:
        raise ValueError(f"batch_size {batch_size} is the global batch: it must divide by the {world} processes")
    ranks = Ranks(int(os.environ["RANK"]), world, int(os.environ.get("LOCAL_RANK", "0")))
    place = torch.device(device)
    if place.type == "cuda":
        place = torch.device("cuda", ranks.local_rank)  # one GPU per process
        torch.cuda.set_device(place)
    dist.init_process_group("nccl" if place.type == "cuda" else "gloo")
    if not ranks.main:
        logging.getLogger("model_export").setLevel(logging.WARNING)  # one process reports
    logger.info("data-parallel: %d processes, %s, %d pairs each per step", world, place, batch_size // world)
    return ranks, place


def wrap(module: nn.Module, ranks: Ranks, device: torch.device) -> nn.Module:
    """The module as the loop calls it: itself alone, DistributedDataParallel under torchrun."""
    if ranks.world == 1:
        return module
    ids = [device.index] if device.type == "cuda" else None
    return nn.parallel.DistributedDataParallel(module, device_ids=ids)


def barrier(ranks: Ranks) -> None:
    if ranks.world > 1:
        dist.barrier()


def stop(ranks: Ranks) -> None:
    if ranks.world > 1:
        dist.barrier()  # rank 0 has written the final checkpoint
        dist.destroy_process_group()

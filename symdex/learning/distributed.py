"""Data-parallel training over ``torch.distributed``: one process a device, each with its own worlds.

The runner and the PPO call these helpers wherever ranks must agree; without a process group of
more than one rank every helper returns its input untouched, so a single process runs as before.
What is shared, and when:

- at the start, rank 0's initial networks are broadcast (each rank draws its own RNG streams,
  ``rank_seed``, so its worlds and action noise differ from the others');
- after each rollout, the episode flags (done, success, start element) of every world are
  gathered, so the curriculum's window, its decision and the logged episode counts are those of
  all ranks' worlds, in the order one process holding them all would see; reward sums are summed
  and the env's logged means averaged;
- in each PPO update, each rank permutes its own samples and cuts them into the same number of
  equal minibatches: minibatch i of the update is the union of the ranks' minibatches i. Its
  advantages are normalised with the mean and std of that union (all minibatches' moments in two
  all-reduces before the epochs), and every minibatch step averages the gradients of actor and
  critic (and the KL that adapts the learning rate) in one all-reduce before clipping, so every
  rank takes the same optimiser step. The value normaliser (rsl_rl's ``EmpiricalNormalization``
  synchronises itself) and the observation normalisers update with the statistics of all ranks'
  samples;
- checks that raise (non-finite values, a rollout that does not replay, two subtasks on one arm)
  are combined, so every rank raises the same error, naming the world as an index into the ranks'
  worlds laid end to end (rank r holds worlds r * N .. (r + 1) * N - 1 for N worlds a rank);
- a checkpoint is written by rank 0 with every rank's env and RNG states; each rank resumes
  from its own;
- what is not shared: periodic evaluation runs on rank 0's worlds alone, and an update's logged
  explained variance is the mean of the ranks' own (its losses, over equal shares, are the means
  over all samples).

With the same total data, an update of R ranks equals one process's update on the ranks' worlds
laid end to end, to float rounding, when the one process forms the same minibatches (the union of
the ranks'). A single process draws one permutation of all its samples instead, and the ranks'
worlds and action noise come from other seeds than one process's, so distributed and
single-process runs are equal in distribution, not in numbers.
"""

from __future__ import annotations

import datetime
from collections.abc import Iterable, Sequence
from typing import Any

import torch
import torch.distributed as dist
from torch import nn

NO_WORLD = torch.iinfo(torch.long).max  # "no bad world seen" in device-side minima (ppo's FiniteGuard)
# Rank r's seeds are seed + r * stride: far enough apart that the ranks of runs with neighbouring
# seeds (a seed sweep) never share a stream.
RANK_SEED_STRIDE = 1_000_003
# How long a rank waits for the others at a collective: past a cold Warp kernel build (minutes,
# each rank building before its first collective) and rank 0's evaluations. A rank that fails
# ends the others through torchrun, not through this.
TIMEOUT = datetime.timedelta(minutes=30)


def world_size() -> int:
    return dist.get_world_size() if dist.is_available() and dist.is_initialized() else 1


def rank() -> int:
    return dist.get_rank() if dist.is_available() and dist.is_initialized() else 0


def rank_seed(seed: int, rank_: int) -> int:
    """The seed rank ``rank_`` starts from; rank 0 keeps ``seed``."""
    return seed + RANK_SEED_STRIDE * rank_


def init(backend: str, rank_: int, world_size_: int, device: str) -> None:
    """Join the process group torchrun's environment (MASTER_ADDR, MASTER_PORT) describes."""
    if backend == "nccl":
        torch.cuda.set_device(torch.device(device))  # NCCL and its object collectives use the current device
    dist.init_process_group(backend, rank=rank_, world_size=world_size_, timeout=TIMEOUT)


def shutdown() -> None:
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def _collective_device() -> torch.device:
    if dist.get_backend() == "nccl":
        return torch.device("cuda", torch.cuda.current_device())
    return torch.device("cpu")


def all_reduce_(tensor: torch.Tensor, op: dist.ReduceOp.RedOpType = dist.ReduceOp.SUM) -> torch.Tensor:
    """``tensor`` reduced over the ranks, in place."""
    if world_size() > 1:
        dist.all_reduce(tensor, op=op)
    return tensor


def average_(tensors: Sequence[torch.Tensor]) -> None:
    """Replace each tensor by its mean over the ranks, in one all-reduce of their concatenation."""
    if world_size() == 1 or not tensors:
        return
    flat = torch.cat([t.reshape(-1) for t in tensors])
    dist.all_reduce(flat)
    flat /= world_size()
    offset = 0
    for t in tensors:
        t.copy_(flat[offset:offset + t.numel()].view_as(t))
        offset += t.numel()


def broadcast_modules(modules: Iterable[nn.Module]) -> None:
    """Give every rank rank 0's parameters and buffers."""
    if world_size() == 1:
        return
    with torch.no_grad():
        for module in modules:
            for tensor in list(module.parameters()) + list(module.buffers()):
                received = tensor.detach().clone()
                dist.broadcast(received, src=0)
                # copy_ bumps the version counter that cached functions of parameters key on
                # (EquivariantLinear's projected weights).
                tensor.copy_(received)


def gather_worlds(tensor: torch.Tensor, dim: int) -> torch.Tensor:
    """Every rank's ``tensor`` concatenated along ``dim`` in rank order (the worlds end to end), on every rank."""
    if world_size() == 1:
        return tensor
    # Bytes, as not every backend reduces or gathers booleans.
    source = tensor.to(torch.uint8) if tensor.dtype == torch.bool else tensor
    parts = [torch.empty_like(source) for _ in range(world_size())]
    dist.all_gather(parts, source.contiguous())
    return torch.cat(parts, dim=dim).to(tensor.dtype)


def lowest_world(worlds: torch.Tensor, rows_per_rank: int) -> torch.Tensor:
    """Each entry's lowest world over the ranks (``NO_WORLD``: none), as an index into the ranks'
    worlds end to end; ``worlds`` holds this rank's own indices."""
    if world_size() == 1:
        return worlds
    offset = rank() * rows_per_rank
    combined = torch.where(worlds == NO_WORLD, worlds, worlds + offset)
    dist.all_reduce(combined, op=dist.ReduceOp.MIN)
    return combined


def any_rank(flag: bool) -> bool:
    """Whether ``flag`` holds on some rank (every rank gets the same answer)."""
    if world_size() == 1:
        return flag
    value = torch.tensor(float(flag), device=_collective_device())
    dist.all_reduce(value, op=dist.ReduceOp.MAX)
    return bool(value.item())


def barrier() -> None:
    """Wait until every rank gets here."""
    if world_size() > 1:
        dist.all_reduce(torch.zeros((), device=_collective_device()))


def gather_objects(obj: Any) -> list[Any] | None:
    """Every rank's ``obj`` in rank order on rank 0, None on the others."""
    if world_size() == 1:
        return [obj]
    gathered = [None] * world_size() if rank() == 0 else None
    dist.gather_object(obj, gathered, dst=0)
    return gathered


def all_gather_objects(obj: Any) -> list[Any]:
    """Every rank's ``obj`` in rank order, on every rank."""
    if world_size() == 1:
        return [obj]
    gathered: list[Any] = [None] * world_size()
    dist.all_gather_object(gathered, obj)
    return gathered

"""The ranks of a PPO run on torch.distributed: gloo on the CPU, nccl on CUDA.

The original ran one MPI process per task and averaged their gradients; here each rank owns a
share of the tasks (its own env pool) and the gradients are summed over ranks at every
iteration, so every task still weighs the same (`ppo.py`). One process is a world of one, and
every collective is then a no-op.

A rank learns its place from the launcher's environment:

- torchrun: `RANK`, `WORLD_SIZE`, `LOCAL_RANK`, `MASTER_ADDR`, `MASTER_PORT`;
- Slurm's srun (one task per rank, e.g. `srun --ntasks-per-node=4 compo collect ...`, or the
  submitit launcher with `hydra.launcher.tasks_per_node`): `SLURM_PROCID`,
  `SLURM_STEP_NUM_TASKS`, `SLURM_LOCALID`; the address is the step's first node unless
  `MASTER_ADDR` is set, the port `MASTER_PORT` or one derived from the job id. (srun sets
  `SLURM_STEP_*` only inside a step, so a plain command in a batch script is a world of one.)
"""

from __future__ import annotations

import datetime
import hashlib
import os
import re
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, Final

import torch
from torch import nn

from compo_offline.errors import UserError

TIMEOUT: Final = datetime.timedelta(minutes=30)  # a rank waits this long for the others
PORTS: Final = (20_000, 60_000)  # the range a Slurm job's port is derived into


class DistributedError(UserError):
    """A launch environment that names no usable world, or ranks that disagree."""


@dataclass(frozen=True)
class Launch:
    """Where this process sits in the world, as its launcher said."""

    rank: int
    world_size: int
    local_rank: int
    master_addr: str
    master_port: int


def first_host(nodelist: str) -> str:
    """The first host of a Slurm node list: `node[03-05,9],gpu1` → `node03`."""
    match = re.match(r"([^,\[]+)(?:\[([^\]]+)\])?", nodelist.strip())
    if match is None:
        raise DistributedError(f"cannot read the Slurm node list {nodelist!r}")
    prefix, ranges = match.groups()
    return prefix if ranges is None else prefix + re.split(r"[-,]", ranges)[0]


def launch_from_env(environ: Mapping[str, str] = os.environ) -> Launch | None:
    """The launch torchrun or srun described, or None for a single process."""

    def number(key: str) -> int:
        try:
            return int(environ[key])
        except ValueError:
            raise DistributedError(f"{key}={environ[key]!r} is not an integer") from None

    if "WORLD_SIZE" in environ:  # torchrun (or a user's own env:// launch)
        world, rank = number("WORLD_SIZE"), number("RANK") if "RANK" in environ else 0
        local = number("LOCAL_RANK") if "LOCAL_RANK" in environ else 0
        addr, port = environ.get("MASTER_ADDR"), environ.get("MASTER_PORT")
        if world > 1 and ("RANK" not in environ or not addr or not port):
            raise DistributedError(
                f"WORLD_SIZE={world} needs RANK, MASTER_ADDR and MASTER_PORT too (torchrun "
                "sets them all)"
            )
    elif "SLURM_STEP_NUM_TASKS" in environ:  # inside an srun step
        world, rank = number("SLURM_STEP_NUM_TASKS"), number("SLURM_PROCID")
        local = number("SLURM_LOCALID") if "SLURM_LOCALID" in environ else 0
        nodes = environ.get("SLURM_STEP_NODELIST") or environ.get("SLURM_JOB_NODELIST", "")
        addr = environ.get("MASTER_ADDR") or (first_host(nodes) if nodes else None)
        if "MASTER_PORT" in environ:
            port = environ["MASTER_PORT"]
        else:
            job = number("SLURM_JOB_ID") if "SLURM_JOB_ID" in environ else 0
            port = str(PORTS[0] + job % (PORTS[1] - PORTS[0]))
        if world > 1 and not addr:
            raise DistributedError("an srun step of several tasks names no node; set MASTER_ADDR")
    else:
        return None
    if world < 1 or not 0 <= rank < world:
        raise DistributedError(f"rank {rank} of a world of {world}: need 0 <= rank < world >= 1")
    if world == 1:
        return None
    assert addr is not None and port is not None
    return Launch(rank, world, local, addr, int(port))


class Ranks:
    """This process' rank and the collectives PPO needs; a world of one does no communication."""

    def __init__(self, rank: int = 0, world_size: int = 1, device: torch.device | None = None):
        self.rank, self.world_size = rank, world_size
        self.device = device or torch.device("cpu")  # where collective tensors live (nccl: cuda)

    @property
    def is_main(self) -> bool:
        """Rank 0: the one that writes the run's shared files."""
        return self.rank == 0

    def share(self, items: Sequence[Any]) -> list[Any]:
        """This rank's share of `items`: every `world_size`-th from its rank on."""
        return list(items[self.rank :: self.world_size])

    def sum(self, tensor: torch.Tensor) -> torch.Tensor:
        """The sum of `tensor` over the ranks (a new tensor on every rank)."""
        if self.world_size == 1:
            return tensor
        total = tensor.detach().to(self.device, copy=True)
        torch.distributed.all_reduce(total)
        return total.to(tensor.device)

    def sum_gradients(self, module: nn.Module) -> None:
        """Replace the gradients of `module` by their sum over the ranks (one collective)."""
        if self.world_size == 1:
            return
        grads = [p.grad for p in module.parameters() if p.grad is not None]
        flat = self.sum(torch.cat([g.reshape(-1) for g in grads]))
        offset = 0
        for g in grads:
            g.copy_(flat[offset : offset + g.numel()].view_as(g))
            offset += g.numel()

    def gather(self, obj: Any) -> list[Any]:
        """Every rank's `obj` (picklable), in rank order, on every rank."""
        if self.world_size == 1:
            return [obj]
        out: list[Any] = [None] * self.world_size
        torch.distributed.all_gather_object(out, obj)
        return out

    def from_main(self, obj: Any) -> Any:
        """Rank 0's `obj` on every rank."""
        if self.world_size == 1:
            return obj
        box = [obj]
        torch.distributed.broadcast_object_list(box, src=0)
        return box[0]

    def barrier(self) -> None:
        """Wait until every rank got here."""
        if self.world_size > 1:
            torch.distributed.barrier()

    def check_same(self, modules: Mapping[str, nn.Module], when: str) -> None:
        """Raise unless every rank holds bitwise the same parameters of `modules`."""
        digest = hashlib.sha256()
        for name, module in modules.items():
            for key, value in module.state_dict().items():
                digest.update(f"{name}.{key}".encode())
                digest.update(value.detach().cpu().contiguous().numpy().tobytes())
        digests = self.gather(digest.hexdigest())
        differ = [r for r, d in enumerate(digests) if d != digests[0]]
        if differ:
            ranks = ", ".join(map(str, differ))
            raise DistributedError(f"the parameters of rank(s) {ranks} differ from rank 0 {when}")


@contextmanager
def ranks_of_launch(device: torch.device) -> Iterator[Ranks]:
    """The ranks of this launch (a world of one without a launcher), torn down on exit.

    CUDA ranks take the device of their local rank with nccl; CPU ranks use gloo.
    """
    launch = launch_from_env()
    if launch is None:
        yield Ranks(device=device)
        return
    if torch.distributed.is_initialized():  # an outer caller set the world up
        yield Ranks(torch.distributed.get_rank(), torch.distributed.get_world_size(), device)
        return
    cuda = device.type == "cuda"
    if cuda:
        device = torch.device("cuda", launch.local_rank % torch.cuda.device_count())
        torch.cuda.set_device(device)
    # env:// reads these; under torchrun they are its own (its agent may host the store)
    for key, value in (("MASTER_ADDR", launch.master_addr), ("MASTER_PORT", launch.master_port),
                       ("RANK", launch.rank), ("WORLD_SIZE", launch.world_size)):  # fmt: skip
        os.environ.setdefault(key, str(value))
    torch.distributed.init_process_group(
        "nccl" if cuda else "gloo", init_method="env://", timeout=TIMEOUT
    )
    try:
        yield Ranks(launch.rank, launch.world_size, device)
    finally:
        torch.distributed.destroy_process_group()

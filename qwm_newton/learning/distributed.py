"""Data-parallel training over the GPUs of one host with ``torch.distributed`` (one process per GPU).

The layout is Isaac Lab's / rsl_rl's: ``torchrun --nproc-per-node N`` (or ``qwm train --gpus N``,
which re-launches itself through ``torch.distributed.run``) starts N processes; process ``rank``
drives ``cuda:<local_rank>`` with its own simulator scene, and the ranks keep identical networks
by averaging gradients before every optimiser step. Single-process runs use
:meth:`DistributedContext.single` and call no collective at all.

Rules, shared by every algorithm (``qwm``, ``ppo``, ``pme-ppo``, ``specialist``, ``bot-ppo``):

* **Backend and device**: NCCL with ``cuda:<LOCAL_RANK>`` on CUDA; gloo on the CPU (``--device cpu``,
  meant for tests: the CPU test suite runs two gloo processes).
* **Environments**: ``--num-envs`` is the total over all ranks. Rank r owns the contiguous global
  env ids :func:`shard_range` (the remainder goes to the lowest ranks) and builds a scene of
  :func:`shard_envs` envs; every rank must hold at least one env of every cohort robot.
  :func:`shard_assignment` spreads the cohort evenly: the global robot counts are those of
  :func:`~qwm_newton.sim.scene.assign_robots` (differ by at most one), each robot's envs are dealt
  round-robin over the ranks, and each rank shuffles its own share; so every rank's scene holds
  the whole cohort, robot counts differ by at most one within a rank and across ranks. With one
  process it *is* ``assign_robots`` (single-process runs are unchanged).
* **Seeds**: rank r seeds its env and its torch/NumPy RNGs with ``seed + r`` (Isaac Lab's rule);
  networks are broadcast from rank 0 before training, so they start identical anyway.
* **Counters**: ``--steps``, ``env_steps`` and TensorBoard x-axes count env steps summed over
  all ranks.
* **Rank 0** writes TensorBoard, checkpoints and the progress bar; the other ranks write nothing
  to ``--out``. Logged scalars are means over the ranks (:meth:`DistributedContext.mean_dict`).

What this module does not do: multi-node training (one host only) and NVLink multicast.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from qwm_newton.errors import QwmInputError

if TYPE_CHECKING:
    import torch  # annotations only; torch is imported where it is used, so this module stays light

_BUCKET_BYTES = 64 * 1024 * 1024
"""Largest flat buffer one gradient all-reduce packs (as DDP's default 25 MB bucket, larger: fewer calls)."""


@dataclass(frozen=True)
class DistributedContext:
    """Where this process sits in a data-parallel run.

    Build it with :meth:`from_env` (torchrun's ``WORLD_SIZE``/``RANK``/``LOCAL_RANK``) or
    :meth:`single`; :meth:`init` creates the process group, :meth:`destroy` ends it.
    Every collective helper is a no-op returning its input when ``world_size == 1``. torch is
    imported inside the methods, so importing this module stays light.
    """

    rank: int = 0
    """Global rank of this process."""
    world_size: int = 1
    """Number of processes."""
    local_rank: int = 0
    """Rank on this host (selects ``cuda:<local_rank>``)."""
    device: str = "cpu"
    """Torch/Warp device of this rank."""

    # ------------------------------------------------------------------ construction

    @classmethod
    def single(cls, device: str = "cpu") -> DistributedContext:
        """A one-process context on ``device``."""
        return cls(0, 1, 0, str(device))

    @classmethod
    def from_env(cls, device: str | None = None) -> DistributedContext:
        """Read torchrun's environment; without ``WORLD_SIZE`` (or with 1) a single-process context.

        ``device``: the requested device. One process: :func:`~qwm_newton.devices.resolve_device`'s
        rule (None picks ``cuda:0`` where CUDA is available, else ``cpu``; a device this machine lacks
        is a :class:`QwmInputError`). Under several processes a CPU request stays ``cpu`` (gloo);
        anything else becomes ``cuda:<LOCAL_RANK>`` (an index in the request is replaced: each rank
        owns the GPU of its local rank).
        """
        import torch

        from qwm_newton.devices import resolve_device

        world_size = int(os.environ.get("WORLD_SIZE", "1"))
        if world_size <= 1:
            return cls.single(resolve_device(device))
        device = str(device or ("cuda" if torch.cuda.is_available() else "cpu"))
        rank = int(os.environ.get("RANK", "0"))
        local_rank = int(os.environ.get("LOCAL_RANK", str(rank)))
        if not 0 <= rank < world_size or not 0 <= local_rank < world_size:
            raise QwmInputError(f"RANK {rank} / LOCAL_RANK {local_rank} outside WORLD_SIZE {world_size}")
        if not device.startswith("cpu"):
            if torch.cuda.device_count() <= local_rank:
                raise QwmInputError(
                    f"rank {rank} needs cuda:{local_rank} but this machine has {torch.cuda.device_count()} CUDA GPU(s)"
                )
            device = f"cuda:{local_rank}"
        else:
            device = "cpu"
        return cls(rank, world_size, local_rank, device)

    @property
    def is_distributed(self) -> bool:
        """More than one process."""
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        """Rank 0: writes logs and checkpoints."""
        return self.rank == 0

    @property
    def backend(self) -> str:
        """``nccl`` on CUDA, ``gloo`` on the CPU."""
        return "nccl" if self.device.startswith("cuda") else "gloo"

    @property
    def comm_device(self) -> torch.device:
        """Device of the tensors handed to collectives (CUDA for NCCL, CPU for gloo)."""
        import torch

        return torch.device(self.device if self.backend == "nccl" else "cpu")

    def init(self) -> DistributedContext:
        """Create the default process group (from torchrun's ``MASTER_ADDR``/``MASTER_PORT``) if needed."""
        if not self.is_distributed:
            return self
        import torch
        import torch.distributed as dist

        if self.backend == "nccl":
            torch.cuda.set_device(self.local_rank)
        if not dist.is_initialized():
            dist.init_process_group(backend=self.backend, rank=self.rank, world_size=self.world_size)
        return self

    def destroy(self, sync: bool = True) -> None:
        """Destroy the default process group; with ``sync`` after a barrier, so that no rank tears its
        group down while another still talks to it."""
        if self.is_distributed:
            import torch.distributed as dist

            if dist.is_initialized():
                if sync:
                    dist.barrier()
                dist.destroy_process_group()

    # ------------------------------------------------------------------ collectives

    def barrier(self) -> None:
        """Wait for every rank."""
        if self.is_distributed:
            import torch.distributed as dist

            dist.barrier()

    def broadcast_bool(self, flag: bool) -> bool:
        """Rank 0's ``flag`` on every rank."""
        if not self.is_distributed:
            return bool(flag)
        import torch
        import torch.distributed as dist

        value = torch.tensor([1 if flag else 0], device=self.comm_device)
        dist.broadcast(value, src=0)
        return bool(value.item())

    def sum_int(self, value: int) -> int:
        """Sum of an integer over the ranks."""
        if not self.is_distributed:
            return int(value)
        import torch
        import torch.distributed as dist

        t = torch.tensor([int(value)], dtype=torch.long, device=self.comm_device)
        dist.all_reduce(t)
        return int(t.item())

    def broadcast_modules(self, modules: Iterable[torch.nn.Module]) -> None:
        """Copy rank 0's parameters and buffers into every rank's ``modules`` (in place)."""
        if not self.is_distributed:
            return
        import torch.distributed as dist

        for module in modules:
            for tensor in module.state_dict().values():
                buf = tensor.detach().to(self.comm_device)
                dist.broadcast(buf, src=0)
                if buf.data_ptr() != tensor.data_ptr():
                    tensor.detach().copy_(buf)

    def all_gather_cat(self, tensor: torch.Tensor) -> torch.Tensor:
        """Every rank's ``tensor`` (same shape on all ranks) concatenated along dim 0, in rank order."""
        if not self.is_distributed:
            return tensor
        import torch
        import torch.distributed as dist

        local = tensor.detach().contiguous().to(self.comm_device)
        parts = [torch.empty_like(local) for _ in range(self.world_size)]
        dist.all_gather(parts, local)
        return torch.cat(parts, 0).to(tensor.device)

    def gather_rows(self, tensor: torch.Tensor, rows: list[int]) -> torch.Tensor | None:
        """Concatenate every rank's ``tensor`` along dim 0 on rank 0 (CPU); None on the other ranks.

        ``rows[r]`` is rank r's leading size (the trailing dims agree). Point-to-point, one rank at
        a time, so rank 0 holds at most one other shard on its device at once.
        """
        if not self.is_distributed:
            return tensor.detach().cpu()
        import torch
        import torch.distributed as dist

        local = tensor.detach().contiguous()
        if local.dtype == torch.bool:  # NCCL has no bool
            return None if (out := self.gather_rows(local.to(torch.uint8), rows)) is None else out.bool()
        if not self.is_main:
            dist.send(local.to(self.comm_device), dst=0)
            return None
        parts = [local.cpu()]
        for src in range(1, self.world_size):
            buf = torch.empty((rows[src], *local.shape[1:]), dtype=local.dtype, device=self.comm_device)
            dist.recv(buf, src=src)
            parts.append(buf.cpu())
        return torch.cat(parts, 0)

    def gather_list(self, tensor: torch.Tensor) -> list[torch.Tensor] | None:
        """Every rank's ``tensor`` (same shape everywhere) as a list on rank 0 (CPU); None elsewhere."""
        out = self.gather_rows(tensor.unsqueeze(0), [1] * self.world_size)
        return None if out is None else list(out.unbind(0))

    def average_gradients(self, params: Iterable[torch.nn.Parameter]) -> None:
        """Replace every gradient by its mean over the ranks (DDP's semantics), in buckets.

        A parameter that has a gradient on some rank but ``None`` on another gets a zero
        gradient there first, so all ranks reduce the same tensors (and keep the same set of
        parameters with gradients, which the optimisers' skip-``None`` rule relies on).
        """
        if not self.is_distributed:
            return
        import torch
        import torch.distributed as dist

        params = [p for p in params if p.requires_grad]
        if not params:
            return
        has = torch.tensor([p.grad is not None for p in params], dtype=torch.uint8, device=self.comm_device)
        dist.all_reduce(has, op=dist.ReduceOp.MAX)
        grads = []
        for p, flag in zip(params, has.tolist()):
            if flag and p.grad is None:
                p.grad = torch.zeros_like(p)
            if flag:
                grads.append(p.grad)
        for bucket in _buckets(grads, _BUCKET_BYTES):
            flat = torch.cat([g.reshape(-1) for g in bucket]).to(self.comm_device)
            dist.all_reduce(flat)
            flat /= self.world_size
            offset = 0
            for g in bucket:
                n = g.numel()
                g.copy_(flat[offset : offset + n].view_as(g))
                offset += n

    def mean_dict(self, values: dict[str, float]) -> dict[str, float]:
        """Per-key means over the ranks that hold the key (key sets may differ between ranks)."""
        if not self.is_distributed:
            return dict(values)
        import torch
        import torch.distributed as dist

        key_lists: list = [None] * self.world_size
        dist.all_gather_object(key_lists, sorted(values))
        keys = sorted(set().union(*key_lists))
        if not keys:
            return {}
        sums = torch.tensor(
            [[float(values.get(k, 0.0)), 1.0 if k in values else 0.0] for k in keys], dtype=torch.float64
        ).to(self.comm_device)
        dist.all_reduce(sums)
        sums = sums.cpu()
        return {k: float(sums[i, 0] / sums[i, 1]) for i, k in enumerate(keys) if sums[i, 1] > 0}


def _buckets(tensors: list[torch.Tensor], limit: int) -> Iterator[list[torch.Tensor]]:
    """Consecutive groups of ``tensors`` whose bytes stay under ``limit`` (a larger tensor is its own group)."""
    bucket: list[torch.Tensor] = []
    size = 0
    for t in tensors:
        nbytes = t.numel() * t.element_size()
        if bucket and size + nbytes > limit:
            yield bucket
            bucket, size = [], 0
        bucket.append(t)
        size += nbytes
    if bucket:
        yield bucket


# ---------------------------------------------------------------------- env sharding


def shard_range(num_envs: int, world_size: int, rank: int) -> range:
    """Global env ids owned by ``rank``: contiguous, sizes differ by at most one (remainder to low ranks)."""
    if world_size < 1 or not 0 <= rank < world_size:
        raise ValueError(f"rank {rank} outside world size {world_size}")
    base, extra = divmod(int(num_envs), world_size)
    start = rank * base + min(rank, extra)
    return range(start, start + base + (1 if rank < extra else 0))


def shard_envs(num_envs: int, world_size: int, rank: int) -> int:
    """Number of envs of ``rank`` when ``num_envs`` (the total) is split over ``world_size`` ranks."""
    return len(shard_range(num_envs, world_size, rank))


def shard_assignment(num_envs: int, num_robots: int, seed: int, rank: int, world_size: int) -> np.ndarray:
    """Robot index of each env of ``rank`` (length :func:`shard_envs`); the rule is in the module docstring.

    Raises :class:`QwmInputError` when a rank would hold fewer envs than the cohort has robots.
    """
    from qwm_newton.sim.scene import assign_robots

    if world_size == 1:
        return assign_robots(num_envs, num_robots, seed)
    local = shard_envs(num_envs, world_size, world_size - 1)  # the smallest shard
    if local < num_robots:
        raise QwmInputError(
            f"--num-envs {num_envs} over {world_size} processes leaves {local} envs on a process, fewer than the "
            f"cohort's {num_robots} robots (every process simulates the whole cohort)"
        )
    labels = np.arange(num_envs) % num_robots  # the global counts of assign_robots
    labels = np.sort(labels, kind="stable")[rank::world_size]
    return np.random.default_rng(seed + rank).permutation(labels).astype(np.int32)


def global_assignment(num_envs: int, num_robots: int, seed: int, world_size: int) -> np.ndarray:
    """Robot index of every global env id of a run on ``world_size`` processes (rank 0's envs, then rank 1's, ...).

    The layout differs between world sizes (each rank shuffles its own share); the robot counts do not.
    """
    return np.concatenate([shard_assignment(num_envs, num_robots, seed, r, world_size) for r in range(world_size)])


# ---------------------------------------------------------------------- entry points


@contextlib.contextmanager
def distributed(device: str | None = None) -> Iterator[DistributedContext]:
    """``with distributed(device) as ctx:`` — :meth:`DistributedContext.from_env`, init, and destroy on exit.

    An exception leaves without a barrier or teardown: another rank may be blocked in a collective that
    will never complete; this process exits with the error and torch.distributed.run stops the others.
    """
    ctx = DistributedContext.from_env(device).init()
    yield ctx
    ctx.destroy()


def rank_env_config(robots: tuple[str, ...], num_envs: int, seed: int, ctx: DistributedContext, **kwargs):
    """The :class:`~qwm_newton.sim.env.EnvConfig` of this rank's scene for a run of ``num_envs`` envs in total.

    One process: ``EnvConfig(robots, num_envs, seed, ctx.device)``, as before. Several: the rank's
    :func:`shard_envs` envs with the :func:`shard_assignment` of the cohort and seed ``seed + rank``.
    """
    from qwm_newton.sim.env import EnvConfig

    if not ctx.is_distributed:
        return EnvConfig(robots=tuple(robots), num_envs=num_envs, seed=seed, device=ctx.device, **kwargs)
    assignment = shard_assignment(num_envs, len(robots), seed, ctx.rank, ctx.world_size)
    return EnvConfig(
        robots=tuple(robots),
        num_envs=len(assignment),
        seed=seed + ctx.rank,
        device=ctx.device,
        robot_assignment=tuple(int(i) for i in assignment),
        **kwargs,
    )

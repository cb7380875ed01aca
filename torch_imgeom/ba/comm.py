"""Sums over processes: nothing on one process, ``torch.distributed.all_reduce`` across several.

The bundle adjuster partitions points (and their observations) over ranks; cameras are
replicated. Every quantity that sums over observations of cameras (the camera blocks and
right-hand side of the reduced system, the Schur mat-vec of each PCG iteration, costs,
column norms) goes through ``Communicator.sum``; the point quantities stay local.
"""

from __future__ import annotations

from typing import Any

import torch


class Communicator:
    """One process: every reduction is the identity."""

    rank = 0
    world_size = 1

    def sum(self, x: torch.Tensor) -> torch.Tensor:
        """The sum of ``x`` over processes (``x`` itself here)."""
        return x

    def max(self, x: torch.Tensor) -> torch.Tensor:
        """The elementwise maximum over processes."""
        return x

    def min(self, x: torch.Tensor) -> torch.Tensor:
        """The elementwise minimum over processes."""
        return x


class DistributedCommunicator(Communicator):
    """All-reduce over a ``torch.distributed`` process group (gloo on CPU, nccl on GPU)."""

    def __init__(self, group: Any = None) -> None:
        import torch.distributed as dist

        if not dist.is_available() or not dist.is_initialized():
            raise RuntimeError("bundle_adjust: distributed=True needs torch.distributed.init_process_group() first")
        self.dist = dist
        self.group = group
        self.rank = dist.get_rank(group)
        self.world_size = dist.get_world_size(group)
        self.calls = 0  # all-reduces issued, for the tests and the benchmark

    def _reduce(self, x: torch.Tensor, op: object) -> torch.Tensor:
        self.calls += 1
        out = x.contiguous().clone()
        self.dist.all_reduce(out, op=op, group=self.group)
        return out

    def sum(self, x: torch.Tensor) -> torch.Tensor:
        return self._reduce(x, self.dist.ReduceOp.SUM)

    def max(self, x: torch.Tensor) -> torch.Tensor:
        return self._reduce(x, self.dist.ReduceOp.MAX)

    def min(self, x: torch.Tensor) -> torch.Tensor:
        return self._reduce(x, self.dist.ReduceOp.MIN)

"""The camera-side unknowns of a bundle-adjustment step, and how they map to the camera blocks.

The kernels of ``linear.py`` work on per-camera blocks: each observation's camera Jacobian
``F_o`` is ``(2, nc)``, one block per free camera. Two layouts of the unknowns sit on top:

- ``BlockUnknowns``: every free camera owns its ``nc`` unknowns (BAL: each camera has its own
  intrinsics). The maps are reshapes; the damping goes into the kernels' blocks.
- ``SharedUnknowns``: some camera columns are one unknown shared by several cameras (COLMAP:
  the images of one camera share its intrinsics) and single columns may be held constant
  (COLMAP's gauge fixes one translation coordinate; ``refine_principal_point=False``). With the
  selection matrix ``M`` (camera column -> unknown, each column one unknown or none), the
  Jacobian of the unknowns is ``J M``, so the reduced camera system is ``M^T S M + D^2`` with
  ``S`` the blocks' undamped Schur complement (the point elimination commutes with ``M``), its
  right-hand side ``M^T b``, and a step ``y`` of the unknowns moves the cameras by ``M y``.

Both answer the same questions, so the minimizer has one code path.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from .linear import BlockJacobi, Normals, SparsePattern, SparseSystem, Workspace


class BlockUnknowns:
    """Each free camera's ``nc`` columns are its own unknowns (``Cf * nc`` of them)."""

    shared = False
    columns = None  # the blocks are the cameras' first nc columns

    def __init__(self, num_free_cameras: int, nc: int) -> None:
        self.Cf, self.nc = num_free_cameras, nc
        self.size = num_free_cameras * nc
        self.pattern: SparsePattern | None = None  # the sparse solver's, found at its first step

    def to_unknowns(self, per_camera: torch.Tensor) -> torch.Tensor:
        """A sum over each unknown's columns of ``(Cf, nc)`` values, ``(size,)``."""
        return per_camera.reshape(-1)

    def to_cameras(self, unknowns: torch.Tensor) -> torch.Tensor:
        """``M v``: each column's unknown, ``(Cf, nc)`` (0 where a column is constant)."""
        return unknowns.reshape(self.Cf, self.nc)

    def kernel_damping(self, damping: torch.Tensor) -> torch.Tensor:
        """The ``D^2`` the elimination kernels add to the camera blocks."""
        return damping.reshape(self.Cf, self.nc)

    def reduce(
        self,
        normals: Normals,
        damping: torch.Tensor,  # noqa: ARG002 (in the blocks already)
        preconditioner: bool = True,  # noqa: ARG002 (free: the blocks are there)
    ) -> tuple[Normals, BlockJacobi]:
        """The reduced system of the unknowns and its Schur-Jacobi blocks (the damping is in ``normals``)."""
        nc = self.nc
        if normals.pairs is not None:  # sparse: the pair blocks as a matrix (damped in the kernel)
            if self.pattern is None:
                columns = torch.arange(self.size, device=normals.rhs.device).reshape(self.Cf, nc)
                self.pattern = SparsePattern.of_pairs(normals.pairs, columns, self.size)
            system = SparseSystem.of(self.pattern, normals.S, None)
            normals = Normals(system, normals.rhs, normals.camera_blocks, normals.ftf, normals.point_inverse,
                              normals.etr, normals.pairs)  # fmt: skip
        return normals, BlockJacobi(
            normals.camera_blocks, lambda v: v.reshape(-1, nc), lambda blocks: blocks.reshape(-1)
        )

    def matvec(self, block_matvec: Callable[[torch.Tensor], torch.Tensor], damping: torch.Tensor) -> Callable:  # noqa: ARG002
        return block_matvec

    def ambient_norm2(self, cameras: torch.Tensor, free_cameras: torch.Tensor) -> torch.Tensor:
        """``|x|^2`` of the free camera blocks, ambient (constant columns of a block included), as Ceres."""
        return (cameras[free_cameras] ** 2).sum()


class SharedUnknowns:
    """Camera columns mapped to shared unknowns (see the module docstring).

    Args:
        column_unknown: ``(Cf, nc)`` int64, the unknown of each free camera's block column, -1
            for a constant one; unknowns ``0..size-1``, each a column of one or more cameras.
        unknown_block: ``(size,)`` int64, the parameter block of each unknown (Ceres's blocks:
            a rotation, a translation, a shared intrinsics vector), for the block-Jacobi preconditioner.
        ambient: flat indices into the ``(C, P)`` cameras whose squares make ``|x|^2`` (each
            non-constant block's every entry, once).
        columns: ``(nc,)`` the cameras' columns the blocks hold (those some camera frees).
    """

    shared = True

    def __init__(
        self, column_unknown: torch.Tensor, unknown_block: torch.Tensor, ambient: torch.Tensor, columns: torch.Tensor
    ) -> None:
        self.column_unknown, self.columns = column_unknown, columns
        self.pattern: SparsePattern | None = None  # the sparse solver's, found at its first step
        self.Cf, self.nc = column_unknown.shape
        self.size = unknown_block.numel()
        flat = column_unknown.reshape(-1)
        self.kept = (flat >= 0).nonzero().squeeze(-1)  # camera columns that are unknowns
        self.kept_unknown = flat[self.kept]
        self.column_or_dump = torch.where(flat >= 0, flat, self.size)  # constant columns: a row thrown away
        self.ambient = ambient
        # Blocks for the preconditioner: each unknown's block and its position in the block.
        device = unknown_block.device
        num_blocks = int(unknown_block.max()) + 1 if self.size else 0
        order = torch.argsort(unknown_block, stable=True)
        counts = torch.bincount(unknown_block, minlength=num_blocks)
        starts = torch.cumsum(counts, 0) - counts
        position = torch.empty(self.size, dtype=torch.int64, device=device)
        position[order] = torch.arange(self.size, device=device) - starts[unknown_block[order]]
        self.unknown_block, self.position = unknown_block, position
        self.num_blocks, self.block_size = num_blocks, int(counts.max()) if self.size else 0
        self.workspace = Workspace()  # reduce's dense matrices, reused step to step
        self.late = _late_unknowns(self.kept_unknown, self.size)
        # the entries of the diagonal blocks in the late unknowns' columns (not the dump's): where reduce completes S
        cells = self.column_or_dump.reshape(self.Cf, self.nc)
        cell_rows = cells[:, :, None].expand(-1, -1, self.nc)
        cell_cols = cells[:, None, :].expand(-1, self.nc, -1)
        late_cells = (cell_cols >= self.late) & (cell_cols < self.size)
        self._late_cells = (late_cells, cell_rows[late_cells], cell_cols[late_cells] - self.late)

    def to_unknowns(self, per_camera: torch.Tensor) -> torch.Tensor:
        out = per_camera.new_zeros(self.size)
        return out.index_add_(0, self.kept_unknown, per_camera.reshape(-1)[self.kept])

    def to_cameras(self, unknowns: torch.Tensor) -> torch.Tensor:
        out = unknowns.new_zeros(self.Cf * self.nc)
        out[self.kept] = unknowns[self.kept_unknown]
        return out.reshape(self.Cf, self.nc)

    def kernel_damping(self, damping: torch.Tensor) -> torch.Tensor:
        return damping.new_zeros(self.Cf, self.nc)  # added to M^T S M instead

    def reduce(
        self, normals: Normals, damping: torch.Tensor, preconditioner: bool = True
    ) -> tuple[Normals, BlockJacobi | None]:
        """``M^T S M + D^2`` (dense: its lower triangle), ``M^T b`` and (when asked) the block-Jacobi
        preconditioner of the unknowns."""
        S: SparseSystem | torch.Tensor | None = None
        if normals.pairs is not None:  # sparse: the pair blocks mapped to the unknowns, damped
            if self.pattern is None:
                self.pattern = SparsePattern.of_pairs(normals.pairs, self.column_unknown, self.size)
            S = SparseSystem.of(self.pattern, normals.S, damping)
        elif normals.S is not None:
            # The kernels fill S's lower blocks and its whole diagonal blocks (Lb): S = Lb + Lb^T - Bd,
            # so M^T S M = X + X^T - M^T Bd M with X = M^T Lb M: index_adds of rows only (of
            # columns, torch's is a strided loop per column: 3x slower), into reused matrices.
            Lb, dump, work = normals.S, self.column_or_dump, self.workspace
            size, n, N, late = self.size, self.size + 1, Lb.shape[0], self.late
            rows_added = work.get("rows", Lb, (n, N)).zero_().index_add_(0, dump, Lb)  # M^T Lb
            transposed = work.get("transposed", Lb, (N, n)).copy_(rows_added.t())
            X_t = work.get("X_t", Lb, (n, n)).zero_().index_add_(0, dump, transposed)  # (M^T Lb M)^T
            # The solver reads S's lower triangle only, here the upper one of X_t (transposed):
            # with the unknowns before `late` each one camera column, in the blocks' order, the
            # lower blocks of Lb land below the diagonal and the diagonal blocks on both sides, so
            # that triangle is S's except in the late unknowns' columns, completed below (K
            # columns instead of a pass over all n^2; 0.63 s a step at 1,000 COLMAP images).
            chosen, rows, cols = self._late_cells
            D_late = work.get("D_late", Lb, (n, size - late)).zero_()
            D_late.index_put_((rows, cols), normals.camera_blocks[chosen], accumulate=True)  # M^T Bd M's
            upper = X_t[:size, :size]
            upper[:, late:] += X_t[late:size, :size].t() - D_late[:size]
            upper.diagonal().add_(damping)
            S = upper.mT
        rhs = self.to_unknowns(normals.rhs.reshape(self.Cf, self.nc))
        reduced = Normals(S, rhs, normals.camera_blocks, normals.ftf, normals.point_inverse, normals.etr, normals.pairs)
        return reduced, self._preconditioner(normals.camera_blocks, damping) if preconditioner else None

    def _preconditioner(self, camera_blocks: torch.Tensor, damping: torch.Tensor) -> BlockJacobi:
        """Block-Jacobi on Ceres's parameter blocks: each block of ``M^T S M + D^2`` from the cameras'
        diagonal blocks of ``S`` (exact for a pose; for shared intrinsics the Schur terms between
        different cameras of the group are left out, a preconditioner only)."""
        B, b = self.num_blocks, self.block_size
        blocks = camera_blocks.new_zeros(B * b * b)
        if self.kept.numel():
            camera = self.kept // self.nc
            column = self.kept % self.nc
            u = self.kept_unknown
            # every pair (a, q) of one camera's kept columns in the same block
            same_camera = camera[:, None] == camera[None, :]
            same_block = self.unknown_block[u][:, None] == self.unknown_block[u][None, :]
            i, j = (same_camera & same_block).nonzero().unbind(-1)
            values = camera_blocks[camera[i], column[i], column[j]]
            target = (self.unknown_block[u[i]] * b + self.position[u[i]]) * b + self.position[u[j]]
            blocks.index_add_(0, target, values)
        blocks = blocks.reshape(B, b, b)
        diagonal = torch.ones(B, b, dtype=blocks.dtype, device=blocks.device)  # padding: identity
        diagonal[self.unknown_block, self.position] = damping
        counts = torch.bincount(self.unknown_block, minlength=B)
        padding = torch.arange(b, device=blocks.device)[None, :] >= counts[:, None]
        blocks = blocks + torch.diag_embed(torch.where(padding, torch.ones_like(diagonal), diagonal))

        def pack(v: torch.Tensor) -> torch.Tensor:
            padded = v.new_zeros(B, b)
            padded[self.unknown_block, self.position] = v
            return padded

        return BlockJacobi(blocks, pack, lambda padded: padded[self.unknown_block, self.position])

    def matvec(self, block_matvec: Callable[[torch.Tensor], torch.Tensor], damping: torch.Tensor) -> Callable:
        """``(M^T S M + D^2) v`` from the blocks' undamped ``S x``."""

        def apply(v: torch.Tensor) -> torch.Tensor:
            per_camera = block_matvec(self.to_cameras(v).reshape(-1)).reshape(self.Cf, self.nc)
            return self.to_unknowns(per_camera) + damping * v

        return apply

    def ambient_norm2(self, cameras: torch.Tensor, free_cameras: torch.Tensor) -> torch.Tensor:  # noqa: ARG002
        return (cameras.reshape(-1)[self.ambient] ** 2).sum()


def _late_unknowns(kept_unknown: torch.Tensor, size: int) -> int:
    """The first unknown ``L`` from which on the unknowns may be shared or out of the blocks'
    order: the unknowns ``0 .. L-1`` are each one camera column, numbered in the order of the
    columns (``kept_unknown``, the kept columns' unknowns in the blocks' order). COLMAP's layout
    (``adjust._shared_unknowns``) numbers the poses so and the intrinsics after them."""
    if size == 0:
        return 0
    counts = torch.bincount(kept_unknown, minlength=size)
    position = torch.full((size,), -1, dtype=torch.int64, device=kept_unknown.device)
    position[kept_unknown] = torch.arange(kept_unknown.numel(), device=kept_unknown.device)
    ordered = torch.ones(size, dtype=torch.bool, device=kept_unknown.device)
    ordered[1:] = position[1:] > position[:-1]
    good = (counts == 1) & ordered
    bad = (~good).nonzero()
    return int(bad[0, 0]) if bad.numel() else size

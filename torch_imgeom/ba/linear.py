"""The linear algebra of a bundle-adjustment step: the Schur complement over the point blocks.

A Levenberg-Marquardt step solves ``(J^T J + D^2) y = J^T r`` with ``J = [F | E]`` (cameras,
points). Points are eliminated one by one (Ceres's ``SchurEliminator``): with, per point p,
``V_p = E_p^T E_p + D_p^2`` (3x3) and per observation ``W_o = F_o^T E_o``,

    S = blockdiag(F^T F + D_F^2) - sum_p sum_{o, o' of p} W_o V_p^-1 W_o'^T      (reduced camera system)
    b = F^T r - sum_p sum_{o of p} W_o V_p^-1 E_p^T r,
    y_F = S^-1 b,   y_p = V_p^-1 (E_p^T r - sum_{o of p} W_o^T y_F[camera(o)]).

``dense_schur`` forms S and factors it (Cholesky); ``sparse_schur`` forms only S's blocks of
camera pairs that share a point and factors it by a sparse Cholesky (CHOLMOD, through cholespy);
``iterative_schur`` never forms it: PCG with ``S x`` computed from J (``schur_matvec``) and the
Schur-Jacobi preconditioner (the camera blocks of S, inverted). Each function here has a C++
kernel (``csrc/ba_kernels.cpp``, parallel over points) and a torch twin (any device);
``use_cpp`` says which runs.
"""

from __future__ import annotations

import importlib.util
import math
import sys
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch

from ..lm import SolverOptions
from .problem import Structure, use_cpp


@dataclass
class Normals:
    """The eliminated normal equations of one step (all sums over this process's points).

    Attributes:
        S: ``(Cf * nc, Cf * nc)`` reduced camera system (lower triangle and diagonal blocks
            filled), or with ``pairs`` its blocks ``(num_pairs, nc, nc)`` of the camera pairs
            ``pairs`` lists (lower: ``kj <= ki``), or None (iterative).
        rhs: ``(Cf * nc,)`` its right-hand side ``b``.
        camera_blocks: ``(Cf, nc, nc)`` the diagonal blocks of S (Schur-Jacobi).
        ftf: ``(Cf, nc, nc)`` ``F^T F + D_F^2`` per camera (this process's observations only).
        point_inverse: ``(Nf, 3, 3)`` ``V_p^-1``.
        etr: ``(Nf, 3)`` ``E_p^T r``.
    """

    S: Any  # a tensor (dense, or the pair blocks), a SparseSystem (reduced for the sparse solve) or None
    rhs: torch.Tensor
    camera_blocks: torch.Tensor
    ftf: torch.Tensor
    point_inverse: torch.Tensor
    etr: torch.Tensor
    pairs: CameraPairs | None = None


@dataclass
class CameraPairs:
    """The camera pairs ``(ki, kj <= ki)`` that share a free point, and every diagonal: the block
    pattern of the sparse reduced camera system. ``offsets (Cf + 1,)`` and ``columns (num_pairs,)``
    list row ki's partners sorted; ``rows (num_pairs,)`` each pair's ki."""

    offsets: torch.Tensor
    columns: torch.Tensor
    rows: torch.Tensor


def camera_pairs(s: Structure, num_free_cameras: int) -> CameraPairs:
    """The structure's ``CameraPairs`` (cached on it)."""
    if "camera_pairs" not in s.cache:
        device = s.obs_camera.device
        both = ((s.obs_camera >= 0) & (s.obs_point >= 0)).nonzero().squeeze(-1)
        first, second = _pairs(s.obs_point[both])
        a, b = s.obs_camera[both][first], s.obs_camera[both][second]
        lower = b <= a
        Cf = num_free_cameras
        diagonal = torch.arange(Cf, device=device)
        keys = torch.unique(torch.cat([a[lower] * Cf + b[lower], diagonal * Cf + diagonal]))
        rows, columns = keys // Cf, keys % Cf
        offsets = torch.zeros(Cf + 1, dtype=torch.int64, device=device)
        offsets[1:] = torch.cumsum(torch.bincount(rows, minlength=Cf), 0)
        s.cache["camera_pairs"] = CameraPairs(offsets, columns.contiguous(), rows)
    return s.cache["camera_pairs"]


def _kernels() -> object:
    return torch.ops.torch_imgeom


def eliminate(
    Jc: torch.Tensor,
    Jp: torch.Tensor,
    r: torch.Tensor,
    s: Structure,
    camera_damping: torch.Tensor,
    point_damping: torch.Tensor,
    dense: bool | str,
) -> Normals:
    """Eliminate the points from the damped normal equations (``D^2`` given per column); S dense
    (``dense`` True), as the blocks of its camera pairs (``"pairs"``) or not at all (False)."""
    Cf = camera_damping.shape[0]
    if dense == "pairs":
        pairs = camera_pairs(s, Cf)
        if use_cpp(Jc):
            S, rhs, blocks, ftf, inv, etr = _kernels().ba_eliminate_pairs(  # type: ignore[attr-defined]
                Jc, Jp, r, s.obs_camera, s.point_order, s.point_offsets, camera_damping, point_damping, Cf,
                pairs.offsets, pairs.columns,
            )  # fmt: skip
            return Normals(S, rhs, blocks, ftf, inv, etr, pairs)
        normals = _eliminate_torch(Jc, Jp, r, s, camera_damping, point_damping, "pairs")
        normals.pairs = pairs
        return normals
    if use_cpp(Jc):
        S, rhs, blocks, ftf, inv, etr = _kernels().ba_eliminate(  # type: ignore[attr-defined]
            Jc, Jp, r, s.obs_camera, s.point_order, s.point_offsets, camera_damping, point_damping, Cf, dense
        )
        return Normals(S if dense else None, rhs, blocks, ftf, inv, etr)
    return _eliminate_torch(Jc, Jp, r, s, camera_damping, point_damping, dense)


def _eliminate_torch(
    Jc: torch.Tensor,
    Jp: torch.Tensor,
    r: torch.Tensor,
    s: Structure,
    camera_damping: torch.Tensor,
    point_damping: torch.Tensor,
    dense: bool | str,
) -> Normals:
    Cf, nc = camera_damping.shape
    Nf = point_damping.shape[0]
    dtype, device = Jc.dtype, Jc.device
    on_cam = s.obs_camera >= 0
    on_pt = s.obs_point >= 0
    cam_obs = on_cam.nonzero().squeeze(-1)
    pt_obs = s.point_order
    Jct = Jc.transpose(-1, -2)
    Jpt = Jp.transpose(-1, -2)
    ftf = torch.diag_embed(camera_damping).clone()
    ftf.index_add_(0, s.obs_camera[cam_obs], Jct[cam_obs] @ Jc[cam_obs])
    ftr = torch.zeros(Cf, nc, dtype=dtype, device=device)
    ftr.index_add_(0, s.obs_camera[cam_obs], (Jct[cam_obs] @ r[cam_obs].unsqueeze(-1)).squeeze(-1))
    V = torch.diag_embed(point_damping).clone()
    V.index_add_(0, s.obs_point[pt_obs], Jpt[pt_obs] @ Jp[pt_obs])
    etr = torch.zeros(Nf, 3, dtype=dtype, device=device)
    etr.index_add_(0, s.obs_point[pt_obs], (Jpt[pt_obs] @ r[pt_obs].unsqueeze(-1)).squeeze(-1))
    inv = torch.cholesky_inverse(torch.linalg.cholesky(V)) if Nf else V
    if "pairs" not in s.cache:  # observations of free points by free cameras; their pairs per point
        both = (on_cam & on_pt).nonzero().squeeze(-1)
        s.cache["pairs"] = (both, *_pairs(s.obs_point[both]))
    both, first, second = s.cache["pairs"]
    W = Jct[both] @ Jp[both]  # (K, nc, 3)
    T = W @ inv[s.obs_point[both]]
    rhs = ftr.clone()
    rhs.index_add_(0, s.obs_camera[both], -(T @ etr[s.obs_point[both]].unsqueeze(-1)).squeeze(-1))
    cam_a, cam_b = s.obs_camera[both][first], s.obs_camera[both][second]
    products = T[first] @ W[second].transpose(-1, -2)  # (pairs, nc, nc)
    same = cam_a == cam_b
    blocks = ftf.clone()
    blocks.index_add_(0, cam_a[same], -products[same])
    S = None
    if dense == "pairs":
        pairs = camera_pairs(s, Cf)
        lower = cam_b <= cam_a
        keys = pairs.rows * Cf + pairs.columns  # sorted
        slot = torch.searchsorted(keys, cam_a[lower] * Cf + cam_b[lower])
        S = torch.zeros(keys.numel(), nc, nc, dtype=dtype, device=device)
        S.index_add_(0, slot, -products[lower])
        S[torch.searchsorted(keys, torch.arange(Cf, device=device) * (Cf + 1))] += ftf
    elif dense:
        S4 = torch.zeros(Cf * Cf, nc, nc, dtype=dtype, device=device)
        S4.index_add_(0, cam_a * Cf + cam_b, -products)
        S4 = S4.reshape(Cf, Cf, nc, nc)
        S4[torch.arange(Cf), torch.arange(Cf)] += ftf
        S = S4.permute(0, 2, 1, 3).reshape(Cf * nc, Cf * nc)
    return Normals(S, rhs.reshape(-1), blocks, ftf, inv, etr)


def _pairs(group: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """All ordered pairs (i, j) of positions with ``group[i] == group[j]``."""
    order = torch.argsort(group, stable=True)
    sorted_group = group[order]
    counts = torch.unique_consecutive(sorted_group, return_counts=True)[1]
    starts = torch.cumsum(counts, 0) - counts
    sizes = counts * counts
    pair_group = torch.repeat_interleave(torch.arange(counts.numel(), device=group.device), sizes)
    within = torch.arange(int(sizes.sum()), device=group.device) - torch.repeat_interleave(
        torch.cumsum(sizes, 0) - sizes, sizes
    )
    k = counts[pair_group]
    base = starts[pair_group]
    return order[base + within // k], order[base + within % k]


def back_substitute(
    Jc: torch.Tensor, Jp: torch.Tensor, r: torch.Tensor, s: Structure, normals: Normals, y_cameras: torch.Tensor
) -> tuple[torch.Tensor, float]:
    """``y_p = V_p^-1 (E_p^T r - sum_o W_o^T y_F)`` for every free point, ``(Nf, 3)``, and the model
    cost change ``-(J step)^T (r + J step / 2)`` of the step ``-y`` (this process's part)."""
    if use_cpp(Jc):
        y, model = _kernels().ba_back_substitute(  # type: ignore[attr-defined]
            Jc, Jp, r, s.obs_camera, s.point_order, s.point_offsets, normals.point_inverse, normals.etr, y_cameras
        )
        return y, float(model)
    nc = Jc.shape[-1]
    y = y_cameras.reshape(-1, nc)
    both = ((s.obs_camera >= 0) & (s.obs_point >= 0)).nonzero().squeeze(-1)
    z = (Jc[both] @ y[s.obs_camera[both]].unsqueeze(-1)).squeeze(-1)  # F_o y, (K, 2)
    v = normals.etr.clone()
    v.index_add_(0, s.obs_point[both], -(Jp[both].transpose(-1, -2) @ z.unsqueeze(-1)).squeeze(-1))
    y_points = (normals.point_inverse @ v.unsqueeze(-1)).squeeze(-1)
    step = -(Jc @ _gather(y, s.obs_camera).unsqueeze(-1)).squeeze(-1) - (
        Jp @ _gather(y_points, s.obs_point).unsqueeze(-1)
    ).squeeze(-1)
    return y_points, -float((step * (r + 0.5 * step)).sum())


def _gather(rows: torch.Tensor, slots: torch.Tensor) -> torch.Tensor:
    """``rows[slots]`` with zero rows where a slot is -1 (a fixed block)."""
    padded = torch.cat([rows, rows.new_zeros(1, *rows.shape[1:])])
    return padded[torch.where(slots >= 0, slots, rows.shape[0])]


@dataclass
class Scaled:
    """A linearization with its Jacobian's columns scaled (Ceres's Jacobi scaling).

    Attributes:
        Jc, Jp: the scaled Jacobians (zero columns for fixed blocks).
        camera_norms, point_norms: squared column norms of the scaled Jacobian (this process's).
        camera_gradient, point_gradient: ``J^T r`` of the unscaled Jacobian (this process's).
        finite: every residual and Jacobian entry is finite.
    """

    Jc: torch.Tensor
    Jp: torch.Tensor
    camera_norms: torch.Tensor
    point_norms: torch.Tensor
    camera_gradient: torch.Tensor
    point_gradient: torch.Tensor
    finite: bool


def scale(
    Jc: torch.Tensor,
    Jp: torch.Tensor,
    r: torch.Tensor,
    s: Structure,
    camera_scale: torch.Tensor,
    point_scale: torch.Tensor,
) -> Scaled:
    """Scale the Jacobian's columns; their squared norms and the gradient, in one pass."""
    if use_cpp(Jc):
        Jcs, Jps, camera_norms, point_norms, camera_gradient, point_gradient, finite = _kernels().ba_scale(  # type: ignore[attr-defined]
            Jc, Jp, r, s.obs_camera, s.point_order, s.point_offsets, camera_scale, point_scale
        )
        return Scaled(Jcs, Jps, camera_norms, point_norms, camera_gradient, point_gradient, bool(finite))
    Cf = camera_scale.shape[0]
    Nf = point_scale.shape[0]
    finite = bool(torch.isfinite(r).all() & torch.isfinite(Jc).all() & torch.isfinite(Jp).all())
    Jcs = Jc * _gather(camera_scale, s.obs_camera).unsqueeze(-2)
    Jps = Jp * _gather(point_scale, s.obs_point).unsqueeze(-2)
    cam = (s.obs_camera >= 0).nonzero().squeeze(-1)
    pt = (s.obs_point >= 0).nonzero().squeeze(-1)

    def sums(rows: torch.Tensor, slots: torch.Tensor, on: torch.Tensor, n: int) -> torch.Tensor:
        out = rows.new_zeros(n, rows.shape[-1])
        out.index_add_(0, slots[on], rows[on])
        return out

    g_cam = (Jc.transpose(-1, -2) @ r.unsqueeze(-1)).squeeze(-1)
    g_pt = (Jp.transpose(-1, -2) @ r.unsqueeze(-1)).squeeze(-1)
    return Scaled(
        Jcs,
        Jps,
        sums((Jcs * Jcs).sum(-2), s.obs_camera, cam, Cf),
        sums((Jps * Jps).sum(-2), s.obs_point, pt, Nf),
        sums(g_cam, s.obs_camera, cam, Cf),
        sums(g_pt, s.obs_point, pt, Nf),
        finite,
    )


def schur_matvec(Jc: torch.Tensor, Jp: torch.Tensor, s: Structure, normals: Normals, x: torch.Tensor) -> torch.Tensor:
    """``S x`` without forming S: ``(F^T F + D_F^2) x - F^T E V^-1 E^T F x``, ``(Cf * nc,)``."""
    if use_cpp(Jc):
        return _kernels().ba_schur_matvec(  # type: ignore[attr-defined]
            Jc, Jp, s.obs_camera, s.point_order, s.point_offsets, normals.point_inverse, normals.ftf, x
        )
    Cf, nc = normals.ftf.shape[:2]
    xc = x.reshape(Cf, nc)
    out = (normals.ftf @ xc.unsqueeze(-1)).squeeze(-1)
    both = ((s.obs_camera >= 0) & (s.obs_point >= 0)).nonzero().squeeze(-1)
    z = (Jc[both] @ xc[s.obs_camera[both]].unsqueeze(-1)).squeeze(-1)
    u = torch.zeros(normals.etr.shape, dtype=x.dtype, device=x.device)
    u.index_add_(0, s.obs_point[both], (Jp[both].transpose(-1, -2) @ z.unsqueeze(-1)).squeeze(-1))
    w = (normals.point_inverse @ u.unsqueeze(-1)).squeeze(-1)
    back = (Jc[both].transpose(-1, -2) @ (Jp[both] @ w[s.obs_point[both]].unsqueeze(-1))).squeeze(-1)
    out.index_add_(0, s.obs_camera[both], -back)
    return out.reshape(-1)


MatVec = Callable[[torch.Tensor], torch.Tensor]


@dataclass
class BlockJacobi:
    """A block-diagonal preconditioner: ``blocks (B, b, b)`` of the reduced system and the maps
    between its vectors and ``(B, b)`` (``pack``, ``unpack``)."""

    blocks: torch.Tensor
    pack: Callable[[torch.Tensor], torch.Tensor]
    unpack: Callable[[torch.Tensor], torch.Tensor]


class Workspace:
    """Tensors kept from one step to the next, by name: the dense solvers' matrices of a few
    hundred MB, which a fresh allocation pays for again in page faults at every step (at 400 COLMAP
    images, 0.35 s of the 0.94 s a step took)."""

    def __init__(self) -> None:
        self._tensors: dict[str, torch.Tensor] = {}

    def get(self, name: str, like: torch.Tensor, shape: tuple[int, ...], fortran: bool = False) -> torch.Tensor:
        """An uninitialized ``shape`` tensor of ``like``'s dtype and device (column-major when
        ``fortran``), the one this name got last time when it matches."""
        old = self._tensors.get(name)
        strides = (1, shape[0]) if fortran else None
        if (
            old is None
            or old.shape != shape
            or old.dtype != like.dtype
            or old.device != like.device
            or (strides is not None and old.stride() != strides)
        ):
            if strides is not None:
                old = torch.empty_strided(shape, strides, dtype=like.dtype, device=like.device)
            else:
                old = torch.empty(shape, dtype=like.dtype, device=like.device)
            self._tensors[name] = old
        return old


class DenseSchur:
    """The reduced camera system ``S y = b`` by dense Cholesky of ``S`` (its lower triangle):
    Ceres's DENSE_SCHUR, up to a few hundred cameras."""

    dense = True  # ``eliminate`` builds S

    def __init__(self, options: SolverOptions, tangent: int) -> None:
        self.options, self.tangent = options, tangent
        self.workspace = Workspace()  # the factor, column-major (LAPACK's layout: no copy)

    def solve(
        self,
        normals: Normals,
        matvec: MatVec,  # noqa: ARG002 (the iterative solver's)
        preconditioner: BlockJacobi | None,  # noqa: ARG002
    ) -> tuple[torch.Tensor | None, int]:
        """``(y, iterations)``; y None when S is not positive definite."""
        assert normals.S is not None
        if normals.S.numel() == 0:
            return normals.rhs.clone(), 1
        S = normals.S
        if S.requires_grad or S.dim() != 2:
            factor, info = torch.linalg.cholesky_ex(S)
        else:
            factor = self.workspace.get("factor", S, tuple(S.shape), fortran=True)
            info = self.workspace.get("info", torch.empty(0, dtype=torch.int32, device=S.device), ())
            torch.linalg.cholesky_ex(S, out=(factor, info))
        if int(info) != 0:
            return None, 1
        # two triangular solves: cholesky_solve took 0.32 s at 6,000 unknowns (1,000 COLMAP
        # images), these 0.017 s, the same bits
        half = torch.linalg.solve_triangular(factor, normals.rhs.unsqueeze(-1), upper=False)
        return torch.linalg.solve_triangular(factor.mT, half, upper=True).squeeze(-1), 1


class SparseSchur:
    """The reduced camera system by a sparse Cholesky of its camera-pair blocks (CHOLMOD through
    cholespy): Ceres's SPARSE_SCHUR, COLMAP's choice from 50 to 1,000 images. Needs
    ``pip install cholespy`` (the ``sparse`` extra)."""

    dense = "pairs"  # ``eliminate`` builds S's camera-pair blocks

    def __init__(self, options: SolverOptions, tangent: int) -> None:
        self.options, self.tangent = options, tangent
        if importlib.util.find_spec("cholespy") is None or sys.modules.get("cholespy", True) is None:
            raise ImportError(
                "bundle_adjust: solver='sparse_schur' needs cholespy (pip install cholespy, or the "
                "torch_imgeom[sparse] extra); 'dense_schur' and 'iterative_schur' need nothing"
            )

    def solve(
        self,
        normals: Normals,
        matvec: MatVec,  # noqa: ARG002 (the iterative solver's)
        preconditioner: BlockJacobi | None,  # noqa: ARG002
    ) -> tuple[torch.Tensor | None, int]:
        """``(y, iterations)``; y None when the factorization fails (S not positive definite)."""
        import cholespy

        assert isinstance(normals.S, SparseSystem)
        system = normals.S
        n = system.size
        if n == 0:
            return normals.rhs.clone(), 1
        try:
            factor = cholespy.CholeskySolverD(
                n, system.rows.numpy(), system.cols.numpy(), system.values.numpy(), cholespy.MatrixType.COO
            )
        except (RuntimeError, ValueError):
            return None, 1
        b = normals.rhs.detach().to(torch.float64).cpu().numpy().copy()
        x = b.copy()
        factor.solve(b, x)
        return torch.from_numpy(x).to(normals.rhs), 1


@dataclass
class SparsePattern:
    """Where S's camera-pair blocks go in the lower triangle of the unknowns' sparse matrix, found
    once per problem (``of_pairs``) so that each step only scatters the blocks' values there.

    With each block column's unknown ``column_unknown (Cf, nc)`` (-1: none): a diagonal block's
    entries with ``u >= v`` (the block is whole and symmetric), every entry of an off-diagonal block
    at ``(max, min)`` of its unknowns, twice where both are one unknown (a shared intrinsic seen
    from two cameras: the entry and its transpose land on one diagonal element).
    """

    size: int
    entry: torch.Tensor  # (E,) indices into the blocks' values
    position: torch.Tensor  # (E,) each entry's place among the nonzeros
    weight: torch.Tensor  # (E,) 1 or 2
    diagonal: torch.Tensor  # (size,) the diagonal's places (the damping)
    rows: torch.Tensor  # (nnz,) int32, lower triangle
    cols: torch.Tensor  # (nnz,) int32

    @classmethod
    def of_pairs(cls, pairs: CameraPairs, column_unknown: torch.Tensor, size: int) -> SparsePattern:
        nc = column_unknown.shape[1]
        R = column_unknown[pairs.rows][:, :, None].expand(-1, nc, nc).reshape(-1)
        C = column_unknown[pairs.columns][:, None, :].expand(-1, nc, nc).reshape(-1)
        on_diagonal = (pairs.rows == pairs.columns)[:, None, None].expand(-1, nc, nc).reshape(-1)
        entry = ((R >= 0) & (C >= 0) & (~on_diagonal | (R >= C))).nonzero().squeeze(-1)
        R, C, on_diagonal = R[entry], C[entry], on_diagonal[entry]
        u, v = torch.maximum(R, C), torch.minimum(R, C)
        weight = torch.where(~on_diagonal & (u == v), 2.0, 1.0).to(torch.float64)
        diagonal = torch.arange(size, device=R.device)
        keys, inverse = torch.unique(torch.cat([u * size + v, diagonal * (size + 1)]), return_inverse=True)
        return cls(
            size,
            entry,
            inverse[: entry.numel()],
            weight,
            inverse[entry.numel() :],
            (keys // size).to(torch.int32).cpu(),
            (keys % size).to(torch.int32).cpu(),
        )

    def values(self, blocks: torch.Tensor, damping: torch.Tensor | None) -> torch.Tensor:
        """The nonzeros ``(nnz,)`` float64 of these blocks, plus ``damping`` on the diagonal."""
        out = torch.zeros(self.rows.numel(), dtype=torch.float64, device=blocks.device)
        out.index_add_(0, self.position, blocks.reshape(-1)[self.entry].to(torch.float64) * self.weight)
        if damping is not None:
            out.index_add_(0, self.diagonal, damping.to(torch.float64))
        return out


@dataclass
class SparseSystem:
    """A symmetric sparse matrix of ``size`` unknowns: its lower triangle's nonzeros (CPU int32
    indices, float64 values: cholespy's COO input, which it reads as symmetric)."""

    size: int
    rows: torch.Tensor
    cols: torch.Tensor
    values: torch.Tensor

    @classmethod
    def of(cls, pattern: SparsePattern, blocks: torch.Tensor, damping: torch.Tensor | None) -> SparseSystem:
        return cls(pattern.size, pattern.rows, pattern.cols, pattern.values(blocks, damping).cpu())


class IterativeSchur:
    """Ceres's ITERATIVE_SCHUR: conjugate gradients on the implicit ``S`` (``matvec``), the
    Schur-Jacobi preconditioner, and Ceres's quadratic-model stopping rule (``eta``)."""

    dense = False

    def __init__(self, options: SolverOptions, tangent: int) -> None:
        self.options, self.tangent = options, tangent

    def solve(
        self, normals: Normals, matvec: MatVec, preconditioner: BlockJacobi | None
    ) -> tuple[torch.Tensor | None, int]:
        """``(y, iterations)``; y None on a breakdown (a singular preconditioner, rho or beta 0 or inf)."""
        assert preconditioner is not None
        o = self.options
        b = normals.rhs
        x = torch.zeros_like(b)
        if float(torch.linalg.vector_norm(b)) == 0.0:
            return x, 0
        block_factor, info = torch.linalg.cholesky_ex(preconditioner.blocks)
        if bool((info != 0).any()):
            return None, 0
        block_inverse = torch.cholesky_inverse(block_factor)

        def precondition(v: torch.Tensor) -> torch.Tensor:
            return preconditioner.unpack((block_inverse @ preconditioner.pack(v).unsqueeze(-1)).squeeze(-1))

        r = b.clone()  # b - A x with x = 0
        p = torch.zeros_like(b)
        rho = 1.0
        Q0 = 0.0  # -x'(b + r)
        iterations = 0
        for iterations in range(1, o.max_linear_solver_iterations + 1):
            z = precondition(r)
            last_rho = rho
            rho = float(r @ z)
            if rho == 0.0 or math.isinf(rho):
                return None, iterations
            if iterations == 1:
                p = z
            else:
                beta = rho / last_rho
                if beta == 0.0 or math.isinf(beta):
                    return None, iterations
                p = z + beta * p
            q = matvec(p)
            pq = float(p @ q)
            if pq <= 0 or math.isinf(pq):
                break  # indefinite: no more progress (Ceres: NO_CONVERGENCE, the step is used)
            alpha = rho / pq
            if math.isinf(alpha):
                return None, iterations
            x = x + alpha * p
            # every residual_reset_period iterations from scratch: the recurrence drifts
            r = b - matvec(x) if iterations % o.residual_reset_period == 0 else r - alpha * q
            Q1 = -float(x @ (b + r))
            zeta = iterations * (Q1 - Q0) / Q1
            if zeta < o.eta:
                break
            Q0 = Q1
        return x, iterations


#: The reduced-camera solvers by name (``bundle_adjust``'s ``solver``).
LINEAR_SOLVERS: dict[str, type[DenseSchur] | type[SparseSchur] | type[IterativeSchur]] = {
    "dense_schur": DenseSchur,
    "sparse_schur": SparseSchur,
    "iterative_schur": IterativeSchur,
}

"""Inputs for every op, for the C++-vs-torch tests (helpers only, no tests here)."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch

import torch_imgeom
from torch_imgeom import jacobians

Shape = tuple[int, ...]


def _small_angles(omega: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """Scale some vectors to tiny and sub-1 angles, so both series branches run."""
    if omega.dim() < 2 or omega.shape[0] == 0:
        return omega
    scale = torch.ones((*omega.shape[:-1], 1), dtype=omega.dtype)
    flat = scale.view(-1)
    flat[0::3] = 1e-4
    flat[1::3] = 0.3
    return omega * scale


def _randn(shape: Sequence[int], dtype: torch.dtype, g: torch.Generator) -> torch.Tensor:
    return torch.randn(tuple(shape), generator=g, dtype=torch.float64).to(dtype)


def _camera(batch: Shape, k: int, dtype: torch.dtype, g: torch.Generator, depth: float) -> torch.Tensor:
    M = 0.3 * _randn((*batch, 3, k), dtype, g)
    M[..., 0, 0] += 1.0
    M[..., 1, 1] += 1.0
    M[..., 2, k - 1] += depth
    return M


def _points(batch: Shape, k: int, dtype: torch.dtype, g: torch.Generator) -> torch.Tensor:
    x = _randn((*batch, k), dtype, g)
    x[..., k - 1] = 1.0 + 0.1 * x[..., k - 1]
    return x


Maker = Callable[[Sequence[Shape], torch.dtype, torch.Generator], tuple[torch.Tensor, ...]]

# name -> (public function, explicit-Jacobian function, maker of inputs from per-argument batch shapes)
CASES: dict[str, tuple[Callable, Callable, Maker]] = {
    "sinc": (
        torch_imgeom.sinc,
        jacobians.sinc,
        lambda b, dt, g: (_small_angles(3.0 * _randn((*b[0], 1), dt, g), g).squeeze(-1),),
    ),
    "parameterize_homogeneous": (
        torch_imgeom.parameterize_homogeneous,
        jacobians.parameterize_homogeneous,
        lambda b, dt, g: (_randn((*b[0], 4), dt, g),),
    ),
    "deparameterize_homogeneous": (
        torch_imgeom.deparameterize_homogeneous,
        jacobians.deparameterize_homogeneous,
        lambda b, dt, g: (_small_angles(_randn((*b[0], 3), dt, g), g),),
    ),
    "normalize_homogeneous_parameter": (
        torch_imgeom.normalize_homogeneous_parameter,
        jacobians.normalize_homogeneous_parameter,
        lambda b, dt, g: (4.0 * _randn((*b[0], 2), dt, g),),
    ),
    "vector_norm": (torch_imgeom.vector_norm, jacobians.vector_norm, lambda b, dt, g: (_randn((*b[0], 3), dt, g),)),
    "project_points": (
        torch_imgeom.project_points,
        jacobians.project_points,
        lambda b, dt, g: (_camera(b[0], 4, dt, g, 5.0), _points(b[1], 4, dt, g)),
    ),
    "apply_homography": (
        torch_imgeom.apply_homography,
        jacobians.apply_homography,
        lambda b, dt, g: (_camera(b[0], 3, dt, g, 3.0), _points(b[1], 3, dt, g)),
    ),
    "affine_transform": (
        torch_imgeom.affine_transform,
        jacobians.affine_transform,
        lambda b, dt, g: (_randn((*b[0], 2, 3), dt, g), _randn((*b[1], 2), dt, g), _randn((*b[2], 3), dt, g)),
    ),
    "rotate_angle_axis": (
        torch_imgeom.rotate_angle_axis,
        jacobians.rotate_angle_axis,
        lambda b, dt, g: (_small_angles(_randn((*b[0], 3), dt, g), g), _randn((*b[1], 3), dt, g)),
    ),
    "angle_axis_to_rotation_matrix": (
        torch_imgeom.angle_axis_to_rotation_matrix,
        jacobians.angle_axis_to_rotation_matrix,
        lambda b, dt, g: (_small_angles(2.0 * _randn((*b[0], 3), dt, g), g),),
    ),
    "project_points_normalized": (
        torch_imgeom.project_points_normalized,
        jacobians.project_points_normalized,
        lambda b, dt, g: (
            _small_angles(0.5 * _randn((*b[0], 3), dt, g), g),
            0.3 * _randn((*b[1], 3), dt, g) + torch.tensor([0.0, 0.0, 5.0], dtype=dt),
            _randn((*b[2], 3), dt, g),
        ),
    ),
}

ARITY = {
    name: len(maker([()] * 3, torch.float64, torch.Generator().manual_seed(0))) for name, (_, _, maker) in CASES.items()
}


def make_inputs(name: str, batches: Sequence[Shape], dtype: torch.dtype, seed: int = 0) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(seed)
    return CASES[name][2](list(batches), dtype, g)


def batch_patterns(name: str) -> dict[str, list[Shape]]:
    """Per-argument batch shapes: same batch, broadcast, shared first argument, empty."""
    k = ARITY[name]
    patterns = {
        "scalar": [()] * k,
        "batch7": [(7,)] * k,
        "batch3x4x5": [(3, 4, 5)] * k,
        "empty": [(0,)] * k,
    }
    if k > 1:
        patterns["shared_first"] = [(), *[(6,)] * (k - 1)]
        patterns["partial_broadcast"] = [(3, 1), *[(1, 4)] * (k - 1)]
        patterns["empty_shared"] = [(), *[(0,)] * (k - 1)]
    return patterns


def non_contiguous(x: torch.Tensor) -> torch.Tensor:
    """The same values with stride 2 in every dim."""
    y = torch.empty((*x.shape, 2), dtype=x.dtype).select(-1, 0)
    y.copy_(x)
    assert not y.is_contiguous() or y.numel() <= 1
    return y

"""Synthetic bundle-adjustment problems with known truth, in the BAL format.

Cameras on a ring looking at a cloud of points (the BAL convention: they look down their -z
axis), each point seen by a few random cameras, observations projected by the BAL camera
model with Gaussian pixel noise, and a start perturbed from the truth. ``write_bal`` writes a
problem as a BAL text file (for native Ceres in ``make bench``).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import torch

from .._checks import check_int
from ..bal import BALProblem
from ..projection import project_points_bal


@dataclass(frozen=True)
class Truth:
    """The cameras ``(C, 9)`` and points ``(N, 3)`` the observations were made from."""

    cameras: torch.Tensor
    points: torch.Tensor


def _angle_axis(R: torch.Tensor) -> torch.Tensor:
    """Angle-axis vectors of rotation matrices ``(*, 3, 3)`` through unit quaternions (Shepperd)."""
    trace = R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2]
    w = 0.5 * torch.sqrt(torch.clamp(1.0 + trace, min=1e-12))
    xyz = torch.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    xyz = xyz / (4.0 * w.unsqueeze(-1))
    s = torch.linalg.vector_norm(xyz, dim=-1, keepdim=True)
    angle = 2.0 * torch.atan2(s, w.unsqueeze(-1))
    return torch.where(s > 0, xyz / torch.where(s > 0, s, 1.0) * angle, 2.0 * xyz)


def synthetic_problem(
    num_cameras: int = 50,
    num_points: int = 10000,
    *,
    views_per_point: tuple[int, int] = (2, 6),
    noise: float = 0.5,
    perturbation: float = 0.01,
    seed: int = 0,
    dtype: torch.dtype = torch.float64,
) -> tuple[BALProblem, Truth]:
    """A BAL problem with known truth.

    Args:
        num_cameras: cameras on a ring of radius 10 around the points, looking at the origin.
        num_points: points uniform in a cube of side 4 at the origin.
        views_per_point: each point is observed by a uniform number of distinct cameras in this
            range (clamped to ``num_cameras``), drawn from a window of ``3 * max`` consecutive
            cameras around the ring.
        noise: pixel noise, standard deviation.
        perturbation: relative perturbation of the start (rotations and points: this many
            radians and units times 10; translations, focal lengths proportionally). Camera 0
            starts at the truth: held fixed (``fixed_cameras=[0]``), it fixes six of the seven
            gauge freedoms (all but scale) and the truth stays reachable.
        seed: the random seed.
        dtype: floating dtype of the tensors.

    Returns:
        ``(problem, truth)``: the ``BALProblem`` (its cameras and points the perturbed start) and
        the ``Truth``.

    Example:
        >>> from torch_imgeom.ba import synthetic_problem
        >>> problem, truth = synthetic_problem(num_cameras=5, num_points=100, seed=1)
        >>> problem.num_cameras, problem.num_points, problem.num_observations >= 200
        (5, 100, True)
    """
    fn = "synthetic_problem"
    check_int(fn, "num_cameras", num_cameras, 2)
    check_int(fn, "num_points", num_points, 1)
    check_int(fn, "seed", seed, 0)
    if (
        not isinstance(views_per_point, tuple | list)
        or len(views_per_point) != 2
        or not all(isinstance(v, int) and not isinstance(v, bool) for v in views_per_point)
        or not 1 <= views_per_point[0] <= views_per_point[1]
    ):
        raise ValueError(
            f"{fn}: 'views_per_point' must be (low, high) ints with 1 <= low <= high, got {views_per_point!r}"
        )
    for name, value in (("noise", noise), ("perturbation", perturbation)):
        if isinstance(value, bool) or not isinstance(value, int | float) or not 0 <= value < math.inf:
            raise ValueError(f"{fn}: '{name}' must be a finite number >= 0, got {value!r}")
    if dtype not in (torch.float32, torch.float64):
        raise TypeError(f"{fn}: 'dtype' must be torch.float32 or torch.float64 (the solver's dtypes), got {dtype!r}")
    g = torch.Generator().manual_seed(seed)
    f64 = torch.float64
    angles = torch.arange(num_cameras, dtype=f64) * (2 * math.pi / max(num_cameras, 1))
    centers = torch.stack(
        [10 * torch.cos(angles), 10 * torch.sin(angles), 2 * torch.randn(num_cameras, generator=g, dtype=f64)], -1
    )
    z_axis = centers / torch.linalg.vector_norm(centers, dim=-1, keepdim=True)  # looks down -z: -z toward the origin
    up = torch.tensor([0.0, 0.0, 1.0], dtype=f64).expand_as(z_axis)
    x_axis = torch.linalg.cross(up, z_axis, dim=-1)
    x_axis = x_axis / torch.linalg.vector_norm(x_axis, dim=-1, keepdim=True)
    y_axis = torch.linalg.cross(z_axis, x_axis, dim=-1)
    R = torch.stack([x_axis, y_axis, z_axis], dim=-2)  # rows: the camera's axes in the world
    t = -(R @ centers.unsqueeze(-1)).squeeze(-1)
    focal = 500.0 + 50.0 * torch.randn(num_cameras, 1, generator=g, dtype=f64)
    k = torch.cat(
        [
            0.05 * torch.randn(num_cameras, 1, generator=g, dtype=f64),
            0.005 * torch.randn(num_cameras, 1, generator=g, dtype=f64),
        ],
        -1,
    )
    cameras = torch.cat([_angle_axis(R), t, focal, k], dim=-1)
    points = 4.0 * torch.rand(num_points, 3, generator=g, dtype=f64) - 2.0
    lo, hi = views_per_point
    lo, hi = max(1, min(lo, num_cameras)), max(1, min(hi, num_cameras))
    views = torch.randint(lo, hi + 1, (num_points,), generator=g)
    # A point's cameras: distinct ones in a window of 3 * hi cameras from a random first one
    # around the ring, so that neighbouring cameras share points as along a capture path (and
    # memory stays O(N * hi), not O(N * C)).
    window = min(num_cameras, 3 * hi)
    first = torch.randint(0, num_cameras, (num_points, 1), generator=g)
    offsets = torch.topk(torch.rand(num_points, window, generator=g), hi, dim=-1).indices
    keep = torch.arange(hi).expand(num_points, -1) < views.unsqueeze(-1)
    point_index = torch.arange(num_points).unsqueeze(-1).expand(-1, hi)[keep]
    camera_index = ((first + offsets) % num_cameras)[keep]
    order = torch.argsort(point_index * num_cameras + camera_index)
    point_index, camera_index = point_index[order], camera_index[order]
    observed = project_points_bal(cameras[camera_index], points[point_index])
    observed = observed + noise * torch.randn(observed.shape, generator=g, dtype=f64)
    start_cameras = cameras.clone()
    start_cameras[:, 0:3] += perturbation * torch.randn(num_cameras, 3, generator=g, dtype=f64)
    start_cameras[:, 3:6] += 10 * perturbation * torch.randn(num_cameras, 3, generator=g, dtype=f64)
    start_cameras[:, 6] *= 1.0 + perturbation * torch.randn(num_cameras, generator=g, dtype=f64)
    start_points = points + 10 * perturbation * torch.randn(num_points, 3, generator=g, dtype=f64)
    start_cameras[0] = cameras[0]  # the gauge: held fixed, camera 0 leaves the truth reachable
    problem = BALProblem(
        cameras=start_cameras.to(dtype),
        points=start_points.to(dtype),
        camera_index=camera_index,
        point_index=point_index,
        observations=observed.to(dtype),
    )
    return problem, Truth(cameras.to(dtype), points.to(dtype))


def write_bal(problem: BALProblem, path: str | os.PathLike[str]) -> None:
    """Write ``problem`` as a BAL text file (``%.17g``: float64 round-trips exactly).

    Args:
        problem: the problem.
        path: the file to write.
    """
    lines = [f"{problem.num_cameras} {problem.num_points} {problem.num_observations}"]
    obs = problem.observations.double().tolist()
    for c, p, (x, y) in zip(problem.camera_index.tolist(), problem.point_index.tolist(), obs, strict=True):
        lines.append(f"{c} {p} {x:.17g} {y:.17g}")
    for row in problem.cameras.double().tolist() + problem.points.double().tolist():
        lines.extend(f"{v:.17g}" for v in row)
    with open(path, "w", encoding="ascii") as f:
        f.write("\n".join(lines) + "\n")

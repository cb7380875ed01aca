"""The "Bundle Adjustment in the Large" (BAL) data format and camera model.

A BAL file holds whitespace-separated tokens: ``num_cameras num_points num_observations``;
per observation ``camera_index point_index x y``; 9 values per camera (angle-axis ``w``,
translation ``t``, focal ``f``, radial ``k1``, ``k2``); 3 per point. The camera model is

    P = R(w) X + t;  p = -P / P.z;  d = 1 + k1 |p|^2 + k2 |p|^4;  predicted = f d p,

with residual ``predicted - observed`` (pixels) and cost ``0.5 * sum residual^2``, as in
Ceres's BAL example. The projection and its Jacobians are the op ``torch_imgeom.project_points_bal`` (seed
section 7 chained with the sign flip, distortion and focal length).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass

import torch

from . import jacobians
from .projection import project_points_bal


@dataclass(frozen=True)
class BALProblem:
    """A parsed BAL problem.

    Attributes:
        cameras: ``(C, 9)`` rows ``w (3), t (3), f, k1, k2``.
        points: ``(N, 3)`` world points.
        camera_index: ``(O,)`` int64 camera of each observation.
        point_index: ``(O,)`` int64 point of each observation.
        observations: ``(O, 2)`` observed image points, pixels.
    """

    cameras: torch.Tensor
    points: torch.Tensor
    camera_index: torch.Tensor
    point_index: torch.Tensor
    observations: torch.Tensor

    @property
    def num_cameras(self) -> int:
        """Number of cameras ``C``."""
        return self.cameras.shape[0]

    @property
    def num_points(self) -> int:
        """Number of points ``N``."""
        return self.points.shape[0]

    @property
    def num_observations(self) -> int:
        """Number of observations ``O``."""
        return self.observations.shape[0]


def _parse(tokens: list[str], positions: Sequence[int], kind: type, source: str, what: str) -> list[int] | list[float]:
    """``kind`` (int or float) of each token; the error names the first bad one and its position."""
    try:
        return [kind(tok) for tok in tokens]
    except ValueError:
        for tok, position in zip(tokens, positions, strict=True):
            try:
                kind(tok)
            except ValueError:
                expected = "integers" if kind is int else "numbers"
                raise ValueError(f"{source}: {what} must be {expected}, got {tok!r} at token {position}") from None
        raise


def parse_bal(text: str, *, source: str = "<string>", dtype: torch.dtype = torch.float64) -> BALProblem:
    """Parse the text of a BAL file.

    Args:
        text: the whole file.
        source: name used in error messages.
        dtype: floating dtype of the returned tensors.

    Returns:
        The ``BALProblem``.

    Raises:
        ValueError: on a malformed file: bad header, a truncated file or trailing data,
            non-numeric tokens, indices out of range, non-finite values.

    Example:
        >>> from torch_imgeom.bal import parse_bal
        >>> problem = parse_bal("1 1 1\\n0 0 -1.5 2.0\\n0 0 0 0 0 0 1 0 0\\n0 0 -1\\n")
        >>> problem.num_cameras, problem.observations.tolist()
        (1, [[-1.5, 2.0]])
        >>> parse_bal("1 1 2\\n0 0 1 1\\n")
        Traceback (most recent call last):
        ...
        ValueError: <string>: truncated: header 1 1 2 needs 23 tokens, got 7 (ends in observation 1 of 2)
    """
    tokens = text.split()
    if len(tokens) < 3:
        raise ValueError(f"{source}: truncated: expected a header 'num_cameras num_points num_observations'")
    n_cam, n_pt, n_obs = (int(v) for v in _parse(tokens[:3], range(3), int, source, "the header counts"))
    if n_cam < 1 or n_pt < 1 or n_obs < 1:
        raise ValueError(f"{source}: header counts must be positive, got {n_cam} {n_pt} {n_obs}")
    obs_end = 3 + 4 * n_obs
    cam_end = obs_end + 9 * n_cam
    expected = cam_end + 3 * n_pt
    if len(tokens) < expected:
        got = len(tokens)
        if got < obs_end:
            where = f"observation {(got - 3) // 4} of {n_obs}"
        elif got < cam_end:
            where = f"camera {(got - obs_end) // 9} of {n_cam}"
        else:
            where = f"point {(got - cam_end) // 3} of {n_pt}"
        raise ValueError(
            f"{source}: truncated: header {n_cam} {n_pt} {n_obs} needs {expected} tokens, got {got} (ends in {where})"
        )
    if len(tokens) > expected:
        raise ValueError(
            f"{source}: {len(tokens) - expected} tokens of trailing data after the {expected} that header "
            f"{n_cam} {n_pt} {n_obs} needs (wrong counts?)"
        )
    obs = tokens[3:obs_end]
    cam_idx = torch.tensor(_parse(obs[0::4], range(3, obs_end, 4), int, source, "camera indices"), dtype=torch.int64)
    pt_idx = torch.tensor(_parse(obs[1::4], range(4, obs_end, 4), int, source, "point indices"), dtype=torch.int64)
    xy = torch.tensor(
        _parse(
            [tok for i, tok in enumerate(obs) if i % 4 >= 2],
            [i + 3 for i in range(4 * n_obs) if i % 4 >= 2],
            float,
            source,
            "observations",
        ),
        dtype=torch.float64,
    ).reshape(n_obs, 2)
    cameras = torch.tensor(
        _parse(tokens[obs_end:cam_end], range(obs_end, cam_end), float, source, "camera parameters"),
        dtype=torch.float64,
    ).reshape(n_cam, 9)
    points = torch.tensor(
        _parse(tokens[cam_end:], range(cam_end, expected), float, source, "point coordinates"), dtype=torch.float64
    ).reshape(n_pt, 3)
    for name, idx, count in (("camera", cam_idx, n_cam), ("point", pt_idx, n_pt)):
        bad = ((idx < 0) | (idx >= count)).nonzero().flatten()
        if bad.numel():
            i = int(bad[0])
            raise ValueError(
                f"{source}: observation {i} has {name} index {int(idx[i])}, expected 0..{count - 1} "
                f"({bad.numel()} such observations)"
            )
    for name, values in (("observations", xy), ("camera parameters", cameras), ("point coordinates", points)):
        if not torch.isfinite(values).all():
            raise ValueError(f"{source}: {name} contain non-finite values")
    return BALProblem(
        cameras=cameras.to(dtype),
        points=points.to(dtype),
        camera_index=cam_idx,
        point_index=pt_idx,
        observations=xy.to(dtype),
    )


def load_bal(path: str | os.PathLike[str], *, dtype: torch.dtype = torch.float64) -> BALProblem:
    """Read a BAL file (see ``parse_bal`` for the checks).

    Args:
        path: the file.
        dtype: floating dtype of the returned tensors.

    Returns:
        The ``BALProblem``.

    Example:
        >>> import pathlib, tempfile
        >>> from torch_imgeom.bal import load_bal
        >>> with tempfile.TemporaryDirectory() as d:
        ...     path = pathlib.Path(d, "tiny.txt")
        ...     _ = path.write_text("1 1 1\\n0 0 0.5 0.5\\n0 0 0 0 0 0 1 0 0\\n0 0 -1")
        ...     load_bal(path).num_observations
        1
    """
    with open(path, encoding="ascii") as f:
        return parse_bal(f.read(), source=os.fspath(path), dtype=dtype)


def bal_project(camera: torch.Tensor, X: torch.Tensor) -> torch.Tensor:
    """Predicted BAL image points: ``torch_imgeom.project_points_bal`` (differentiable).

    Args:
        camera: BAL cameras ``w, t, f, k1, k2``, shape ``(*, 9)`` (radians, world units, pixels).
        X: world points, shape ``(*, 3)``.

    Returns:
        Predicted image points in pixels, shape ``(*, 2)``.

    Example:
        >>> import torch
        >>> from torch_imgeom.bal import bal_project
        >>> camera = torch.tensor([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 100.0, 0.0, 0.0])
        >>> bal_project(camera, torch.tensor([1.0, 2.0, -4.0]))
        tensor([25., 50.])
    """
    return project_points_bal(camera, X)


def bal_project_jacobians(camera: torch.Tensor, X: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Predicted BAL image points and their Jacobians against the pose (``w``, ``t``).

    Args:
        camera: BAL cameras, shape ``(*, 9)``.
        X: world points, shape ``(*, 3)``.

    Returns:
        ``(predicted (*, 2), J_w (*, 2, 3), J_t (*, 2, 3))``: the first six columns of
        ``torch_imgeom.jacobians.project_points_bal``'s ``J_camera``.

    Example:
        >>> import torch
        >>> from torch_imgeom.bal import bal_project_jacobians
        >>> camera = torch.tensor([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 100.0, 0.0, 0.0])
        >>> _, _, J_t = bal_project_jacobians(camera, torch.tensor([0.0, 0.0, -4.0]))
        >>> J_t + 0.0  # -f / P.z along x and y (+ 0.0 turns -0. into 0.)
        tensor([[25.,  0.,  0.],
                [ 0., 25.,  0.]])
    """
    predicted, J_camera, _ = jacobians.project_points_bal(camera, X)
    return predicted, J_camera[..., 0:3], J_camera[..., 3:6]


def bal_cost(problem: BALProblem, cameras: torch.Tensor | None = None) -> torch.Tensor:
    """Ceres's cost ``0.5 * sum |predicted - observed|^2`` over all observations.

    Args:
        problem: the BAL problem.
        cameras: ``(C, 9)`` cameras to evaluate instead of ``problem.cameras``.

    Returns:
        The cost, a 0-dim tensor (pixels squared).

    Example:
        >>> from torch_imgeom.bal import bal_cost, parse_bal
        >>> float(bal_cost(parse_bal("1 1 1\\n0 0 3.0 4.0\\n0 0 0 0 0 0 1 0 0\\n0 0 -1")))
        12.5
    """
    cams = problem.cameras if cameras is None else cameras
    predicted = bal_project(cams[problem.camera_index], problem.points[problem.point_index])
    residual = predicted - problem.observations
    return 0.5 * (residual * residual).sum()


@dataclass(frozen=True)
class PoseBatch:
    """The observations of each camera, padded to one length: a batch of pose problems.

    Attributes:
        points: ``(C, K, 3)`` world points seen by each camera (zeros where padded).
        observations: ``(C, K, 2)`` their observed image points.
        mask: ``(C, K)`` bool, true for real observations.
        intrinsics: ``(C, 3)`` ``f, k1, k2`` of each camera.
    """

    points: torch.Tensor
    observations: torch.Tensor
    mask: torch.Tensor
    intrinsics: torch.Tensor


def pose_batch(problem: BALProblem) -> PoseBatch:
    """Group the observations by camera, for motion-only refinement of every camera at once.

    Args:
        problem: the BAL problem.

    Returns:
        The ``PoseBatch`` (``K`` is the largest number of observations of one camera).

    Example:
        >>> from torch_imgeom.bal import parse_bal, pose_batch
        >>> text = "2 1 3\\n0 0 1 1\\n1 0 2 2\\n0 0 3 3\\n" + "0 0 0 0 0 0 1 0 0\\n" * 2 + "0 0 -1"
        >>> pose_batch(parse_bal(text)).mask.tolist()
        [[True, True], [True, False]]
    """
    C = problem.num_cameras
    order = torch.argsort(problem.camera_index, stable=True)
    cams = problem.camera_index[order]
    counts = torch.bincount(cams, minlength=C)
    starts = torch.cumsum(counts, 0) - counts
    slot = torch.arange(cams.numel()) - starts[cams]
    K = int(counts.max())
    dtype = problem.points.dtype
    points = torch.zeros(C, K, 3, dtype=dtype)
    observations = torch.zeros(C, K, 2, dtype=dtype)
    mask = torch.zeros(C, K, dtype=torch.bool)
    points[cams, slot] = problem.points[problem.point_index[order]]
    observations[cams, slot] = problem.observations[order]
    mask[cams, slot] = True
    return PoseBatch(points=points, observations=observations, mask=mask, intrinsics=problem.cameras[:, 6:9].clone())

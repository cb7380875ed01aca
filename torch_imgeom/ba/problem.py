"""The structure of a bundle-adjustment problem: which parameters are free, and the index arrays
that the normal equations walk (observations grouped by point, as Ceres's Schur eliminator)."""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from .._backend import runs_on_cpp


def use_cpp(x: torch.Tensor) -> bool:
    """Whether bundle adjustment's kernels run in C++ for tensors like ``x``: the library's one
    backend rule (``_backend.runs_on_cpp``: 'cpp' asked for with inputs it cannot run raises)."""
    return runs_on_cpp("bundle_adjust", [x], has_kernel=True)


@dataclass(frozen=True)
class Structure:
    """Free parameters and observation indices of a problem (all int64 tensors on one device).

    Attributes:
        num_cameras, num_points, num_observations: of the whole problem.
        tangent: parameters per free camera (the camera model's, less fixed intrinsics).
        camera_slot: ``(C,)`` the free camera's row in the solver's camera arrays, -1 if fixed.
        point_slot: ``(N,)`` the same for points.
        obs_camera: ``(O,)`` ``camera_slot`` of each observation's camera.
        obs_point: ``(O,)`` ``point_slot`` of each observation's point.
        point_order: ``(K,)`` the observations of free points, grouped by point slot.
        point_offsets: ``(Nf + 1,)``: point slot p's observations are
            ``point_order[point_offsets[p] : point_offsets[p + 1]]``.
        active: ``(O,)`` bool: the observation depends on a free parameter (Ceres keeps only
            those residual blocks; the others are its "fixed cost").
        free_cameras: ``(Cf,)`` the free observed cameras' rows, in slot order.
        free_points: ``(Nf,)`` the same for points.
        unobserved_cameras, unobserved_points: free-declared parameters no observation sees
            (left unchanged, as Ceres drops them).
        points_seen_once: free points with a single observation.
        num_active: active observations.
        cache: index lists the torch path derives once (pairs of observations per point).
    """

    num_cameras: int
    num_points: int
    num_observations: int
    tangent: int
    camera_slot: torch.Tensor
    point_slot: torch.Tensor
    obs_camera: torch.Tensor
    obs_point: torch.Tensor
    point_order: torch.Tensor
    point_offsets: torch.Tensor
    active: torch.Tensor
    free_cameras: torch.Tensor
    free_points: torch.Tensor
    unobserved_cameras: int
    unobserved_points: int
    points_seen_once: int
    num_active: int
    cache: dict = field(default_factory=dict, compare=False, repr=False)  # the torch path's index lists

    @property
    def num_free_cameras(self) -> int:
        return self.free_cameras.numel()

    @property
    def num_free_points(self) -> int:
        return self.point_offsets.numel() - 1

    @property
    def num_parameters(self) -> int:
        """Free parameters: the tangent dimension of the problem."""
        return self.num_free_cameras * self.tangent + 3 * self.num_free_points

    @property
    def num_residuals(self) -> int:
        """Residuals of the active observations."""
        return 2 * self.num_active


def build_structure(
    num_cameras: int,
    num_points: int,
    camera_index: torch.Tensor,
    point_index: torch.Tensor,
    camera_fixed: torch.Tensor,
    point_fixed: torch.Tensor,
    tangent: int,
    seen_cameras: torch.Tensor | None = None,
    *,
    kernel: bool = False,
) -> Structure:
    """The ``Structure`` of observations ``(camera_index, point_index)`` with fixed masks.

    ``seen_cameras`` overrides which cameras count as observed: on one rank of a distributed
    solve, every camera any rank sees, so that every rank numbers the cameras alike. ``kernel``
    (the solve's ``use_cpp``): built by the C++ op ``ba_structure``, else by torch ops (its twin;
    the same tensors, on any device).
    """
    arrays = (camera_index, point_index, camera_fixed, point_fixed, seen_cameras)
    if kernel:
        *tensors, counts = torch.ops.torch_imgeom.ba_structure(*arrays)
        numbers = counts.tolist()
    else:
        *tensors, numbers = _structure_torch(num_cameras, num_points, *arrays)
    camera_slot, point_slot, obs_camera, obs_point, order, offsets, active, free_cameras, free_points = tensors
    unobserved_cameras, unobserved_points, seen_once, num_active = numbers
    return Structure(
        num_cameras=num_cameras,
        num_points=num_points,
        num_observations=camera_index.numel(),
        tangent=tangent,
        camera_slot=camera_slot,
        point_slot=point_slot,
        obs_camera=obs_camera,
        obs_point=obs_point,
        point_order=order,
        point_offsets=offsets,
        active=active,
        free_cameras=free_cameras,
        free_points=free_points,
        unobserved_cameras=unobserved_cameras,
        unobserved_points=unobserved_points,
        points_seen_once=seen_once,
        num_active=num_active,
    )


def _structure_torch(
    num_cameras: int,
    num_points: int,
    camera_index: torch.Tensor,
    point_index: torch.Tensor,
    camera_fixed: torch.Tensor,
    point_fixed: torch.Tensor,
    seen_cameras: torch.Tensor | None,
) -> tuple:
    """What the op ``ba_structure`` returns, by torch ops (any device): its nine tensors, then its
    counts as ints (unobserved cameras, unobserved points, points seen once, active observations)."""
    device = camera_index.device
    if seen_cameras is None:
        seen_cameras = torch.bincount(camera_index, minlength=num_cameras) > 0
    point_counts = torch.bincount(point_index, minlength=num_points)
    seen_points = point_counts > 0
    camera_free = ~camera_fixed & seen_cameras
    point_free = ~point_fixed & seen_points
    camera_slot = torch.full((num_cameras,), -1, dtype=torch.int64, device=device)
    camera_slot[camera_free] = torch.arange(int(camera_free.sum()), device=device)
    point_slot = torch.full((num_points,), -1, dtype=torch.int64, device=device)
    point_slot[point_free] = torch.arange(int(point_free.sum()), device=device)
    obs_camera = camera_slot[camera_index]
    obs_point = point_slot[point_index]
    active = (obs_camera >= 0) | (obs_point >= 0)
    free_obs = (obs_point >= 0).nonzero().squeeze(-1)
    order = free_obs[torch.argsort(obs_point[free_obs], stable=True)]
    counts = torch.bincount(obs_point[free_obs], minlength=int(point_free.sum()))
    offsets = torch.zeros(counts.numel() + 1, dtype=torch.int64, device=device)
    offsets[1:] = torch.cumsum(counts, 0)
    numbers = [
        int((~camera_fixed & ~seen_cameras).sum()),
        int((~point_fixed & ~seen_points).sum()),
        int(((point_counts == 1) & ~point_fixed).sum()),
        int(active.sum()),
    ]
    free = camera_free.nonzero().squeeze(-1), point_free.nonzero().squeeze(-1)
    return camera_slot, point_slot, obs_camera, obs_point, order, offsets, active, *free, numbers

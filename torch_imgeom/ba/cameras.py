"""Camera models for bundle adjustment: what a camera's parameters are and how it projects.

A model is a small class: the number of parameters of a camera, which of them are
intrinsics (that ``fix_intrinsics`` holds constant), and the projection of points by
per-observation cameras with its analytic Jacobians, from the ops of this library. The
bundle adjuster never differentiates a model by autograd.
"""

from __future__ import annotations

from typing import Protocol

import torch

from .. import _backend, _cpp, jacobians
from ..projection import project_points_bal, project_points_normalized
from ..rotation import rotate_angle_axis


class CameraModel(Protocol):
    """What the bundle adjuster needs of a camera model.

    Attributes:
        name: shown in messages.
        num_params: parameters per camera (the columns of ``cameras``).
        num_intrinsics: how many of the *last* parameters are intrinsics (0: none).
    """

    name: str
    num_params: int
    num_intrinsics: int
    # Optional: ``cpp_projection``, the qualified name (``"namespace::name"``) of an op with a CPU
    # kernel ``(cameras (O, P), points (O, 3)) -> (O, 2)`` and a ``name_jacobians`` twin
    # ``-> (x, J_camera, J_point)``: with it the whole loop can run in C++ (minimizer.cpp_loop_runs).
    # Optional: ``depth_sign`` (1.0 or -1.0) where ``depth`` is ``depth_sign * (R(w) X + t)_z`` of the
    # first 6 parameters ``w, t``: the behind-camera count then runs in C++ (``ba_count_behind``).

    def project(self, cameras: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
        """Predicted image points ``(O, 2)`` of points ``(O, 3)`` by cameras ``(O, num_params)``."""
        ...

    def project_jacobians(
        self, cameras: torch.Tensor, points: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(predicted (O, 2), J_camera (O, 2, num_params), J_point (O, 2, 3))``."""
        ...

    def depth(self, cameras: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
        """``(O,)`` each point's depth along its camera's viewing axis: positive in front."""
        ...


def _camera_frame(cameras: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """``R(w) X + t`` for cameras whose first 6 parameters are ``w, t``."""
    return rotate_angle_axis(cameras[..., 0:3], points) + cameras[..., 3:6]


def _depth(sign: float, cameras: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """``sign * (R(w) X + t)_z``: a model's ``depth`` from its ``depth_sign``."""
    return sign * _camera_frame(cameras, points)[..., 2]


class BALCamera:
    """The BAL (Bundler, Snavely) camera of Ceres's BAL example: ``w (3), t (3), f, k1, k2``.

    ``P = R(w) X + t``, ``p = -P[:2] / P[2]``, ``x = f (1 + k1 |p|^2 + k2 |p|^4) p`` in pixels
    (``torch_imgeom.project_points_bal``). ``f, k1, k2`` are the intrinsics.
    """

    name = "BAL camera"
    num_params = 9
    num_intrinsics = 3
    cpp_projection = "torch_imgeom::project_points_bal"
    depth_sign = -1.0  # the BAL camera looks down -z

    def project(self, cameras: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
        return project_points_bal(cameras, points)

    def project_jacobians(
        self, cameras: torch.Tensor, points: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        x, J_camera, J_X = jacobians.project_points_bal(cameras, points)
        return x, J_camera, J_X

    def depth(self, cameras: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
        return _depth(self.depth_sign, cameras, points)


class NormalizedCamera:
    """A calibrated camera ``[R(omega) | t]``: ``omega (3), t (3)``, normalized image points.

    ``x = dehom(R(omega) X + t)`` (seed section 7, ``torch_imgeom.project_points_normalized``),
    as in ``refine_pose``: observations are in normalized coordinates (intrinsics applied
    beforehand, hence fixed). No intrinsics to fix.
    """

    name = "normalized camera"
    num_params = 6
    num_intrinsics = 0
    cpp_projection = None  # its op takes omega and t apart: the Python loop
    depth_sign = 1.0

    def project(self, cameras: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
        return project_points_normalized(cameras[..., 0:3], cameras[..., 3:6], points)

    def project_jacobians(
        self, cameras: torch.Tensor, points: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        x, J_omega, J_t, J_X = jacobians.project_points_normalized(cameras[..., 0:3], cameras[..., 3:6], points)
        return x, torch.cat([J_omega, J_t], dim=-1), J_X

    def depth(self, cameras: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
        return _depth(self.depth_sign, cameras, points)


class ColmapCamera:
    """A COLMAP camera model (``torch_imgeom.cameras``) behind a pose: ``w (3), t (3), params (P)``.

    ``x = project_<model>(params, R(w) X + t)`` in pixels, COLMAP's ``cam_from_world`` as an
    angle-axis ``w`` and a translation ``t``; the ``P`` model parameters (COLMAP's order) are
    the intrinsics. The Jacobians chain the model's analytic ones with Rodrigues's.

    Args:
        model: a ``torch_imgeom.cameras`` model or its name (``"SIMPLE_RADIAL"``).
    """

    def __init__(self, model: str | object) -> None:
        from .. import cameras as camera_models

        self.camera_model = camera_models.model(model) if isinstance(model, str) else model
        self.name = f"COLMAP {self.camera_model.name} camera"  # type: ignore[attr-defined]
        self.num_intrinsics = self.camera_model.num_params  # type: ignore[attr-defined]
        self.num_params = 6 + self.num_intrinsics
        name = self.camera_model.name  # type: ignore[attr-defined]
        self._posed_kernel = f"ba_project_{name.lower()}" if name in camera_models.CPP_MODELS else None
        self.cpp_projection = f"torch_imgeom::{self._posed_kernel}" if self._posed_kernel else None
        self.depth_sign = 1.0

    def _posed(self, cameras: torch.Tensor, points: torch.Tensor, suffix: str) -> object | None:
        """The model's posed C++ kernel (``csrc/ba_camera_kernels.cpp``: rotation, translation and
        projection in one pass) where it runs: CPU float32/float64 tensors that need no derivatives
        of their own, in eager mode. Else None: the composed ops below, differentiable at every
        order, which the kernel is tested against."""
        if self._posed_kernel is None or torch.compiler.is_compiling() or _cpp.needs_torch_formula((cameras, points)):
            return None
        if not _backend.runs_on_cpp(self._posed_kernel, (cameras, points), has_kernel=True):
            return None
        return getattr(torch.ops.torch_imgeom, self._posed_kernel + suffix)

    def project(self, cameras: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
        posed = self._posed(cameras, points, "")
        if posed is not None:
            return posed(cameras, points)  # type: ignore[operator]
        # the model's op: its C++ kernel where it has one (cameras.CPP_MODELS), else the torch path
        return self.camera_model.project(cameras[..., 6:], _camera_frame(cameras, points))  # type: ignore[attr-defined]

    def project_jacobians(
        self, cameras: torch.Tensor, points: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        posed = self._posed(cameras, points, "_jacobians")
        if posed is not None:
            return tuple(posed(cameras, points))  # type: ignore[operator]
        return self.composed_project_jacobians(cameras, points)

    def composed_project_jacobians(
        self, cameras: torch.Tensor, points: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``project_jacobians`` from the library's ops: the rotation's Jacobians chained with the
        model's (the posed kernel's reference, and the path where derivatives are needed)."""
        rotated, J_w, J_v = jacobians.rotate_angle_axis(cameras[..., 0:3], points)
        x, J_params, J_camera_point = self.camera_model.project_op.explicit_jacobians(  # type: ignore[attr-defined]
            cameras[..., 6:], rotated + cameras[..., 3:6]
        )
        J_camera = torch.cat([J_camera_point @ J_w, J_camera_point, J_params], dim=-1)
        return x, J_camera, J_camera_point @ J_v

    def depth(self, cameras: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
        return _depth(self.depth_sign, cameras, points)


CAMERA_MODELS: dict[str, type] = {"bal": BALCamera, "normalized": NormalizedCamera}

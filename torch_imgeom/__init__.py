"""torch_imgeom: imaging-geometry operations with analytic Jacobians for PyTorch.

Every op is differentiable through an analytic backward (double backward, ``torch.func``
and forward mode included); ``torch_imgeom.jacobians`` gives the explicit batched
Jacobians of the same ops.
"""

from . import bal, cameras, jacobians, refine
from ._backend import backend_report, cpp_extension_error, current_backend, has_cpp_extension, use_backend
from .affine import affine_transform
from .homogeneous import deparameterize_homogeneous, normalize_homogeneous_parameter, parameterize_homogeneous
from .norm import vector_norm
from .projection import apply_homography, project_points, project_points_bal, project_points_normalized
from .rotation import angle_axis_to_rotation_matrix, rotate_angle_axis
from .scalar import sinc

__version__ = "0.2.0"

__all__ = [
    "affine_transform",
    "angle_axis_to_rotation_matrix",
    "apply_homography",
    "backend_report",
    "bal",
    "cameras",
    "cpp_extension_error",
    "current_backend",
    "deparameterize_homogeneous",
    "has_cpp_extension",
    "jacobians",
    "normalize_homogeneous_parameter",
    "parameterize_homogeneous",
    "project_points",
    "project_points_bal",
    "project_points_normalized",
    "refine",
    "rotate_angle_axis",
    "sinc",
    "use_backend",
    "vector_norm",
]

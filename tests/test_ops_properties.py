"""Property tests (hypothesis): rotations are orthonormal with det 1, deparameterize
undoes parameterize up to sign, the wrap of eq. 4 round-trips."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from op_data import F64, assert_close_scaled, eps

import torch_imgeom

# the backend fixture only enters a context manager: safe to share between examples
SETTINGS = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
DTYPES = st.sampled_from([torch.float32, torch.float64])


def vectors(n: int, max_norm: float = 1e3):
    """n-vectors: a direction times a log-uniform norm in (1e-12, max_norm), or exactly 0."""
    direction = st.lists(st.floats(-1, 1, allow_nan=False), min_size=n, max_size=n).filter(
        lambda d: sum(x * x for x in d) > 1e-6
    )
    norm = st.one_of(st.just(0.0), st.floats(-12, math.log10(max_norm)).map(lambda e: 10.0**e))
    return st.tuples(direction, norm).map(lambda p: [x * p[1] / math.sqrt(sum(y * y for y in p[0])) for x in p[0]])


@pytest.mark.usefixtures("backend")
@SETTINGS
@given(omega=vectors(3), v=vectors(3, 10.0), dtype=DTYPES)
def test_rotation_is_orthonormal_with_det_one(omega, v, dtype):
    w = torch.tensor(omega, dtype=dtype)
    R = torch_imgeom.angle_axis_to_rotation_matrix(w).to(F64)
    assert_close_scaled(R.T @ R, torch.eye(3, dtype=F64), 16 * eps(dtype), "R^T R")
    assert abs(torch.linalg.det(R).item() - 1.0) <= 16 * eps(dtype)
    # rotate by omega then by -omega gives v back, and rotating keeps the length
    x = torch.tensor(v, dtype=dtype)
    y = torch_imgeom.rotate_angle_axis(w, x)
    scale = 16 * eps(dtype) * (1 + torch.linalg.vector_norm(x.to(F64)))
    assert abs(torch.linalg.vector_norm(y.to(F64)) - torch.linalg.vector_norm(x.to(F64))) <= scale
    assert_close_scaled(torch_imgeom.rotate_angle_axis(-w, y), x.to(F64), scale.item(), "R(-w) R(w) v")


@pytest.mark.usefixtures("backend")
@SETTINGS
@given(v_bar=vectors(4, 1e6).filter(lambda u: any(u)), dtype=DTYPES)
def test_deparameterize_after_parameterize_gives_the_unit_vector_up_to_sign(v_bar, dtype):
    x = torch.tensor(v_bar, dtype=dtype)
    if not torch.linalg.vector_norm(x) > 0:
        return  # underflowed to zero in float32: the zero vector has no parameters
    v = torch_imgeom.parameterize_homogeneous(x)
    assert torch.isfinite(v).all()
    assert torch.linalg.vector_norm(v.to(F64)) <= math.pi * (1 + 2 * eps(dtype))
    back = torch_imgeom.deparameterize_homogeneous(v).to(F64)
    u = x.to(F64) / torch.linalg.vector_norm(x.to(F64))
    sign = -1.0 if (back @ u) < 0 else 1.0
    assert_close_scaled(back, sign * u, 16 * eps(dtype), "deparam(param(v_bar))")


@pytest.mark.usefixtures("backend")
@SETTINGS
@given(v=vectors(3, 1e3), dtype=DTYPES)
def test_wrap_round_trips(v, dtype):
    x = torch.tensor(v, dtype=dtype)
    wrapped = torch_imgeom.normalize_homogeneous_parameter(x)
    cond = 1.0 + torch.linalg.vector_norm(x.to(F64)).item()
    norm = torch.linalg.vector_norm(wrapped.to(F64)).item()
    assert norm <= math.pi + 8 * eps(dtype) * cond
    # idempotent (up to the rounding at exactly pi)
    assert_close_scaled(torch_imgeom.normalize_homogeneous_parameter(wrapped), wrapped.to(F64), 4 * eps(dtype), "")
    # deparameterize changes only by sign
    before = torch_imgeom.deparameterize_homogeneous(x.to(F64))
    after = torch_imgeom.deparameterize_homogeneous(wrapped.to(F64))
    sign = -1.0 if (before @ after) < 0 else 1.0
    assert_close_scaled(after, sign * before, 16 * eps(dtype) * cond, "deparam(wrap(v)) = +-deparam(v)")
    # and parameterize(deparameterize(wrap(v))) = wrap(v), away from the antipodal edge ||v|| = pi
    if norm < math.pi - 1e-3:
        again = torch_imgeom.parameterize_homogeneous(torch_imgeom.deparameterize_homogeneous(wrapped))
        assert_close_scaled(again, wrapped.to(F64), 64 * eps(dtype), "param(deparam(wrap(v)))")

"""solver='sparse_schur': the reduced camera system's camera-pair blocks (ba_eliminate_pairs and its
torch twin) factored by CHOLMOD through cholespy. It takes dense_schur's steps on both backends,
with the block layout and with shared unknowns."""

import math
import sys

import pytest

import torch_imgeom
from torch_imgeom import colmap
from torch_imgeom.ba import bundle_adjust, synthetic_problem

BACKENDS = ["torch", *(["cpp"] if torch_imgeom.has_cpp_extension() else [])]
TIGHT = {"function_tolerance": 0.0, "gradient_tolerance": 1e-10, "parameter_tolerance": 0.0}


@pytest.fixture(scope="module")
def problem():
    p, _ = synthetic_problem(num_cameras=9, num_points=150, seed=3, noise=0.5, views_per_point=(2, 4))
    return p


@pytest.mark.parametrize("backend", BACKENDS)
def test_sparse_schur_takes_dense_schur_s_steps(problem, backend):
    p = problem
    args = (p.cameras, p.points, p.camera_index, p.point_index, p.observations)
    with torch_imgeom.use_backend(backend):
        dense = bundle_adjust(*args, fixed_cameras=[0], max_iterations=5, **TIGHT)
        sparse = bundle_adjust(*args, fixed_cameras=[0], max_iterations=5, solver="sparse_schur", **TIGHT)
    assert sparse.solver == "sparse_schur" and len(sparse.history) == len(dense.history)
    for a, b in zip(dense.history, sparse.history, strict=True):
        assert math.isclose(a.cost, b.cost, rel_tol=1e-10), (a, b)
        assert a.trust_region_radius == b.trust_region_radius
    assert float((dense.cameras - sparse.cameras).abs().max()) < 1e-8


def test_sparse_schur_with_shared_unknowns_takes_dense_schur_s_steps():
    rec = colmap.synthetic_reconstruction(num_images=60, num_points=120, noise=0.5, seed=1)
    auto = colmap.bundle_adjust(rec, solver="sparse_schur")
    assert auto.solver == "sparse_schur" and auto.converged, auto.message
    dense = colmap.bundle_adjust(rec)
    assert dense.solver == "dense_schur"
    assert math.isclose(auto.final_cost, dense.final_cost, rel_tol=1e-9)
    for a, b in zip(dense.history[:4], auto.history[:4], strict=True):
        assert math.isclose(a.cost, b.cost, rel_tol=1e-9)


def test_without_cholespy_sparse_schur_says_what_to_install(problem, monkeypatch):
    monkeypatch.setitem(sys.modules, "cholespy", None)  # import cholespy raises ImportError
    p = problem
    with pytest.raises(ImportError, match="pip install cholespy"):
        bundle_adjust(p.cameras, p.points, p.camera_index, p.point_index, p.observations, solver="sparse_schur")
    assert colmap._auto_solver(600) == "dense_schur" and colmap._auto_solver(5000) == "iterative_schur"


def test_sparse_schur_is_not_distributed(problem):
    p = problem
    with pytest.raises(NotImplementedError, match="sparse_schur' with distributed=True"):
        bundle_adjust(
            p.cameras, p.points, p.camera_index, p.point_index, p.observations, solver="sparse_schur", distributed=True
        )

"""Shared fixtures: backends, dtypes, batch shapes."""

import pytest
import torch

import torch_imgeom

BACKENDS = ["torch", *(["cpp"] if torch_imgeom.has_cpp_extension() else [])]
DTYPES = [torch.float32, torch.float64]
BATCH_SHAPES = [(), (1,), (7,), (3, 4, 5)]


@pytest.fixture(params=BACKENDS)
def backend(request):
    """Run the test under each available backend (the C++ path when it is built)."""
    with torch_imgeom.use_backend(request.param):
        yield request.param


@pytest.fixture(params=DTYPES, ids=["float32", "float64"])
def dtype(request):
    return request.param


@pytest.fixture(params=BATCH_SHAPES, ids=lambda s: "batch" + "x".join(map(str, s)))
def batch(request):
    return request.param

"""The raw bundle-adjustment kernels (torch.ops.torch_imgeom.ba_*) check every index they read.

Each bad call runs in one child process: a crash (an index read outside its array) fails this
test instead of killing the suite, and every call must raise a ValueError naming the index.
"""

import json
import subprocess
import sys
import textwrap

import pytest
import torch

import torch_imgeom

pytestmark = pytest.mark.skipif(not torch_imgeom.has_cpp_extension(), reason="the C++ extension is not built")

CHILD = textwrap.dedent(
    """
    import json, torch
    import torch_imgeom  # registers the ops
    ops = torch.ops.torch_imgeom
    O, Cf, Nf, nc = 6, 2, 3, 9
    g = torch.Generator().manual_seed(0)
    Jc, Jp, r = (torch.randn(O, 2, k, generator=g, dtype=torch.float64) for k in (nc, 3, 1))
    r = r[..., 0]
    f64 = {"dtype": torch.float64}
    V, Z, F = torch.eye(3, **f64).repeat(Nf, 1, 1), torch.zeros(Nf, 3, **f64), torch.eye(nc, **f64).repeat(Cf, 1, 1)
    cam = torch.tensor([0, 1, -1, 0, 1, 0])
    order = torch.tensor([0, 1, 2, 3, 4, 5])
    offsets = torch.tensor([0, 2, 4, 6])
    pair_offsets, pair_columns = torch.tensor([0, 1, 3]), torch.tensor([0, 0, 1])
    def call(op, cam, order, offsets):
        if op == "eliminate_pairs":
            return ops.ba_eliminate_pairs(Jc, Jp, r, cam, order, offsets, torch.ones(Cf, nc, dtype=torch.float64),
                                          torch.ones(Nf, 3, dtype=torch.float64), Cf, pair_offsets, pair_columns)
        if op == "eliminate":
            return ops.ba_eliminate(Jc, Jp, r, cam, order, offsets, torch.ones(Cf, nc, dtype=torch.float64),
                                    torch.ones(Nf, 3, dtype=torch.float64), Cf, True)
        if op == "back_substitute":
            return ops.ba_back_substitute(Jc, Jp, r, cam, order, offsets, V, Z, torch.zeros(Cf * nc, **f64))
        if op == "schur_matvec":
            return ops.ba_schur_matvec(Jc, Jp, cam, order, offsets, V, F, torch.ones(Cf * nc, **f64))
        return ops.ba_scale(Jc, Jp, r, cam, order, offsets, torch.ones(Cf, nc, dtype=torch.float64),
                            torch.ones(Nf, 3, dtype=torch.float64))
    bad = {
        "camera 1e9": (torch.tensor([0, 1, -1, 0, 10**9, 0]), order, offsets),
        "camera -5": (torch.tensor([0, 1, -5, 0, 1, 0]), order, offsets),
        "order 99": (cam, torch.tensor([0, 1, 2, 3, 99, 5]), offsets),
        "order -1": (cam, torch.tensor([0, -1, 2, 3, 4, 5]), offsets),
        "offsets past the end": (cam, order, torch.tensor([0, 2, 4, 7])),
        "offsets decreasing": (cam, order, torch.tensor([0, 4, 2, 6])),
        "offsets from 1": (cam, order, torch.tensor([1, 2, 4, 6])),
        "strided cameras": (torch.tensor([0, 0, 1, 1, -1, -1, 0, 0, 1, 1, 0, 0])[::2], order, offsets),
    }
    out = {}
    for op in ("eliminate", "eliminate_pairs", "back_substitute", "schur_matvec", "scale"):
        call(op, cam, order, offsets)  # the good call runs
        for name, args in bad.items():
            try:
                call(op, *args)
                out[f"{op}: {name}"] = "no error"
            except Exception as e:
                out[f"{op}: {name}"] = f"{type(e).__name__}: {e}".splitlines()[0]
    print(json.dumps(out))
    """
)


def test_every_index_of_every_ba_kernel_is_checked():
    run = subprocess.run([sys.executable, "-c", CHILD], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, f"the child crashed ({run.returncode}): {run.stderr[-2000:]}"
    results = json.loads(run.stdout.strip().splitlines()[-1])
    assert len(results) == 40
    for case, outcome in results.items():
        assert outcome.startswith("ValueError: torch_imgeom.ba kernels:"), (case, outcome)
        name = case.split(": ", 1)[1].split()[0]
        expected = {"camera": "obs_camera", "order": "point_order", "offsets": "point_offsets", "strided": "contiguous"}
        assert expected[name] in outcome, (case, outcome)


def _kernel_inputs():
    n_obs, Cf, Nf, nc = 6, 2, 3, 9
    g = torch.Generator().manual_seed(0)
    f64 = {"dtype": torch.float64}
    Jc, Jp = torch.randn(n_obs, 2, nc, generator=g, **f64), torch.randn(n_obs, 2, 3, generator=g, **f64)
    r = torch.randn(n_obs, 2, generator=g, **f64)
    cam, order, offsets = torch.tensor([0, 1, -1, 0, 1, 0]), torch.arange(6), torch.tensor([0, 2, 4, 6])
    V = torch.eye(3, **f64).repeat(Nf, 1, 1)
    return {
        "ba_eliminate": (Jc, Jp, r, cam, order, offsets, torch.ones(Cf, nc, **f64), torch.ones(Nf, 3, **f64), Cf, True),
        "ba_eliminate_pairs": (
            *(Jc, Jp, r, cam, order, offsets, torch.ones(Cf, nc, **f64), torch.ones(Nf, 3, **f64), Cf),
            torch.tensor([0, 1, 3]),
            torch.tensor([0, 0, 1]),
        ),
        "ba_back_substitute": (
            Jc,
            Jp,
            r,
            cam,
            order,
            offsets,
            V,
            torch.zeros(Nf, 3, **f64),
            torch.ones(Cf * nc, **f64),
        ),
        "ba_schur_matvec": (
            Jc,
            Jp,
            cam,
            order,
            offsets,
            V,
            torch.eye(nc, **f64).repeat(Cf, 1, 1),
            torch.ones(Cf * nc, **f64),
        ),
        "ba_scale": (Jc, Jp, r, cam, order, offsets, torch.ones(Cf, nc, **f64), torch.ones(Nf, 3, **f64)),
    }


@pytest.mark.parametrize(
    "name", ["ba_eliminate", "ba_eliminate_pairs", "ba_back_substitute", "ba_schur_matvec", "ba_scale"]
)
def test_ba_kernels_pass_opcheck(name):
    """Their fake kernels (torch_imgeom/ba/linear.py) give the real outputs' shapes: torch.compile
    and opcheck cover them like the geometry ops."""
    torch.library.opcheck(getattr(torch.ops.torch_imgeom, name).default, _kernel_inputs()[name])


@pytest.mark.parametrize(
    "name", ["ba_eliminate", "ba_eliminate_pairs", "ba_back_substitute", "ba_schur_matvec", "ba_scale"]
)
def test_ba_kernels_name_a_wrong_dtype(name):
    """Every floating input but J_camera in float32 against float64 Jacobians: a ValueError, not a raw
    dtype error from inside the kernel."""
    for i, arg in enumerate(_kernel_inputs()[name]):
        if isinstance(arg, torch.Tensor) and arg.dtype == torch.float64 and i > 0:
            args = list(_kernel_inputs()[name])
            args[i] = arg.float()
            with pytest.raises(ValueError, match=r"torch_imgeom\.ba kernels:"):
                getattr(torch.ops.torch_imgeom, name)(*args)


def test_the_pair_kernel_equals_the_dense_one_and_checks_its_pattern():
    """ba_eliminate_pairs' blocks are ba_eliminate's dense S at the listed pairs, the rest equal;
    a pattern that misses a pair of cameras sharing a point, or is not sorted, is a ValueError."""
    args = _kernel_inputs()["ba_eliminate_pairs"]
    nc = args[0].shape[-1]
    blocks, *rest = torch.ops.torch_imgeom.ba_eliminate_pairs(*args)
    S, *dense_rest = torch.ops.torch_imgeom.ba_eliminate(*_kernel_inputs()["ba_eliminate"])
    for slot, (ki, kj) in enumerate([(0, 0), (1, 0), (1, 1)]):
        assert torch.allclose(blocks[slot], S[ki * nc : (ki + 1) * nc, kj * nc : (kj + 1) * nc], rtol=1e-14, atol=1e-12)
    for a, b in zip(rest, dense_rest, strict=True):
        assert torch.allclose(a, b, rtol=1e-14, atol=1e-12)
    head = args[:9]
    with pytest.raises(ValueError, match="does not list the pair"):
        torch.ops.torch_imgeom.ba_eliminate_pairs(*head, torch.tensor([0, 1, 2]), torch.tensor([0, 1]))
    with pytest.raises(ValueError, match="must be increasing partners"):
        torch.ops.torch_imgeom.ba_eliminate_pairs(*head, torch.tensor([0, 1, 3]), torch.tensor([0, 1, 0]))
    with pytest.raises(ValueError, match="pair_offsets must run from 0"):
        torch.ops.torch_imgeom.ba_eliminate_pairs(*head, torch.tensor([0, 1, 4]), torch.tensor([0, 0, 1]))

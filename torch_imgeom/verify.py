"""Numerical verification of every op: ``python -m torch_imgeom.verify``.

For each op and each available backend, on random and edge-case inputs, one table row:

- ``jacrev``: analytic Jacobian vs ``torch.func.jacrev`` of an independent plain-autograd
  reference (``torch_imgeom._reference``), float64, normwise relative error;
- ``fd``: analytic Jacobian vs central finite differences of the op itself, float64;
- ``vjp``: custom backward vs ``J^T g``, float64;
- ``f32 ulps``: float32 value and Jacobian vs float64 on the same (float32-representable)
  inputs, in units of float32 eps times the result's magnitude times its condition number;
- ``2nd``: double backward vs double backward through the reference (exact, any input);
- ``gradcheck`` / ``gradgradcheck``: float64, ``fast_mode=False``;
- ``kornia``: max deviation of the value from kornia's equivalent, where kornia has one.

Exits non-zero if any row fails its bounds (printed in the header).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
import zlib
from collections.abc import Callable
from dataclasses import dataclass

import torch

import torch_imgeom
from torch_imgeom import jacobians as jac_api
from torch_imgeom._dispatch import has_cpp_extension, use_backend
from torch_imgeom._reference import REFERENCES

JACREV_BOUND = 1e-10
FD_BOUND = 1e-6
VJP_BOUND = 1e-12
SECOND_BOUND = 1e-10
F32_ULPS_BOUND = 64.0
KORNIA_BOUND = 1e-10

ANGLES = [0.0, 1e-12, 1e-8, 1e-4, 0.1, 1.0, math.pi - 1e-6, math.pi, 2 * math.pi, 1e3]
Inputs = tuple[torch.Tensor, ...]


@dataclass
class Case:
    """One input set for an op: ``label`` says what edge it probes."""

    label: str
    inputs: Inputs
    second_order: bool = True  # gradgradcheck is meaningful (the op is twice differentiable here)
    fd_step: float = 1e-6  # smaller where the function varies on a smaller scale (w near 0)


def _generator(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _randn(gen: torch.Generator, *shape: int) -> torch.Tensor:
    # Round through float32 so that float32 and float64 see the very same inputs.
    return torch.randn(*shape, generator=gen, dtype=torch.float64).float().double()


def _axis_angles(gen: torch.Generator) -> torch.Tensor:
    axes = torch.nn.functional.normalize(_randn(gen, len(ANGLES), 3), dim=-1)
    return (axes * torch.tensor(ANGLES, dtype=torch.float64).unsqueeze(-1)).float().double()


def cases(name: str) -> list[Case]:
    """Random and edge-case inputs for op ``name`` (float64)."""
    g = _generator(zlib.crc32(name.encode()))
    if name == "sinc":
        x = torch.tensor([0.0, 1e-12, -1e-8, 1e-4, 0.1, 0.999, 1.0, 1.001, math.pi, 2 * math.pi, 1e3])
        return [Case("edges", (x.double(),)), Case("random", (3 * _randn(g, 6),))]
    if name in ("rotate_angle_axis", "angle_axis_to_rotation_matrix", "project_points_normalized"):
        omega = _axis_angles(g)
        n = omega.shape[0]
        if name == "angle_axis_to_rotation_matrix":
            return [Case("angles 0..1e3", (omega,)), Case("random", (_randn(g, 5, 3),))]
        v = _randn(g, n, 3)
        if name == "rotate_angle_axis":
            return [Case("angles 0..1e3", (omega, v)), Case("random", (_randn(g, 5, 3), _randn(g, 5, 3)))]
        t = torch.tensor([0.0, 0.0, 4.0], dtype=torch.float64) + 0.1 * _randn(g, n, 3)
        return [
            Case("angles 0..1e3", (omega, t, v)),
            Case("random", (0.5 * _randn(g, 5, 3), t[:5], _randn(g, 5, 3))),
        ]
    if name == "parameterize_homogeneous":
        edge = torch.tensor(
            [
                [1.0, 0.0, 0.0, 0.0],  # b = 0: a = 1
                [1.0, 1e-12, 0.0, -1e-12],
                [1.0, 1e-8, 2e-8, 0.0],
                [-2.0, 1e-4, 0.0, 3e-4],  # a < 0: sign flip
                [1e-3, 1.0, 2.0, 0.5],  # a near 0 (a = 0 itself is where the sign flips)
                [-1e-3, 1.0, -1.0, 2.0],
                [1e3, 2e3, -1e3, 5e2],  # large scale
            ],
            dtype=torch.float64,
        )
        return [Case("a->1, a->0, scale", (edge,)), Case("random", (_randn(g, 5, 3),))]
    if name == "deparameterize_homogeneous":
        norms = torch.tensor([0.0, 1e-12, 1e-8, 1e-4, 0.5, 1.0, 2.0, math.pi, 4.0, 2 * math.pi, 10.0])
        dirs = torch.nn.functional.normalize(_randn(g, len(norms), 3), dim=-1)
        return [Case("norms 0..10", ((dirs * norms.double().unsqueeze(-1)).float().double(),))]
    if name == "normalize_homogeneous_parameter":
        # Away from the jumps at ||v|| = pi, 3 pi, ... where the wrap is discontinuous.
        norms = torch.tensor([0.5, 2.0, 3.0, 3.5, 5.0, 7.0, 10.0, 100.0])
        dirs = torch.nn.functional.normalize(_randn(g, len(norms), 2), dim=-1)
        return [Case("norms 0.5..100", ((dirs * norms.double().unsqueeze(-1)).float().double(),))]
    if name in ("project_points", "apply_homography"):
        k = 4 if name == "project_points" else 3
        M = _randn(g, 5, 3, k)
        x = _randn(g, 5, k)
        x[:, 2] = x[:, 2].abs() + 2.0
        M[:, 2] = torch.nn.functional.one_hot(torch.tensor(2), k).double()  # w = x_2 exactly
        tiny_w, small_w = x.clone(), x.clone()
        tiny_w[:, 2] = torch.tensor([1e-3, -1e-3, 2e-3, 3e-3, -5e-3], dtype=torch.float64)
        small_w[:, 2] = 10 * tiny_w[:, 2]
        return [
            Case("random", (_randn(g, 5, 3, k), _randn(g, 5, k))),
            # gradgradcheck's finite differences of the 1/w^3 terms are too coarse at w = 1e-3; the
            # "2nd" column still compares the double backward there, exactly, with autograd.
            Case("w ~ 1e-3", (M, tiny_w.float().double()), second_order=False, fd_step=1e-8),
            Case("w ~ 1e-2", (M, small_w.float().double())),
        ]
    if name == "affine_transform":
        return [
            Case("2x3", (_randn(g, 4, 2, 3), _randn(g, 4, 2), _randn(g, 4, 3))),
            Case("4x4", (_randn(g, 3, 4, 4), _randn(g, 3, 4), _randn(g, 3, 4))),
        ]
    if name == "vector_norm":
        v = _randn(g, 5, 3)
        return [Case("random", (v,)), Case("zero vector", (torch.zeros(2, 3, dtype=torch.float64),), False)]
    raise KeyError(name)


# --- measurements --------------------------------------------------------------------


def _analytic(name: str, inputs: Inputs) -> list[torch.Tensor]:
    """Analytic Jacobians as (batch, out, in) per input (sinc: (batch, 1, 1))."""
    _, *jacs = getattr(jac_api, name)(*inputs)
    if name == "sinc":
        return [jacs[0].reshape(-1, 1, 1)]
    return [j.reshape(-1, *j.shape[-2:]) for j in jacs]


def _per_sample(fn: Callable[..., torch.Tensor], name: str, inputs: Inputs, argnum: int) -> torch.Tensor:
    """Jacobian of fn at each batch sample wrt input ``argnum`` as (batch, out, in) via jacrev."""
    batch = torch.broadcast_shapes(*(x.shape[: x.dim() - _tail(name, i)] for i, x in enumerate(inputs)))
    expanded = [x.expand(*batch, *x.shape[x.dim() - _tail(name, i) :]) for i, x in enumerate(inputs)]
    flat = [x.reshape(-1, *x.shape[len(batch) :]) for x in expanded]
    jac = torch.func.vmap(torch.func.jacrev(fn, argnums=argnum))(*flat)
    out_numel = fn(*[f[0] for f in flat]).numel()
    return jac.reshape(flat[0].shape[0], out_numel, -1)


def _tail(name: str, i: int) -> int:
    from torch_imgeom._registry import OPS

    return len(OPS[name].args[i][1])


def _finite_differences(name: str, inputs: Inputs, argnum: int, step: float) -> torch.Tensor:
    fn = getattr(torch_imgeom, name)

    def sample_fn(*xs: torch.Tensor) -> torch.Tensor:
        return fn(*xs)

    batch = torch.broadcast_shapes(*(x.shape[: x.dim() - _tail(name, i)] for i, x in enumerate(inputs)))
    expanded = [x.expand(*batch, *x.shape[x.dim() - _tail(name, i) :]).clone() for i, x in enumerate(inputs)]
    target = expanded[argnum]
    n_in = target[(0,) * len(batch)].numel() if batch else target.numel()
    cols = []
    for k in range(n_in):
        delta = torch.zeros_like(target).reshape(*batch, -1)
        delta[..., k] = step
        delta = delta.reshape(target.shape)
        plus = [*expanded]
        minus = [*expanded]
        plus[argnum] = target + delta
        minus[argnum] = target - delta
        diff = (sample_fn(*plus) - sample_fn(*minus)) / (2 * step)
        cols.append(diff.reshape(int(math.prod(batch)), -1))
    return torch.stack(cols, dim=-1)


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    finite = torch.isfinite(b)
    scale = b[finite].abs().max().item() if finite.any() else 1.0
    return ((a - b)[finite].abs().max().item() if finite.any() else 0.0) / max(scale, 1.0)


def _rowwise_rel(a: torch.Tensor, b: torch.Tensor) -> float:
    """max over samples of ||a - b|| / max(||b||, 1): each sample on its own scale."""
    a = a.reshape(a.shape[0], -1) if a.dim() > 1 else a.reshape(-1, 1)
    b = b.reshape(b.shape[0], -1) if b.dim() > 1 else b.reshape(-1, 1)
    err = (a - b).abs().amax(dim=-1)
    scale = b.abs().amax(dim=-1).clamp_min(1.0)
    return (err / scale).max().item() if err.numel() else 0.0


def _f32_ulps(name: str, inputs: Inputs) -> float:
    """float32 vs float64 on identical inputs, in units of eps32 * magnitude * condition.

    The condition number of each sample is kappa = max(1, sum_i |J_i| |x_i| / |y|) (max
    norms): the error any float32 evaluation must make, e.g. computing theta = ||omega||
    for an angle of 1e3. Value and Jacobians are measured on that same scale.
    """
    fn = getattr(jac_api, name)
    out64 = fn(*inputs)
    out32 = fn(*(x.float() for x in inputs))
    eps = torch.finfo(torch.float32).eps
    tiny = torch.finfo(torch.float32).tiny
    samples = out64[0].numel() // max(1, _value_numel(name, out64[0]))

    def per_sample(t: torch.Tensor) -> torch.Tensor:
        return t.reshape(samples, -1)

    batch = out64[0].shape[: out64[0].dim() - _value_dims(name)]
    value_norm = per_sample(out64[0]).abs().amax(dim=-1).clamp_min(tiny)
    kappa = torch.ones_like(value_norm)
    for i, (x, j) in enumerate(zip(inputs, out64[1:], strict=True)):
        tail = x.shape[x.dim() - _tail(name, i) :]
        x_norm = per_sample(x.expand(*batch, *tail)).abs().amax(dim=-1)
        kappa = kappa + per_sample(j).abs().amax(dim=-1) * x_norm / value_norm
    worst = 0.0
    for y32, y64 in zip(out32, out64, strict=True):
        b = per_sample(y64)
        a = y32.double().reshape(b.shape)
        scale = b.abs().amax(dim=-1).clamp_min(tiny) * kappa
        worst = max(worst, ((a - b).abs().amax(dim=-1) / (eps * scale)).max().item())
    return worst


def _value_dims(name: str) -> int:
    from torch_imgeom._registry import OPS

    return OPS[name].value_dims


def _value_numel(name: str, value: torch.Tensor) -> int:
    return math.prod(value.shape[value.dim() - _value_dims(name) :])


def _kornia(name: str, inputs: Inputs) -> torch.Tensor | None:
    try:
        import kornia.geometry as kg
    except ImportError:  # pragma: no cover - kornia is a test extra
        return None
    if name == "angle_axis_to_rotation_matrix":
        return kg.conversions.axis_angle_to_rotation_matrix(inputs[0])
    if name == "rotate_angle_axis":
        omega, v = inputs
        return (kg.conversions.axis_angle_to_rotation_matrix(omega) @ v.unsqueeze(-1)).squeeze(-1)
    if name in ("project_points", "apply_homography"):
        M, x = inputs
        return kg.conversions.convert_points_from_homogeneous((M @ x.unsqueeze(-1)).squeeze(-1), eps=0.0)
    if name == "project_points_normalized":
        omega, t, X = inputs
        pose = torch.eye(4, dtype=X.dtype).repeat(X.shape[0], 1, 1)
        pose[:, :3, :3] = kg.conversions.axis_angle_to_rotation_matrix(omega)
        pose[:, :3, 3] = t
        cam = kg.linalg.transform_points(pose, X.unsqueeze(1)).squeeze(1)
        return kg.conversions.convert_points_from_homogeneous(cam, eps=0.0)
    return None


@dataclass
class Row:
    backend: str
    op: str
    case: str
    jacrev: float
    fd: float
    vjp: float
    second: float
    f32_ulps: float
    gradcheck: bool
    gradgradcheck: bool | None
    kornia: float | None

    @property
    def ok(self) -> bool:
        return (
            self.jacrev <= JACREV_BOUND
            and self.fd <= FD_BOUND
            and self.vjp <= VJP_BOUND
            and self.second <= SECOND_BOUND
            and self.f32_ulps <= F32_ULPS_BOUND
            and self.gradcheck
            and self.gradgradcheck is not False
            and (self.kornia is None or self.kornia <= KORNIA_BOUND)
        )


def _gradcheck(name: str, inputs: Inputs, second: bool, step: float) -> tuple[bool, bool | None]:
    fn = getattr(torch_imgeom, name)
    leaves = tuple(x.detach().clone().requires_grad_() for x in inputs)
    first = torch.autograd.gradcheck(fn, leaves, eps=step, fast_mode=False, raise_exception=False)
    if not second:
        return first, None
    torch.manual_seed(0)  # gradgradcheck draws its grad_outputs from the global generator
    return first, torch.autograd.gradgradcheck(fn, leaves, eps=step, fast_mode=False, raise_exception=False)


def measure(backend: str, name: str, case: Case) -> Row:
    """All the checks of one table row."""
    inputs = case.inputs
    with use_backend(backend):
        analytic = _analytic(name, inputs)
        reference = REFERENCES[name]
        jacrev_err = fd_err = 0.0
        for i, j in enumerate(analytic):
            if name == "sinc":
                ref = torch.func.vmap(torch.func.grad(reference))(inputs[0].reshape(-1)).reshape(-1, 1, 1)
                fd = _finite_differences(name, (inputs[0].reshape(-1, 1),), 0, case.fd_step)
            else:
                ref = _per_sample(reference, name, inputs, i)
                fd = _finite_differences(name, inputs, i, case.fd_step)
            jacrev_err = max(jacrev_err, _rowwise_rel(j, ref))
            fd_err = max(fd_err, _rowwise_rel(j, fd.reshape(j.shape)))
        vjp_err = _vjp_error(name, inputs)
        second_err = _second_order_error(name, inputs) if name != "vector_norm" or case.second_order else 0.0
        ulps = _f32_ulps(name, inputs)
        gc, ggc = _gradcheck(name, inputs, case.second_order, case.fd_step)
        kornia_value = _kornia(name, inputs)
        kornia_err = None
        if kornia_value is not None:
            kornia_err = _rel(getattr(torch_imgeom, name)(*inputs), kornia_value)
    return Row(backend, name, case.label, jacrev_err, fd_err, vjp_err, second_err, ulps, gc, ggc, kornia_err)


def _second_order_error(name: str, inputs: Inputs) -> float:
    """Double backward (d/dx of u . grad_x(g . f)) vs the same through the autograd reference."""
    gen = _generator(11)
    results = []
    for fn in (getattr(torch_imgeom, name), REFERENCES[name]):
        leaves = [x.detach().clone().requires_grad_() for x in inputs]
        out = fn(*leaves)
        g = torch.randn(out.shape, generator=_generator(5), dtype=out.dtype)
        grads = torch.autograd.grad(out, leaves, g, create_graph=True)
        gen.manual_seed(13)
        probe = sum((gr * torch.randn(gr.shape, generator=gen, dtype=gr.dtype)).sum() for gr in grads)
        results.append(torch.autograd.grad(probe, leaves, allow_unused=True))
    worst = 0.0
    for ours, ref in zip(*results, strict=True):
        if ours is None or ref is None:
            continue
        worst = max(worst, _rel(ours, ref))
    return worst


def _vjp_error(name: str, inputs: Inputs) -> float:
    leaves = [x.detach().clone().requires_grad_() for x in inputs]
    out = getattr(torch_imgeom, name)(*leaves)
    g = torch.randn(out.shape, generator=_generator(7), dtype=out.dtype)
    grads = torch.autograd.grad(out, leaves, g)
    _, *jacs = getattr(jac_api, name)(*inputs)
    worst = 0.0
    for i, (x, grad, j) in enumerate(zip(inputs, grads, jacs, strict=True)):
        if name == "sinc":
            expected = g * j
        else:
            gv = g.reshape(*j.shape[:-2], -1) if name != "vector_norm" else g.unsqueeze(-1)
            expected = (gv.unsqueeze(-2) @ j).squeeze(-2)
            expected = expected.reshape(*j.shape[:-2], *x.shape[x.dim() - _tail(name, i) :])
            expected = expected.sum_to_size(x.shape)
        worst = max(worst, _rel(grad, expected))
    return worst


def _fmt(x: float | bool | None) -> str:
    if x is None:
        return "-"
    if isinstance(x, bool):
        return "pass" if x else "FAIL"
    return f"{x:.1e}"


def main(argv: list[str] | None = None) -> int:
    """Print the verification table; return 0 when every row passes."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--backend", choices=["all", "torch", "cpp"], default="all")
    args = parser.parse_args(argv)
    backends = ["torch", "cpp"] if args.backend == "all" else [args.backend]
    if not has_cpp_extension():
        if args.backend == "cpp":
            print("the C++ extension is not available", file=sys.stderr)
            return 2
        backends = [b for b in backends if b != "cpp"]
    print(
        f"torch_imgeom verification (torch {torch.__version__}); bounds: jacrev <= {JACREV_BOUND:g}, "
        f"fd <= {FD_BOUND:g}, vjp <= {VJP_BOUND:g}, f32 <= {F32_ULPS_BOUND:g} ulps x cond, "
        f"2nd <= {SECOND_BOUND:g}, kornia <= {KORNIA_BOUND:g}"
    )
    header = (
        f"{'backend':7} {'op':32} {'inputs':20} {'jacrev':>8} {'fd':>8} {'vjp':>8} {'f32 ulps':>8} "
        f"{'2nd':>8} {'gradchk':>7} {'gradgrad':>8} {'kornia':>8}  ok"
    )
    print(header)
    print("-" * len(header))
    start = time.perf_counter()
    failures = 0
    from torch_imgeom._registry import OPS

    for backend in backends:
        for name in OPS:
            for case in cases(name):
                row = measure(backend, name, case)
                failures += not row.ok
                print(
                    f"{row.backend:7} {row.op:32} {row.case:20} {_fmt(row.jacrev):>8} {_fmt(row.fd):>8} "
                    f"{_fmt(row.vjp):>8} {row.f32_ulps:8.1f} {_fmt(row.second):>8} {_fmt(row.gradcheck):>7} "
                    f"{_fmt(row.gradgradcheck):>8} {_fmt(row.kornia):>8}  {'yes' if row.ok else 'NO'}",
                    flush=True,
                )
    print(f"{'all rows pass' if not failures else f'{failures} rows FAIL'} ({time.perf_counter() - start:.1f} s)")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())

"""Numerical verification of every op: ``python -m torch_imgeom.verify``.

For each op of the registry and each available backend, on the op's edge-case inputs
(``Op.edges``: angles 0, 1e-12, 1e-8, pi, 2 pi, 1e3; a -> 1; w ~ 1e-3; norms beyond pi ...),
one table row:

- ``jacrev``: analytic Jacobian vs ``torch.func.jacrev`` of the op's independent reference
  (``Op.reference``), float64, normwise relative error per sample;
- ``fd``: analytic Jacobian vs central finite differences of the op itself, float64;
- ``vjp``: custom backward vs ``J^T g``, float64;
- ``f32 ulps``: float32 value and Jacobian vs float64 on the same (float32-representable)
  inputs, in units of float32 eps times the result's magnitude times its condition number;
- ``2nd``: double backward vs double backward through the reference (exact, any input);
- ``gradchk`` / ``gradgrad``: ``gradcheck`` / ``gradgradcheck``, float64, ``fast_mode=False``;
- ``kornia``: max deviation of the value from kornia's equivalent, where kornia is installed
  and has one ("-" otherwise);
- one column per composition family of ``torch_imgeom._compositions`` (``first``: grad, vjp,
  jvp, jacrev, jacfwd, dual numbers; ``second``: hessian, the four second orders, autograd
  twice; ``vmap``: vmap of grad/jacrev/jacfwd; ``jacs'``: jvp/jacfwd/jacrev/grad of the
  explicit Jacobians): the worst normwise relative error of the family against the same
  composition of the reference, float64. (The third orders run in ``tests/test_transforms.py``
  only: through a matrix exponential, the reference's third derivatives take ~30 s a row.) Entries where the reference
  itself is not finite (eq. 3's acos at a = 1) are not compared; "-" where the op is not
  differentiable at the inputs (the norm at 0).

Exits non-zero if any row fails its bounds (printed in the header). Needs torch only.
"""

from __future__ import annotations

import argparse
import importlib.util
import math
import sys
import time
from dataclasses import dataclass, field
from typing import Any

import torch

from torch_imgeom import _compositions
from torch_imgeom._backend import has_cpp_extension, use_backend
from torch_imgeom._op import Edge, Op, registry, sample_inputs

JACREV_BOUND = 1e-10
FD_BOUND = 1e-6
VJP_BOUND = 1e-12
SECOND_BOUND = 1e-10
F32_ULPS_BOUND = 64.0
KORNIA_BOUND = 1e-10
COMPOSITION_BOUND = 1e-10

Inputs = tuple[torch.Tensor, ...]


# --- measurements --------------------------------------------------------------------


def _expanded(op: Op, inputs: Inputs) -> tuple[torch.Size, list[torch.Tensor]]:
    """The broadcast batch and every input expanded (and copied) to it."""
    batch, _ = op.validate(inputs)
    tails = [x.shape[x.dim() - n :] if n else torch.Size() for x, n in zip(inputs, op.tail_dims, strict=True)]
    return batch, [x.expand(*batch, *t).clone() for x, t in zip(inputs, tails, strict=True)]


def _analytic(op: Op, inputs: Inputs) -> list[torch.Tensor]:
    """Analytic Jacobians as (batch, out, in) per input (elementwise: (batch, 1, 1))."""
    _, *jacs = op.explicit_jacobians(*inputs)
    if op.elementwise:
        return [j.reshape(-1, 1, 1) for j in jacs]
    return [j.reshape(-1, *j.shape[-2:]) for j in jacs]


def _per_sample_jacobians(op: Op, inputs: Inputs) -> list[torch.Tensor]:
    """Jacobians of the reference at each batch sample wrt every input, (batch, out, in) each, by
    one jacrev over all of them (one pullback per output entry, not one per input)."""
    batch, expanded = _expanded(op, inputs)
    flat = [x.reshape(-1, *x.shape[len(batch) :]) for x in expanded]
    jacs = torch.func.vmap(torch.func.jacrev(op.reference, argnums=tuple(range(len(flat)))))(*flat)
    return [j.reshape(flat[0].shape[0], -1, x[0].numel()) for j, x in zip(jacs, flat, strict=True)]


def _finite_differences(op: Op, inputs: Inputs, argnum: int, step: float) -> torch.Tensor:
    batch, expanded = _expanded(op, inputs)
    target = expanded[argnum]
    n_in = target[(0,) * len(batch)].numel() if batch else target.numel()
    cols = []
    for k in range(n_in):
        delta = torch.zeros_like(target).reshape(*batch, -1)
        delta[..., k] = step
        delta = delta.reshape(target.shape)
        plus, minus = [*expanded], [*expanded]
        plus[argnum] = target + delta
        minus[argnum] = target - delta
        diff = (op(*plus) - op(*minus)) / (2 * step)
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
    finite = torch.isfinite(b)
    err = torch.where(finite, (a - b).abs(), torch.zeros_like(a)).amax(dim=-1)
    scale = torch.where(finite, b.abs(), torch.zeros_like(b)).amax(dim=-1).clamp_min(1.0)
    return (err / scale).max().item() if err.numel() else 0.0


def _f32_ulps(op: Op, inputs: Inputs) -> float:
    """float32 vs float64 on identical inputs, in units of eps32 * magnitude * condition.

    The condition number of each sample is kappa = max(1, sum_i |J_i| |x_i| / |y|) (max
    norms): the error any float32 evaluation must make, e.g. computing theta = ||omega||
    for an angle of 1e3. Value and Jacobians are measured on that same scale.
    """
    out64 = op.explicit_jacobians(*inputs)
    out32 = op.explicit_jacobians(*(x.float() for x in inputs))
    eps = torch.finfo(torch.float32).eps
    tiny = torch.finfo(torch.float32).tiny
    batch, expanded = _expanded(op, inputs)
    samples = max(1, int(math.prod(batch)))

    def per_sample(t: torch.Tensor) -> torch.Tensor:
        return t.reshape(samples, -1)

    value_norm = per_sample(out64[0]).abs().amax(dim=-1).clamp_min(tiny)
    kappa = torch.ones_like(value_norm)
    for x, j in zip(expanded, out64[1:], strict=True):
        kappa = kappa + per_sample(j).abs().amax(dim=-1) * per_sample(x).abs().amax(dim=-1) / value_norm
    worst = 0.0
    for y32, y64 in zip(out32, out64, strict=True):
        b = per_sample(y64)
        a = y32.double().reshape(b.shape)
        scale = b.abs().amax(dim=-1).clamp_min(tiny) * kappa
        worst = max(worst, ((a - b).abs().amax(dim=-1) / (eps * scale)).max().item())
    return worst


def _kornia_available() -> bool:
    return importlib.util.find_spec("kornia") is not None


def _kornia(op: Op, inputs: Inputs) -> float | None:
    if op.kornia is None:
        return None
    try:
        expected = op.kornia(*inputs)
    except ImportError:  # kornia is a test extra, not a dependency
        return None
    if expected is None:
        return None
    return _rel(op(*inputs), expected)


def _gradcheck(op: Op, edge: Edge) -> tuple[bool, bool | None]:
    leaves = tuple(x.detach().clone().requires_grad_() for x in edge.inputs)
    first = torch.autograd.gradcheck(op, leaves, eps=edge.fd_step, fast_mode=False, raise_exception=False)
    if not edge.second_order:
        return first, None
    torch.manual_seed(0)  # gradgradcheck draws its grad_outputs from the global generator
    return first, torch.autograd.gradgradcheck(op, leaves, eps=edge.fd_step, fast_mode=False, raise_exception=False)


def _generator(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _second_order_error(op: Op, inputs: Inputs) -> float:
    """Double backward (d/dx of u . grad_x(g . f)) vs the same through the autograd reference."""
    gen = _generator(11)
    results = []
    for fn in (op, op.reference):
        leaves = [x.detach().clone().requires_grad_() for x in inputs]
        out = fn(*leaves)
        g = torch.randn(out.shape, generator=_generator(5), dtype=out.dtype)
        grads = torch.autograd.grad(out, leaves, g, create_graph=True)
        gen.manual_seed(13)
        probe = torch.stack([(gr * torch.randn(gr.shape, generator=gen, dtype=gr.dtype)).sum() for gr in grads]).sum()
        results.append(torch.autograd.grad(probe, leaves, allow_unused=True))
    worst = 0.0
    for ours, ref in zip(*results, strict=True):
        if ours is not None and ref is not None:
            worst = max(worst, _rel(ours, ref))
    return worst


def _vjp_error(op: Op, inputs: Inputs) -> float:
    leaves = [x.detach().clone().requires_grad_() for x in inputs]
    out = op(*leaves)
    g = torch.randn(out.shape, generator=_generator(7), dtype=out.dtype)
    grads = torch.autograd.grad(out, leaves, g)
    _, *jacs = op.explicit_jacobians(*inputs)
    worst = 0.0
    for x, grad, j, n in zip(inputs, grads, jacs, op.tail_dims, strict=True):
        if op.elementwise:
            expected = (g * j).sum_to_size(x.shape)
        else:
            gv = g.reshape(*j.shape[:-2], -1)
            expected = (gv.unsqueeze(-2) @ j).squeeze(-2)
            expected = expected.reshape(*j.shape[:-2], *x.shape[x.dim() - n :]).sum_to_size(x.shape)
        worst = max(worst, _rel(grad, expected))
    return worst


def _composition_errors(op: Op, edge: Edge, references: dict[str, tuple[torch.Tensor, ...]]) -> dict[str, float]:
    """Worst relative error of each composition family on the edge inputs, float64.

    ``references``: the reference's results by the composition that computes them, filled here
    (the reference does not depend on the backend: ``main`` passes one dict to both)."""
    _, expanded = _expanded(op, edge.inputs)
    probes = _compositions.probes_for(op, tuple(expanded), seed=17)
    worst: dict[str, float] = {}
    for composition in _compositions.COMPOSITIONS:
        if composition.family not in FAMILY_HEADERS:
            continue
        ours = _compositions.apply_to_op(op, composition, tuple(expanded), probes)
        key = _compositions.reference_composition(composition).name
        if key not in references:
            references[key] = _compositions.apply_to_reference(op, composition, tuple(expanded), probes)
        ref = references[key]
        # Where the reference itself is singular (acos at a = 1) there is nothing to compare.
        kept = [(a, b) for a, b in zip(ours, ref, strict=True)]
        error = 0.0
        scale = 0.0
        for a, b in kept:
            finite = torch.isfinite(b)
            if finite.any():
                error = max(error, float((a.detach().double() - b.detach())[finite].abs().max()))
                scale = max(scale, float(b.detach()[finite].abs().max()))
            if bool((~torch.isfinite(a) & finite).any()):
                error = float("inf")
        value = error / scale if scale > 0 else error
        worst[composition.family] = max(worst.get(composition.family, 0.0), value)
    return worst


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
    families: dict[str, float] = field(default_factory=dict)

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
            and all(e <= COMPOSITION_BOUND for e in self.families.values())
        )


def measure(backend: str, op: Op, edge: Edge, references: dict[str, Any] | None = None) -> Row:
    """All the checks of one table row.

    ``references``: a dict for what the op's reference gives on ``edge`` (its ``jacrev`` Jacobians
    and its compositions), filled on first use. Those do not depend on the backend, and they were
    half of a row's time: ``main`` computes them once for both backends."""
    inputs = edge.inputs
    references = {} if references is None else references
    with use_backend(backend):
        jacrev_err = fd_err = 0.0
        if "jacrev" not in references:
            references["jacrev"] = _per_sample_jacobians(op, inputs)
        for i, (j, ref) in enumerate(zip(_analytic(op, inputs), references["jacrev"], strict=True)):
            fd = _finite_differences(op, inputs, i, edge.fd_step)
            jacrev_err = max(jacrev_err, _rowwise_rel(j, ref.reshape(j.shape)))
            fd_err = max(fd_err, _rowwise_rel(j, fd.reshape(j.shape)))
        second_err = _second_order_error(op, inputs) if edge.second_order else 0.0
        gc, ggc = _gradcheck(op, edge)
        families = (
            _composition_errors(op, edge, references.setdefault("compositions", {})) if edge.differentiable else {}
        )
        return Row(
            backend,
            op.name,
            edge.label,
            jacrev_err,
            fd_err,
            _vjp_error(op, inputs),
            second_err,
            _f32_ulps(op, inputs),
            gc,
            ggc,
            _kornia(op, inputs),
            families,
        )


def rows_of(op: Op) -> tuple[Edge, ...]:
    """The op's edge cases; an op that declares none gets one row of its sample inputs."""
    if op.edges:
        return op.edges
    inputs = sample_inputs(op, (2,), torch.float64, seed=3)
    return (Edge("sample", tuple(x.float().double() for x in inputs)),)


def _fmt(x: float | bool | None) -> str:
    if x is None:
        return "-"
    if isinstance(x, bool):
        return "pass" if x else "FAIL"
    return f"{x:.1e}"


FAMILY_HEADERS = {"first": "first", "second": "second", "vmap": "vmap", "jacobians": "jacs'"}


def main(argv: list[str] | None = None) -> int:
    """Print the verification table; return 0 when every row passes."""
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--backend", choices=["all", "torch", "cpp"], default="all")
    parser.add_argument("--op", action="append", help="only these ops (repeatable)")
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
        f"2nd <= {SECOND_BOUND:g}, kornia <= {KORNIA_BOUND:g}, compositions <= {COMPOSITION_BOUND:g}"
    )
    families = "".join(f" {h:>7}" for h in FAMILY_HEADERS.values())
    header = (
        f"{'backend':7} {'op':32} {'inputs':18} {'jacrev':>8} {'fd':>8} {'vjp':>8} {'f32 ulps':>8} "
        f"{'2nd':>8} {'gradchk':>7} {'gradgrad':>8} {'kornia':>8}{families}  ok"
    )
    if not _kornia_available():
        print("kornia is not installed: the kornia column is skipped ('-'); pip install kornia to compare")
    print(header)
    print("-" * len(header))
    start = time.perf_counter()
    failures = 0
    ops = [op for op in registry() if not args.op or op.name in args.op]
    references: dict[tuple[str, int], dict[str, Any]] = {}  # per (op, edge): shared by the backends
    for backend in backends:
        for op in ops:
            if backend == "cpp" and not op.cpp:
                continue
            for k, edge in enumerate(rows_of(op)):
                row = measure(backend, op, edge, references.setdefault((op.name, k), {}))
                failures += not row.ok
                fam = "".join(f" {_fmt(row.families.get(f)):>7}" for f in FAMILY_HEADERS)
                print(
                    f"{row.backend:7} {row.op:32} {row.case:18} {_fmt(row.jacrev):>8} {_fmt(row.fd):>8} "
                    f"{_fmt(row.vjp):>8} {row.f32_ulps:8.1f} {_fmt(row.second):>8} {_fmt(row.gradcheck):>7} "
                    f"{_fmt(row.gradgradcheck):>8} {_fmt(row.kornia):>8}{fam}  {'yes' if row.ok else 'NO'}",
                    flush=True,
                )
    print(f"{'all rows pass' if not failures else f'{failures} rows FAIL'} ({time.perf_counter() - start:.1f} s)")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())

"""Every ``torch.func`` / autograd composition the library promises, as data.

Each ``Composition`` applies one transform stack to an op ``f`` (with its explicit-Jacobian
function ``jac_f``) or, the same way, to the op's plain-autograd reference, so that the two
results can be compared: ``verify`` prints a column per family, and
``tests/test_transforms.py`` runs every op x backend x dtype x composition.

``run`` applies a composition to a *batch* of samples (a leading dim on every input): a
per-sample composition is vmapped over the batch, the ``vmap(...)`` ones take the batch as
their vmapped dim, and the autograd ones (``dual``, ``autograd.grad twice``) run on the
batch as it is. ``Probes`` are fixed random tensors of one sample: weights ``W`` scalarize
(``grad``), tangents ``T`` feed forward mode, cotangents ``U`` a second backward.

On the reference a composition may be computed as another that gives the same tensors
(``reference_as``: the orders of ``jacrev`` and ``jacfwd`` in one derivative), the cheapest one;
the op itself always runs the composition as named.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, cast

import torch
from torch.autograd import forward_ad
from torch.func import grad, hessian, jacfwd, jacrev, jvp, vjp, vmap

Tensors = tuple[torch.Tensor, ...]
Fn = Callable[..., Any]
Compose = Callable[[Fn, Fn, Tensors, "Probes"], Any]


@dataclass(frozen=True)
class Probes:
    """Random tensors of one sample: ``W`` like the value, ``T`` and ``U`` like each input."""

    W: torch.Tensor
    T: Tensors
    U: Tensors


def _all(n: int) -> tuple[int, ...]:
    return tuple(range(n))


def _scalar(f: Fn, W: torch.Tensor) -> Fn:
    return lambda *xs: (f(*xs) * W).sum()


def _grad(f: Fn, _jac_f: Fn, xs: Tensors, p: Probes) -> Any:
    return grad(_scalar(f, p.W), argnums=_all(len(xs)))(*xs)


def _vjp(f: Fn, _jac_f: Fn, xs: Tensors, p: Probes) -> Any:
    out, pullback = vjp(f, *xs)[:2]
    return (out, *pullback(p.W))


def _jvp(f: Fn, _jac_f: Fn, xs: Tensors, p: Probes) -> Any:
    return jvp(f, xs, p.T)


def _jacrev(f: Fn, _jac_f: Fn, xs: Tensors, _p: Probes) -> Any:
    return jacrev(f, argnums=_all(len(xs)))(*xs)


def _jacfwd(f: Fn, _jac_f: Fn, xs: Tensors, _p: Probes) -> Any:
    return jacfwd(f, argnums=_all(len(xs)))(*xs)


def _hessian(f: Fn, _jac_f: Fn, xs: Tensors, p: Probes) -> Any:
    return hessian(_scalar(f, p.W), argnums=_all(len(xs)))(*xs)


def _nested(*transforms: Callable[..., Fn]) -> Compose:
    """transforms[0](transforms[1](...(f))) over every argument."""

    def compose(f: Fn, _jac_f: Fn, xs: Tensors, _p: Probes) -> Any:
        g = f
        for transform in reversed(transforms):
            g = transform(g, argnums=_all(len(xs)))
        return g(*xs)

    return compose


def _vmap_of(inner: Compose) -> Compose:
    def compose(f: Fn, jac_f: Fn, xs: Tensors, p: Probes) -> Any:
        return vmap(lambda *ys: inner(f, jac_f, ys, p))(*xs)

    return compose


def _autograd_twice(f: Fn, _jac_f: Fn, xs: Tensors, p: Probes) -> Any:
    leaves = [x.detach().clone().requires_grad_(True) for x in xs]
    out = f(*leaves)
    first = torch.autograd.grad((out * p.W).sum(), leaves, create_graph=True)
    probe = torch.stack([(g * u).sum() for g, u in zip(first, p.U, strict=True)]).sum()
    second = torch.autograd.grad(probe, leaves, allow_unused=True)
    return (*first, *(torch.zeros_like(x) if s is None else s for s, x in zip(second, leaves, strict=True)))


def _dual(f: Fn, _jac_f: Fn, xs: Tensors, p: Probes) -> Any:
    with forward_ad.dual_level():
        duals = [forward_ad.make_dual(x, t) for x, t in zip(xs, p.T, strict=True)]
        out = forward_ad.unpack_dual(f(*duals))
        return out.primal.clone(), out.tangent.clone()


def _jvp_of_jacobians(_f: Fn, jac_f: Fn, xs: Tensors, p: Probes) -> Any:
    return jvp(jac_f, xs, p.T)


def _jacfwd_of_jacobians(_f: Fn, jac_f: Fn, xs: Tensors, _p: Probes) -> Any:
    return jacfwd(jac_f, argnums=_all(len(xs)))(*xs)


def _jacrev_of_jacobians(_f: Fn, jac_f: Fn, xs: Tensors, _p: Probes) -> Any:
    return jacrev(jac_f, argnums=_all(len(xs)))(*xs)


def _grad_of_jacobians(_f: Fn, jac_f: Fn, xs: Tensors, _p: Probes) -> Any:
    def scalar(*ys: torch.Tensor) -> torch.Tensor:
        return cast(torch.Tensor, sum((j * j).sum() for j in jac_f(*ys)))

    return grad(scalar, argnums=_all(len(xs)))(*xs)


@dataclass(frozen=True)
class Composition:
    """A transform stack. ``mode``: how it meets a batch of samples (see the module docstring)."""

    name: str
    family: str  # the verify table's column
    apply: Compose
    mode: str = "per_sample"  # or "batch" (vmaps the batch itself) or "native" (autograd on the batch)
    # On the reference, computed as the composition of this name: the same tensors in the same
    # layout (a derivative does not depend on the mode that computes it), at a fraction of the cost.
    # Reverse mode over forward over forward through the reference's matrix_exp took 13-31 s for
    # BAL's projection (3 samples), forward mode three deep 0.6-1.0 s.
    reference_as: str | None = None


COMPOSITIONS: tuple[Composition, ...] = (
    Composition("grad", "first", _grad),
    Composition("vjp", "first", _vjp),
    Composition("jvp", "first", _jvp),
    Composition("jacrev", "first", _jacrev),
    Composition("jacfwd", "first", _jacfwd),
    Composition("dual", "first", _dual, mode="native"),
    Composition("hessian", "second", _hessian),
    Composition("jacfwd(jacfwd)", "second", _nested(jacfwd, jacfwd)),
    Composition("jacfwd(jacrev)", "second", _nested(jacfwd, jacrev), reference_as="jacfwd(jacfwd)"),
    Composition("jacrev(jacfwd)", "second", _nested(jacrev, jacfwd), reference_as="jacfwd(jacfwd)"),
    Composition("jacrev(jacrev)", "second", _nested(jacrev, jacrev), reference_as="jacfwd(jacfwd)"),
    Composition("autograd.grad twice", "second", _autograd_twice, mode="native"),
    Composition("vmap(grad)", "vmap", _vmap_of(_grad), mode="batch"),
    Composition("vmap(jacrev)", "vmap", _vmap_of(_jacrev), mode="batch"),
    Composition("vmap(jacfwd)", "vmap", _vmap_of(_jacfwd), mode="batch"),
    Composition("jvp(jacobians)", "jacobians", _jvp_of_jacobians),
    Composition("jacfwd(jacobians)", "jacobians", _jacfwd_of_jacobians),
    Composition("jacrev(jacobians)", "jacobians", _jacrev_of_jacobians, reference_as="jacfwd(jacobians)"),
    Composition("grad(jacobians)", "jacobians", _grad_of_jacobians),
    Composition("jacfwd(jacfwd(jacfwd))", "third", _nested(jacfwd, jacfwd, jacfwd)),
    Composition(
        "jacrev(jacfwd(jacfwd))", "third", _nested(jacrev, jacfwd, jacfwd), reference_as="jacfwd(jacfwd(jacfwd))"
    ),
    Composition(
        "jacfwd(jacrev(jacfwd))", "third", _nested(jacfwd, jacrev, jacfwd), reference_as="jacfwd(jacfwd(jacfwd))"
    ),
)

FAMILIES = ("first", "second", "vmap", "jacobians", "third")

#: The compositions an op with ``matrix="core"`` runs: each mode once (reverse, forward, a
#: second order, vmap, the explicit Jacobians' derivative); its ``"full"`` siblings run them all.
CORE_COMPOSITIONS = ("grad", "jvp", "jacrev", "jacfwd", "hessian", "vmap(jacrev)", "jacrev(jacobians)")


# --- running a composition on an op and on its reference ---------------------------------


def flatten(result: object) -> Tensors:
    """Every tensor of a nested result, in order."""
    if isinstance(result, torch.Tensor):
        return (result,)
    out: list[torch.Tensor] = []
    for item in result:  # type: ignore[attr-defined]
        out.extend(flatten(item))
    return tuple(out)


def probes_for(op: Any, inputs: Tensors, seed: int) -> Probes:
    """Fixed random probes of one sample of ``inputs`` (which carry a leading batch dim)."""
    one = tuple(x[0] for x in inputs)
    _, sizes = op.validate(one)
    gen = torch.Generator().manual_seed(seed)
    dtype = inputs[0].dtype

    def like(shape: Sequence[int]) -> torch.Tensor:
        return torch.randn(tuple(shape), generator=gen, dtype=torch.float64).to(dtype)

    return Probes(like(op.out_tail(sizes)), tuple(like(x.shape) for x in one), tuple(like(x.shape) for x in one))


def run(composition: Composition, f: Fn, jac_f: Fn, inputs: Tensors, probes: Probes) -> Tensors:
    """``composition`` of ``f`` over a batch of samples (every input has a leading batch dim)."""
    if composition.mode == "per_sample":
        return flatten(vmap(lambda *ys: composition.apply(f, jac_f, ys, probes))(*inputs))
    if composition.mode == "native":
        batched = Probes(
            probes.W,
            tuple(t.expand_as(x) for t, x in zip(probes.T, inputs, strict=True)),
            tuple(u.expand_as(x) for u, x in zip(probes.U, inputs, strict=True)),
        )
        return flatten(composition.apply(f, jac_f, inputs, batched))
    return flatten(composition.apply(f, jac_f, inputs, probes))


def reference_jacobians(op: Any) -> Fn:
    """``(value, J_1, ..., J_k)`` of one sample by ``jacrev`` of the op's reference."""

    def jac(*xs: torch.Tensor) -> Tensors:
        out = op.reference(*xs)
        jacs = []
        for i in range(len(xs)):
            j = jacrev(op.reference, argnums=i)(*xs)
            jacs.append(j if op.elementwise else j.reshape(out.numel(), xs[i].numel()))
        return (out, *jacs)

    return jac


def apply_to_op(op: Any, composition: Composition, inputs: Tensors, probes: Probes) -> Tensors:
    """The composition applied to the op (under the caller's backend)."""
    return run(composition, op, op.explicit_jacobians, inputs, probes)


def by_name(name: str) -> Composition:
    """The composition called ``name``."""
    for composition in COMPOSITIONS:
        if composition.name == name:
            return composition
    raise KeyError(f"no composition named {name!r}")


def reference_composition(composition: Composition) -> Composition:
    """What computes ``composition``'s result on the reference (itself, or its ``reference_as``)."""
    return composition if composition.reference_as is None else by_name(composition.reference_as)


def apply_to_reference(op: Any, composition: Composition, inputs: Tensors, probes: Probes) -> Tensors:
    """The composition's result on the op's reference, in float64 (computed as
    ``reference_composition(composition)``: the same tensors)."""
    composition = reference_composition(composition)

    def f64(xs: Tensors) -> Tensors:
        return tuple(x.detach().double() for x in xs)

    probes64 = Probes(probes.W.double(), f64(probes.T), f64(probes.U))
    return run(composition, op.reference, reference_jacobians(op), f64(inputs), probes64)


def relative_error(ours: Tensors, reference: Tensors) -> float:
    """max_i |ours_i - ref_i| / max_i |ref_i| over every entry of every result (nan: inf)."""
    if len(ours) != len(reference):
        return float("inf")
    worst = 0.0
    scale = 0.0
    for a, b in zip(ours, reference, strict=True):
        if a.shape != b.shape:
            return float("inf")
        a64, b64 = a.detach().double(), b.detach().double()
        if not torch.equal(torch.isnan(a64), torch.isnan(b64)):
            return float("inf")
        finite = torch.isfinite(b64)
        if finite.any():
            worst = max(worst, float((a64 - b64)[finite].abs().max()))
            scale = max(scale, float(b64[finite].abs().max()))
    return worst / scale if scale > 0 else worst

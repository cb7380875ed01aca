"""BAL bundle adjustment through pyceres (PyPI, Ceres 2.2), as a second reference to ceres_bal.cc.

The cost function is Ceres's SnavelyReprojectionError written in Python (pyceres ships no BAL
cost), with its Jacobian by forward-mode dual numbers that follow ceres::Jet's arithmetic
operation for operation (jet.h: *, /, sqrt, sin, cos) through ceres::AngleAxisRotatePoint,
one 12-wide derivative for the 9 camera and 3 point parameters, as AutoDiffCostFunction<.., 2, 9, 3>
does. Slow (a Python call per residual block and evaluation) but for a reference trace only.

Needs numpy and pyceres only, never torch; run it in a throwaway environment:
    python3 -m venv /tmp/pyceres-venv && /tmp/pyceres-venv/bin/pip install pyceres
    /tmp/pyceres-venv/bin/python benchmarks/ba/ceres_bal_pyceres.py examples/data/problem-49-7776-pre.txt \
        --trace benchmarks/ba/ceres_traces/problem-49-7776-pre-full-dense_schur-pyceres.csv
Output lines as ceres_bal's: iterations, termination, initial cost, final cost, time.
"""

import argparse
import math
import pathlib
import time

import numpy as np
import pyceres

N = 12  # 9 camera + 3 point parameters, one Jet over both blocks as AutoDiffCostFunction


class Jet:
    """ceres::Jet<double, 12>: value a and derivative v, with jet.h's formulas."""

    __slots__ = ("a", "v")

    def __init__(self, a: float, v: list[float]) -> None:
        self.a = a
        self.v = v

    def __add__(self, g):
        if isinstance(g, Jet):
            return Jet(self.a + g.a, [x + y for x, y in zip(self.v, g.v, strict=True)])
        return Jet(self.a + g, self.v)

    __radd__ = __add__

    def __sub__(self, g):
        if isinstance(g, Jet):
            return Jet(self.a - g.a, [x - y for x, y in zip(self.v, g.v, strict=True)])
        return Jet(self.a - g, self.v)

    def __rsub__(self, s):  # s - f
        return Jet(s - self.a, [-x for x in self.v])

    def __neg__(self):
        return Jet(-self.a, [-x for x in self.v])

    def __mul__(self, g):
        if isinstance(g, Jet):  # Jet(f.a * g.a, f.a * g.v + f.v * g.a)
            fa, ga = self.a, g.a
            return Jet(fa * ga, [fa * y + x * ga for x, y in zip(self.v, g.v, strict=True)])
        return Jet(self.a * g, [x * g for x in self.v])

    __rmul__ = __mul__

    def __truediv__(self, g):
        if isinstance(g, Jet):  # g_a_inverse = 1 / g.a; f_a_by_g_a = f.a * g_a_inverse
            ginv = 1.0 / g.a
            q = self.a * ginv
            return Jet(q, [(x - q * y) * ginv for x, y in zip(self.v, g.v, strict=True)])
        ginv = 1.0 / g
        return Jet(self.a * ginv, [x * ginv for x in self.v])

    def __rtruediv__(self, s):  # s / g: Jet(s / g.a, g.v * (-s / (g.a * g.a)))
        m = -s / (self.a * self.a)
        return Jet(s / self.a, [x * m for x in self.v])

    def __gt__(self, s):
        return self.a > s


def _sqrt(f):
    if isinstance(f, Jet):  # tmp = sqrt(f.a); two_a_inverse = 1 / (2 tmp)
        t = math.sqrt(f.a)
        inv = 1.0 / (2.0 * t)
        return Jet(t, [x * inv for x in f.v])
    return math.sqrt(f)


def _cos(f):
    if isinstance(f, Jet):  # Jet(cos(f.a), -sin(f.a) * f.v)
        m = -math.sin(f.a)
        return Jet(math.cos(f.a), [m * x for x in f.v])
    return math.cos(f)


def _sin(f):
    if isinstance(f, Jet):  # Jet(sin(f.a), cos(f.a) * f.v)
        m = math.cos(f.a)
        return Jet(math.sin(f.a), [m * x for x in f.v])
    return math.sin(f)


EPS = float(np.finfo(np.float64).eps)
ZERO = [0.0] * N


def angle_axis_rotate_point(aa, pt):
    """ceres/rotation.h AngleAxisRotatePoint, both branches."""
    theta2 = aa[0] * aa[0] + aa[1] * aa[1] + aa[2] * aa[2]
    if theta2 > EPS:
        theta = _sqrt(theta2)
        costheta = _cos(theta)
        sintheta = _sin(theta)
        one = Jet(1.0, ZERO) if isinstance(theta, Jet) else 1.0  # T(1.0): Jet / Jet, not double / Jet
        theta_inverse = one / theta
        w = [aa[0] * theta_inverse, aa[1] * theta_inverse, aa[2] * theta_inverse]
        wx = [w[1] * pt[2] - w[2] * pt[1], w[2] * pt[0] - w[0] * pt[2], w[0] * pt[1] - w[1] * pt[0]]
        tmp = (w[0] * pt[0] + w[1] * pt[1] + w[2] * pt[2]) * (one - costheta)
        return [pt[i] * costheta + wx[i] * sintheta + w[i] * tmp for i in range(3)]
    wx = [aa[1] * pt[2] - aa[2] * pt[1], aa[2] * pt[0] - aa[0] * pt[2], aa[0] * pt[1] - aa[1] * pt[0]]
    return [pt[i] + wx[i] for i in range(3)]


def snavely(camera, point, ox: float, oy: float):
    """SnavelyReprojectionError::operator() of Ceres's examples, over floats or Jets."""
    p = angle_axis_rotate_point(camera[0:3], point)
    p = [p[0] + camera[3], p[1] + camera[4], p[2] + camera[5]]
    xp = -p[0] / p[2]
    yp = -p[1] / p[2]
    l1, l2 = camera[7], camera[8]
    r2 = xp * xp + yp * yp
    distortion = 1.0 + r2 * (l1 + l2 * r2)
    focal = camera[6]
    return focal * distortion * xp - ox, focal * distortion * yp - oy


SEEDS = [[1.0 if j == i else 0.0 for j in range(N)] for i in range(N)]


class SnavelyCost(pyceres.CostFunction):
    def __init__(self, ox: float, oy: float) -> None:
        super().__init__()
        self.set_num_residuals(2)
        self.set_parameter_block_sizes([9, 3])
        self.ox, self.oy = ox, oy

    def Evaluate(self, parameters, residuals, jacobians) -> bool:
        cam = parameters[0].tolist()
        pt = parameters[1].tolist()
        if jacobians is None:
            rx, ry = snavely(cam, pt, self.ox, self.oy)
            residuals[0], residuals[1] = rx, ry
            return True
        jc = [Jet(c, SEEDS[i]) for i, c in enumerate(cam)]
        jp = [Jet(c, SEEDS[9 + i]) for i, c in enumerate(pt)]
        rx, ry = snavely(jc, jp, self.ox, self.oy)
        residuals[0], residuals[1] = rx.a, ry.a
        # Row-major 2 x 9 and 2 x 3 blocks (a constant block's buffer is a scratch array).
        jacobians[0][:] = rx.v[:9] + ry.v[:9]
        jacobians[1][:] = rx.v[9:] + ry.v[9:]
        return True


class Trace(pyceres.IterationCallback):
    def __init__(self) -> None:
        super().__init__()
        self.rows = [
            "iter,iteration,cost,cost_change,gradient_max_norm,step_norm,relative_decrease,"
            "trust_region_radius,linear_solver_iterations,step_is_successful"
        ]

    def __call__(self, s):
        self.rows.append(
            f"iter,{s.iteration},{s.cost:.12e},{s.cost_change:.12e},{s.gradient_max_norm:.12e},"
            f"{s.step_norm:.12e},{s.relative_decrease:.12e},{s.trust_region_radius:.12e},"
            f"{s.linear_solver_iterations},{int(s.step_is_successful)}"
        )
        print(self.rows[-1], flush=True)
        return pyceres.CallbackReturnType.SOLVER_CONTINUE


def load_bal(path: str):
    tok = pathlib.Path(path).read_text().split()
    nc, npt, nobs = int(tok[0]), int(tok[1]), int(tok[2])
    obs = np.array(tok[3 : 3 + 4 * nobs], dtype=object).reshape(nobs, 4)
    ci, pi = obs[:, 0].astype(int), obs[:, 1].astype(int)
    xy = obs[:, 2:].astype(np.float64)
    rest = np.array(tok[3 + 4 * nobs : 3 + 4 * nobs + 9 * nc + 3 * npt], dtype=np.float64)
    return ci, pi, xy, rest[: 9 * nc].reshape(nc, 9).copy(), rest[9 * nc :].reshape(npt, 3).copy()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("file")
    ap.add_argument("--solver", default="dense_schur", choices=["dense_schur", "iterative_schur", "sparse_schur"])
    ap.add_argument("--fix-intrinsics", action="store_true")
    ap.add_argument("--fix-first-camera", action="store_true")
    ap.add_argument("--max-iterations", type=int, default=50)
    ap.add_argument("--trace", help="write the 'iter,' lines (with header) to this CSV file")
    args = ap.parse_args()

    ci, pi, xy, cams, pts = load_bal(args.file)
    cam_blocks = list(cams)  # row views: Ceres keeps their pointers
    pt_blocks = list(pts)
    problem = pyceres.Problem()
    costs = []  # keep the Python objects alive
    for k in range(len(ci)):
        cost = SnavelyCost(float(xy[k, 0]), float(xy[k, 1]))
        costs.append(cost)
        problem.add_residual_block(cost, None, [cam_blocks[ci[k]], pt_blocks[pi[k]]])
    if args.fix_intrinsics:
        for c in cam_blocks:
            if problem.has_parameter_block(c):
                problem.set_manifold(c, pyceres.SubsetManifold(9, [6, 7, 8]))
    if args.fix_first_camera and problem.has_parameter_block(cam_blocks[0]):
        problem.set_parameter_block_constant(cam_blocks[0])

    options = pyceres.SolverOptions()
    options.linear_solver_type = {
        "dense_schur": pyceres.LinearSolverType.DENSE_SCHUR,
        "iterative_schur": pyceres.LinearSolverType.ITERATIVE_SCHUR,
        "sparse_schur": pyceres.LinearSolverType.SPARSE_SCHUR,
    }[args.solver]
    if args.solver == "iterative_schur":
        options.preconditioner_type = pyceres.PreconditionerType.SCHUR_JACOBI
    options.max_num_iterations = args.max_iterations
    options.num_threads = 1
    trace = Trace()
    options.callbacks = [trace]
    summary = pyceres.SolverSummary()
    start = time.perf_counter()
    pyceres.solve(options, problem, summary)
    seconds = time.perf_counter() - start

    print(summary.FullReport())
    if args.trace:
        pathlib.Path(args.trace).write_text("\n".join(trace.rows) + "\n")
    print(f"iterations: {summary.num_successful_steps + summary.num_unsuccessful_steps}")
    print(f"last_iteration: {len(trace.rows) - 2}")
    print(f"termination: {summary.termination_type.name}")
    print(f"initial cost: {summary.initial_cost:.9e}")
    print(f"final cost: {summary.final_cost:.9e}")
    print(f"time: {seconds:.6f} s")


if __name__ == "__main__":
    main()

"""Bundle adjustment of a BAL problem by peer libraries, to be timed side by side with torch_imgeom.ba.

Peers (each ``run_<peer>(path, *, fix_intrinsics, fix_first_camera, threads, max_iterations=50)``
returns a dict, or None with the reason in ``UNAVAILABLE[peer]`` when its library does not import):

* ``pycolmap``: COLMAP's own bundle adjuster (``pycolmap.create_default_ceres_bundle_adjuster``:
  COLMAP builds the Ceres problem in C++ from a ``pycolmap.Reconstruction``, with its
  ``ReprojErrorCostFunctor`` for the RADIAL camera model, and solves it with the Ceres 2.2 that
  pycolmap bundles). One COLMAP camera (f, cx = cy = 0, k1, k2; the principal point held constant)
  and one trivial rig and frame per BAL camera. BAL looks down -z with ``p = -P.xy / P.z``; COLMAP
  looks down +z with ``p = P.xy / P.z``. With ``Rx(pi) = diag(1, -1, -1)``, ``R' = Rx(pi) R`` and
  ``t' = Rx(pi) t`` give ``P' = (Px, -Py, -Pz)``, so ``P'.x / P'.z`` is BAL's x and ``P'.y / P'.z`` is
  minus BAL's y: the observations become ``(x, -y)``, and RADIAL's ``u (1 + k1 r^2 + k2 r^4)`` is
  BAL's distortion. The quaternion of ``R'`` is ``Rx(pi)``'s quaternion (x=1) times ``R``'s, formed
  exactly. COLMAP's cost sets the residual of a point behind the camera (``P'.z < eps``) to zero,
  where Ceres's Snavely cost does not: on the Ladybug problems 31 observations are behind their
  camera, so COLMAP's initial cost is the BAL cost without them. The dict's costs are COLMAP's own
  (what its solver minimizes); ``bal_initial_cost`` / ``bal_final_cost`` are the BAL Snavely cost of
  all observations at COLMAP's start and solution, evaluated here in float64 numpy.
* ``theseus``: theseus-ai's Levenberg-Marquardt (``th.LevenbergMarquardt``, ``vectorize=True``) with
  ``th.CholmodSparseSolver`` (scikit-sparse's CHOLMOD on ``J^T J + damping I``). Theseus's own BA cost
  (``th.eb.Reprojection``) is BAL's Snavely model but keeps the intrinsics as auxiliary (constant)
  variables, so the cost here is that model written as a ``th.CostFunction`` with analytic Jacobians
  for an SE3 pose, the point and (f, k1, k2); the pose is ``th.SE3(exp(omega), t)`` as in
  ``theseus.utils.examples.Camera.from_params``. With the CHOLMOD solver theseus's LM allows neither
  adaptive nor ellipsoidal damping: the damping is a fixed multiple of the identity and every step
  is accepted; it stops when the relative cost change is under ``rel_err_tolerance`` (1e-6 here, as
  Ceres's function_tolerance). The damping defaults to theseus's 1e-3 (``--theseus-damping``).

Costs are Ceres's ``0.5 * sum of squared residuals`` (pixels); ``time`` is the solve only (problem
construction, ordering and symbolic analysis excluded). Install (separate venv: theseus needs torch):

    python3 -m venv /tmp/peers-venv && /tmp/peers-venv/bin/pip install torch==2.13.0
    /tmp/peers-venv/bin/pip install numpy==2.4.6 scipy==1.17.1 setuptools wheel Cython==3.3.2 \\
        pycolmap==4.2.1 urdf-parser-py==0.0.4 PyYAML==6.0.4 lxml==6.2.1
    apt-get install -y libsuitesparse-dev   # CHOLMOD headers for scikit-sparse
    /tmp/peers-venv/bin/pip install --no-deps --no-build-isolation scikit-sparse==0.4.16 \\
        theseus-ai==0.2.3 torchlie==0.1.0 torchkin==0.1.1

pycolmap alone needs only numpy (``pip install pycolmap==4.2.1``, no torch; it bundles Ceres 2.2 and
its own ``pycolmap.pyceres`` options, so no standalone pyceres). scikit-sparse must be 0.4.x:
0.5 dropped ``sksparse.cholmod.Factor`` and ``analyze_AAt``, which theseus 0.2.3 imports. theseus's
other declared requirements (differentiable-robot-model, pybind11, pytest, semantic-version) are
not needed to import it or run its LM; torchkin's import needs urdf-parser-py.

Usage: ``python benchmarks/peers/peers_ba.py FILE [--fix-intrinsics] [--fix-first-camera] [--threads N]
[--peers pycolmap,theseus] [--max-iterations N] [--theseus-damping L] [--json]``, one line per peer.
"""

from __future__ import annotations

import argparse
import bz2
import gzip
import importlib
import importlib.metadata
import json
import math
import sys
import time
import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np

PEERS = ("pycolmap", "theseus")
UNAVAILABLE: dict[str, str] = {}  # peer -> why its library did not import (set by run_<peer>)
RX_PI = np.array([1.0, -1.0, -1.0])  # diag of Rx(pi): BAL's camera frame -> COLMAP's
THESEUS_DAMPING = 1e-3  # theseus's own default for LevenbergMarquardt; see run_theseus


@dataclass(frozen=True)
class BAL:
    camera_index: np.ndarray  # (O,) int64
    point_index: np.ndarray  # (O,) int64
    observations: np.ndarray  # (O, 2) float64
    cameras: np.ndarray  # (C, 9): angle-axis (3), t (3), f, k1, k2
    points: np.ndarray  # (N, 3)


def load_bal(path: str) -> BAL:
    """BAL text (plain, .bz2 or .gz by magic bytes): header C N O, O lines 'cam pt x y', 9C, 3N numbers."""
    with open(path, "rb") as fh:
        raw = fh.read()
    if raw[:3] == b"BZh":
        raw = bz2.decompress(raw)
    elif raw[:2] == b"\x1f\x8b":
        raw = gzip.decompress(raw)
    tok = raw.split()
    nc, npt, nobs = int(tok[0]), int(tok[1]), int(tok[2])
    if len(tok) != 3 + 4 * nobs + 9 * nc + 3 * npt:
        raise ValueError(f"{path}: {len(tok)} tokens, expected {3 + 4 * nobs + 9 * nc + 3 * npt}")
    obs = np.array(tok[3 : 3 + 4 * nobs]).reshape(nobs, 4)
    rest = np.array(tok[3 + 4 * nobs :]).astype(np.float64)
    return BAL(
        camera_index=obs[:, 0].astype(np.int64),
        point_index=obs[:, 1].astype(np.int64),
        observations=obs[:, 2:].astype(np.float64),
        cameras=rest[: 9 * nc].reshape(nc, 9).copy(),
        points=rest[9 * nc :].reshape(npt, 3).copy(),
    )


def angle_axis_to_matrix(w: np.ndarray) -> np.ndarray:
    """(C, 3) -> (C, 3, 3) by Rodrigues' formula (first order below theta^2 = eps, as Ceres)."""
    theta2 = np.sum(w * w, axis=1)
    out = np.empty((len(w), 3, 3))
    K = np.zeros((len(w), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -w[:, 2], w[:, 1], -w[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = w[:, 2], -w[:, 1], w[:, 0]
    big = theta2 > np.finfo(np.float64).eps
    theta = np.sqrt(theta2[big])[:, None, None]
    Kn = K[big] / theta
    out[big] = np.eye(3) + np.sin(theta) * Kn + (1.0 - np.cos(theta)) * (Kn @ Kn)
    out[~big] = np.eye(3) + K[~big]
    return out


def bal_residuals(
    R: np.ndarray, t: np.ndarray, intrinsics: np.ndarray, points: np.ndarray, bal: BAL
) -> tuple[np.ndarray, np.ndarray]:
    """Snavely residuals (O, 2) and camera-frame depths P.z (O,) for rotations R (C, 3, 3),
    translations t (C, 3), intrinsics (C, 3) = f, k1, k2 and points (N, 3)."""
    c, j = bal.camera_index, bal.point_index
    P = np.einsum("oij,oj->oi", R[c], points[j]) + t[c]
    p = -P[:, :2] / P[:, 2:3]
    r2 = np.sum(p * p, axis=1, keepdims=True)
    k = intrinsics[c]
    pred = k[:, 0:1] * (1.0 + r2 * (k[:, 1:2] + k[:, 2:3] * r2)) * p
    return pred - bal.observations, P[:, 2]


def bal_cost(R: np.ndarray, t: np.ndarray, intrinsics: np.ndarray, points: np.ndarray, bal: BAL) -> float:
    res, _ = bal_residuals(R, t, intrinsics, points, bal)
    return 0.5 * float(np.sum(res * res))


def _version(dist: str) -> str:
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return "?"


def _import(peer: str, *modules: str) -> list[Any] | None:
    try:
        return [importlib.import_module(m) for m in modules]
    except Exception as e:  # ImportError, or a library that fails while loading
        UNAVAILABLE[peer] = f"{type(e).__name__}: {e}"
        return None


# --- pycolmap --------------------------------------------------------------------------------


def run_pycolmap(
    path: str, *, fix_intrinsics: bool, fix_first_camera: bool, threads: int, max_iterations: int = 50
) -> dict | None:
    """COLMAP's bundle adjuster (C++ problem, RADIAL reprojection cost, Ceres 2.2 bundled in pycolmap).

    Ceres's defaults are restored over COLMAP's (which sets function and parameter tolerance 0,
    gradient tolerance 1e-4, 100 iterations, 200 linear-solver iterations, 10 invalid and nonmonotonic
    steps, its own solver choice and 1 thread below 50000 residuals): DENSE_SCHUR, LM, tolerances
    1e-6 / 1e-10 / 1e-8, ``num_threads = threads``.
    """
    mods = _import("pycolmap", "pycolmap", "pycolmap.pyceres")
    if mods is None:
        return None
    pycolmap, cpyceres = mods
    bal = load_bal(path)
    C, N = len(bal.cameras), len(bal.points)

    rec = pycolmap.Reconstruction()
    for c in range(C):
        f, k1, k2 = bal.cameras[c, 6:9]
        camera = pycolmap.Camera(
            model="RADIAL", width=1, height=1, params=[f, 0.0, 0.0, k1, k2], camera_id=c + 1
        )  # the image size takes no part in bundle adjustment
        rec.add_camera_with_trivial_rig(camera)
    order = np.argsort(bal.camera_index, kind="stable")
    starts = np.concatenate([[0], np.cumsum(np.bincount(bal.camera_index, minlength=C))])
    index_in_image = np.empty(len(order), dtype=np.int64)
    w = bal.cameras[:, :3]
    theta = np.linalg.norm(w, axis=1, keepdims=True)
    half_sinc = np.where(theta > 0, np.sin(theta / 2) / np.where(theta > 0, theta, 1.0), 0.5)
    q = np.concatenate([w * half_sinc, np.cos(theta / 2)], axis=1)  # R(omega) as x, y, z, w
    for c in range(C):
        o = order[starts[c] : starts[c + 1]]
        index_in_image[o] = np.arange(len(o))
        x, y, z, qw = q[c]
        q_colmap = np.array([qw, -z, y, -x])  # (x=1 quaternion of Rx(pi)) * q
        image = pycolmap.Image(
            name=str(c), keypoints=bal.observations[o] * np.array([1.0, -1.0]), camera_id=c + 1, image_id=c + 1
        )
        cam_from_world = pycolmap.Rigid3d(pycolmap.Rotation3d(q_colmap), bal.cameras[c, 3:6] * RX_PI)
        rec.add_image_with_trivial_frame(image, cam_from_world)
    point_order = np.argsort(bal.point_index, kind="stable")
    point_starts = np.concatenate([[0], np.cumsum(np.bincount(bal.point_index, minlength=N))])
    point_ids = []
    for j in range(N):
        track = pycolmap.Track()
        for k in point_order[point_starts[j] : point_starts[j + 1]]:
            track.add_element(int(bal.camera_index[k]) + 1, int(index_in_image[k]))
        point_ids.append(rec.add_point3D(bal.points[j], track))

    options = pycolmap.BundleAdjustmentOptions()
    options.print_summary = False
    options.refine_principal_point = False
    options.refine_focal_length = not fix_intrinsics
    options.refine_extra_params = not fix_intrinsics
    options.ceres.auto_select_solver_type = False
    options.ceres.min_num_residuals_for_cpu_multi_threading = 0
    so = options.ceres.solver_options
    so.minimizer_type = cpyceres.MinimizerType.TRUST_REGION
    so.trust_region_strategy_type = cpyceres.TrustRegionStrategyType.LEVENBERG_MARQUARDT
    so.linear_solver_type = cpyceres.LinearSolverType.DENSE_SCHUR
    so.function_tolerance = 1e-6
    so.gradient_tolerance = 1e-10
    so.parameter_tolerance = 1e-8
    so.max_num_iterations = max_iterations
    so.max_linear_solver_iterations = 500
    so.max_num_consecutive_invalid_steps = 5
    so.max_consecutive_nonmonotonic_steps = 5
    so.num_threads = threads
    config = pycolmap.BundleAdjustmentConfig()
    for c in range(C):
        config.add_image(c + 1)
    if fix_first_camera:
        config.set_constant_rig_from_world_pose(rec.image(1).frame_id)
    adjuster = pycolmap.create_default_ceres_bundle_adjuster(options, config, rec)

    start = time.perf_counter()
    summary = adjuster.solve()
    seconds = time.perf_counter() - start
    cs = summary.ceres_summary

    # BAL's cost at the start (all observations, and those in front of their camera) and at
    # COLMAP's solution mapped back (R = Rx(pi) R', t = Rx(pi) t').
    R0 = angle_axis_to_matrix(bal.cameras[:, :3])
    res0, depth0 = bal_residuals(R0, bal.cameras[:, 3:6], bal.cameras[:, 6:9], bal.points, bal)
    e0 = 0.5 * np.sum(res0 * res0, axis=1)
    front = depth0 < 0
    R1, t1, k1 = np.empty((C, 3, 3)), np.empty((C, 3)), np.empty((C, 3))
    for c in range(C):
        pose = rec.image(c + 1).cam_from_world()
        R1[c] = RX_PI[:, None] * pose.rotation.matrix()
        t1[c] = RX_PI * np.asarray(pose.translation)
        params = np.asarray(rec.camera(c + 1).params)
        k1[c] = params[[0, 3, 4]]
    X1 = np.array([rec.point3D(i).xyz for i in point_ids])
    bal_final = bal_cost(R1, t1, k1, X1, bal)
    front_cost = float(np.sum(e0[front]))
    rel = abs(cs.initial_cost - front_cost) / front_cost

    note = (
        f"{cs.termination_type.name}: {cs.message}; threads used {cs.num_threads_used}; "
        f"{int(np.sum(~front))} of {len(front)} observations behind their camera (BAL P.z > 0) have zero "
        f"residual in COLMAP's cost: its initial cost equals BAL's over the {int(np.sum(front))} in front "
        f"({front_cost:.9e}, rel. diff {rel:.1e}); BAL cost of all observations {float(np.sum(e0)):.9e} -> "
        f"{bal_final:.9e} at COLMAP's solution; pose = quaternion + translation (7 numbers, product "
        f"manifold), intrinsics a separate (f, cx, cy, k1, k2) block: Schur structure {cs.schur_structure_used} "
        f"(Ceres's BAL example: 2,3,9); Ceres defaults otherwise (DENSE_SCHUR, LM, ftol 1e-6, gtol 1e-10, "
        f"ptol 1e-8)"
    )
    return {
        "name": (
            f"pycolmap {pycolmap.__version__} (COLMAP bundle adjuster, Ceres {pycolmap.__ceres_version__}) "
            f"RADIAL, DENSE_SCHUR LM, {threads} thread(s)"
        ),
        "initial_cost": float(cs.initial_cost),
        "final_cost": float(cs.final_cost),
        "iterations": int(cs.num_successful_steps + cs.num_unsuccessful_steps),
        "time": seconds,
        "note": note,
        "bal_initial_cost": float(np.sum(e0)),
        "bal_final_cost": bal_final,
        "ceres_solve_seconds": float(cs.total_time_in_seconds),
    }


# --- theseus ---------------------------------------------------------------------------------


def _snavely_cost_class(th: Any, torch: Any) -> type:
    class SnavelyReprojection(th.CostFunction):
        """BAL's camera model: r = f (1 + k1 |p|^2 + k2 |p|^4) p - observed, p = -P.xy / P.z,
        P = pose * X; pose SE3, point Point3 and intrinsics Vector (f, k1, k2), each optimized or
        held constant (an auxiliary variable)."""

        def __init__(
            self, pose: Any, point: Any, intrinsics: Any, observed: Any, opt_pose: bool, opt_intrinsics: bool, name: str
        ) -> None:
            super().__init__(th.ScaleCostWeight(torch.tensor(1.0, dtype=torch.float64)), name=name)
            self.pose, self.point, self.intrinsics, self.observed = pose, point, intrinsics, observed
            self.opt_pose, self.opt_intrinsics = opt_pose, opt_intrinsics
            self.register_optim_vars(
                (["pose"] if opt_pose else []) + ["point"] + (["intrinsics"] if opt_intrinsics else [])
            )
            self.register_aux_vars(
                ([] if opt_pose else ["pose"]) + ([] if opt_intrinsics else ["intrinsics"]) + ["observed"]
            )

        def _project(self, P: Any) -> tuple[Any, ...]:
            k = self.intrinsics.tensor
            f, k1, k2 = k[:, 0:1], k[:, 1:2], k[:, 2:3]
            p = -P[:, :2] / P[:, 2:3]
            r2 = (p * p).sum(dim=1, keepdim=True)
            d = 1.0 + r2 * (k1 + k2 * r2)
            return p, r2, d, f, k1, k2

        def error(self) -> Any:
            p, _, d, f, _, _ = self._project(self.pose.transform_from(self.point).tensor)
            return f * d * p - self.observed.tensor

        def jacobians(self) -> tuple[list[Any], Any]:
            J_transform: list[Any] = []  # d(pose * X) / d(pose tangent) (B, 3, 6), / dX (B, 3, 3)
            P = self.pose.transform_from(self.point, J_transform).tensor
            p, r2, d, f, k1, k2 = self._project(P)
            err = f * d * p - self.observed.tensor
            inv_z = 1.0 / P[:, 2]
            dp_dP = P.new_zeros(P.shape[0], 2, 3)
            dp_dP[:, 0, 0] = -inv_z
            dp_dP[:, 1, 1] = -inv_z
            dp_dP[:, :, 2] = P[:, :2] * (inv_z * inv_z)[:, None]
            eye = torch.eye(2, dtype=P.dtype).expand(P.shape[0], 2, 2)
            dr_dp = (f * d)[:, :, None] * eye + (2.0 * f * (k1 + 2.0 * k2 * r2))[:, :, None] * (
                p[:, :, None] * p[:, None, :]
            )
            dr_dP = dr_dp @ dp_dP
            out = [dr_dP @ J_transform[0]] if self.opt_pose else []
            out.append(dr_dP @ J_transform[1])
            if self.opt_intrinsics:
                out.append(torch.stack([d * p, f * r2 * p, f * r2 * r2 * p], dim=2))
            return out, err

        def dim(self) -> int:
            return 2

        def _copy_impl(self, new_name: str | None = None) -> SnavelyReprojection:
            return SnavelyReprojection(
                self.pose.copy(),
                self.point.copy(),
                self.intrinsics.copy(),
                self.observed.copy(),
                self.opt_pose,
                self.opt_intrinsics,
                name=new_name or self.name,
            )

    return SnavelyReprojection


def run_theseus(
    path: str,
    *,
    fix_intrinsics: bool,
    fix_first_camera: bool,
    threads: int,
    max_iterations: int = 50,
    damping: float = THESEUS_DAMPING,
) -> dict | None:
    """theseus LM + CholmodSparseSolver on the BAL Snavely cost (float64, CPU).

    ``damping`` is the LM's fixed ``lambda`` in ``J^T J + lambda I``: with CHOLMOD theseus rejects
    ``adaptive_damping`` and ``ellipsoidal_damping``, and accepts every step, cost increases
    included. The default is theseus's own, 1e-3. No single value suits all the shipped problems:
    1e-3 takes problem-49-7776 full from 8.5e5 to 2.4e17 in one step, after which CHOLMOD reports
    "matrix not positive definite" (status FAIL), but converges fastest elsewhere; 1.0 never
    diverges here but crawls (50 iterations without reaching the tolerance on every problem).
    Stops at ``|d cost| / cost < 1e-6`` or ``|d cost| < 1e-10`` (theseus's rel/abs_err_tolerance).
    ``iterations`` counts LM steps (linear solves), each one applied.
    """
    mods = _import("theseus", "torch", "theseus")
    if mods is None:
        return None
    torch, th = mods
    torch.set_num_threads(threads)
    bal = load_bal(path)
    C, N = len(bal.cameras), len(bal.points)
    f64 = torch.float64
    Cost = _snavely_cost_class(th, torch)

    cams = torch.tensor(bal.cameras, dtype=f64)
    rot = th.SO3.exp_map(cams[:, :3]).tensor  # as theseus.utils.examples.Camera.from_params
    poses = [
        th.SE3(tensor=torch.cat([rot[c : c + 1], cams[c : c + 1, 3:6, None]], dim=2), name=f"pose{c}") for c in range(C)
    ]
    intrinsics = [th.Vector(tensor=cams[c : c + 1, 6:9].clone(), name=f"intrinsics{c}") for c in range(C)]
    pts = torch.tensor(bal.points, dtype=f64)
    points = [th.Point3(tensor=pts[j : j + 1].clone(), name=f"point{j}") for j in range(N)]
    obs = torch.tensor(bal.observations, dtype=f64)
    objective = th.Objective(dtype=f64)
    for k in range(len(obs)):
        c, j = int(bal.camera_index[k]), int(bal.point_index[k])
        observed = th.Point2(tensor=obs[k : k + 1].clone(), name=f"observed{k}")
        opt_pose = not (fix_first_camera and c == 0)
        objective.add(Cost(poses[c], points[j], intrinsics[c], observed, opt_pose, not fix_intrinsics, name=f"r{k}"))
    optimizer = th.LevenbergMarquardt(
        objective,
        linear_solver_cls=th.CholmodSparseSolver,
        vectorize=True,
        max_iterations=max_iterations,
        step_size=1.0,
        abs_err_tolerance=1e-10,
        rel_err_tolerance=1e-6,
    )
    with torch.no_grad():
        initial = float(objective.error_metric()[0])

    failure = ""
    steps_applied = [0]  # theseus calls this after each applied step that did not converge

    def count_steps(_opt: Any, _info: Any, _delta: Any, it: int) -> None:
        steps_applied[0] = it + 1

    start = time.perf_counter()
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        try:
            info = optimizer.optimize(damping=damping, track_err_history=True, end_iter_callback=count_steps)
        except Exception as e:  # e.g. sksparse.cholmod.CholmodNotPositiveDefiniteError
            info, failure = None, f"{type(e).__name__}: {e}"
    seconds = time.perf_counter() - start
    with torch.no_grad():
        final = float(objective.error_metric()[0])

    if info is not None:
        iterations = int(torch.isfinite(info.err_history[0]).sum()) - 1
        status = info.status[0].name
    else:  # the steps applied before the failing linear solve
        iterations, status = steps_applied[0], "FAIL"
    solves = iterations + (1 if failure else 0)
    R = np.stack([p.tensor[0, :, :3].numpy() for p in poses])
    t = np.stack([p.tensor[0, :, 3].numpy() for p in poses])
    K = np.stack([v.tensor[0].numpy() for v in intrinsics])
    X = np.stack([p.tensor[0].numpy() for p in points])
    bal_final = bal_cost(R, t, K, X, bal)
    bal_initial = bal_cost(
        angle_axis_to_matrix(bal.cameras[:, :3]), bal.cameras[:, 3:6], bal.cameras[:, 6:9], bal.points, bal
    )
    note = (
        f"{status}{' (' + failure + ')' if failure else ''}; LM damping {damping:g} * I fixed, every step "
        f"accepted (CHOLMOD allows no adaptive/ellipsoidal damping); rel_err_tolerance 1e-6; SE3 pose "
        f"(theseus retraction), intrinsics (f, k1, k2) a Vector; cost function: BAL Snavely model with "
        f"analytic Jacobians (theseus's th.eb.Reprojection cannot optimize intrinsics); torch threads {threads} "
        f"(CHOLMOD uses the system BLAS); {seconds / max(solves, 1):.3f} s per linear solve; numpy BAL cost "
        f"{bal_initial:.9e} -> {bal_final:.9e}"
    )
    return {
        "name": (
            f"theseus {_version('theseus-ai')} LevenbergMarquardt + CholmodSparseSolver (scikit-sparse "
            f"{_version('scikit-sparse')}), damping {damping:g}, torch {torch.__version__}, {threads} thread(s)"
        ),
        "initial_cost": initial,
        "final_cost": final,
        "iterations": iterations,
        "time": seconds,
        "note": note,
        "bal_initial_cost": bal_initial,
        "bal_final_cost": bal_final,
    }


RUNNERS = {"pycolmap": run_pycolmap, "theseus": run_theseus}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("file")
    ap.add_argument("--fix-intrinsics", action="store_true")
    ap.add_argument("--fix-first-camera", action="store_true")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--max-iterations", type=int, default=50)
    ap.add_argument("--peers", default=",".join(PEERS), help=f"comma-separated, of {', '.join(PEERS)}")
    ap.add_argument("--theseus-damping", type=float, default=THESEUS_DAMPING, help="LM damping (lambda I)")
    ap.add_argument("--json", action="store_true", help="print each result as one JSON object per line")
    args = ap.parse_args(argv)
    peers = [p.strip() for p in args.peers.split(",") if p.strip()]
    unknown = [p for p in peers if p not in RUNNERS]
    if unknown:
        ap.error(f"unknown peer(s) {', '.join(unknown)}; known: {', '.join(PEERS)}")
    for peer in peers:
        extra = {"damping": args.theseus_damping} if peer == "theseus" else {}
        result = RUNNERS[peer](
            args.file,
            fix_intrinsics=args.fix_intrinsics,
            fix_first_camera=args.fix_first_camera,
            threads=args.threads,
            max_iterations=args.max_iterations,
            **extra,
        )
        if result is None:
            reason = UNAVAILABLE.get(peer, "unknown reason")
            if args.json:
                print(json.dumps({"peer": peer, "unavailable": reason}), flush=True)
            else:
                print(f"{peer}: unavailable ({reason})", flush=True)
            continue
        if args.json:
            print(json.dumps({"peer": peer, **result}), flush=True)
        else:
            fc = result["final_cost"]
            print(
                f"{result['name']}: initial {result['initial_cost']:.9e} final "
                f"{fc:.9e}{'' if math.isfinite(fc) else ' (not finite)'} iterations {result['iterations']} "
                f"time {result['time']:.3f} s | {result['note']}",
                flush=True,
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())

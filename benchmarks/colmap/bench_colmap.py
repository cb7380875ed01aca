"""COLMAP's cameras and bundle adjustment, side by side with pycolmap 4.2.1 (and kornia's distortion).

    python benchmarks/colmap/bench_colmap.py [--full] [--out benchmarks/colmap/results_colmap.md]

1. Projections at N = 1e6 (OPENCV, OPENCV_FISHEYE; float32 and float64; 1 and 2 threads): our
   C++ kernels (value; value + both Jacobians; forward + backward of a sum), the torch path's
   Jacobians, kornia's ``distort_points`` with autograd (OPENCV only: kornia has no fisheye) and
   pycolmap's batched ``img_from_cam`` (value only, float64). Best of 5. Then unprojections
   (OPENCV, OPENCV_FISHEYE, FOV, EUCM; 1 thread) against pycolmap's ``cam_from_img`` and kornia's
   ``undistort_points``.
2. Bundle adjustment of pycolmap synthetic reconstructions (one SIMPLE_RADIAL camera, track length
   6, noisy poses, points and keypoints) from 40 to 400 images (1,000 with --full), 1 thread:
   pycolmap's bundle adjuster (its auto solver: dense Schur to 50 images, sparse Schur above)
   against ``colmap.bundle_adjust``; time, iterations and the final costs' relative difference.
   A plot of time against images next to the table.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import sys
import tempfile
import time

import torch

from torch_imgeom import cameras, colmap

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))  # benchmarks/: harness.py, targets.py
from harness import best

HERE = pathlib.Path(__file__).resolve().parent


#: The cameras of the projection and unprojection tables (the first two: both tables).
PARAMS = {
    "OPENCV": torch.tensor([500.0, 505.0, 320.0, 240.0, -0.05, 0.01, 1e-3, -1e-3], dtype=torch.float64),
    "OPENCV_FISHEYE": torch.tensor([400.0, 405.0, 320.0, 240.0, 0.05, 0.01, 5e-3, 1e-3], dtype=torch.float64),
    "FOV": torch.tensor([500.0, 505.0, 320.0, 240.0, 0.6], dtype=torch.float64),
    "EUCM": torch.tensor([420.0, 425.0, 320.0, 240.0, 0.5, 1.0], dtype=torch.float64),
}


#: points per projection table (``--quick``: 1e5)
POINTS = {"n": 1_000_000}


def _camera_points(seed: int) -> torch.Tensor:
    """``POINTS["n"]`` camera points in front of the camera, within ~40 degrees of the axis, float64."""
    g = torch.Generator().manual_seed(seed)
    X = torch.randn(POINTS["n"], 3, generator=g, dtype=torch.float64) * 0.3
    X[:, 2] = 1 + X[:, 2].abs()
    return X


def projections(lines: list[str]) -> None:
    import kornia
    import pycolmap

    X = _camera_points(seed=0)
    setups = {name: PARAMS[name] for name in ("OPENCV", "OPENCV_FISHEYE")}
    lines += [
        f"## Projections, N = {POINTS['n']:.0e} (ms, best of 5)",
        "",
        "| model | dtype | threads | ours value | ours value + Jacobians | ours value + Jacobians, out= "
        "| ours fwd+bwd | torch path Jacobians | kornia fwd+bwd | pycolmap img_from_cam | kornia / ours fwd+bwd "
        "| pycolmap / ours value | pycolmap value / ours value + Jacobians, out= |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, params in setups.items():
        model = cameras.model(name)
        cam = pycolmap.Camera(model=name, width=640, height=480, params=params.numpy())
        Xn = X.numpy()
        for dtype in (torch.float32, torch.float64):
            p, Xd = params.to(dtype), X.to(dtype)
            for threads in (1, 2):
                torch.set_num_threads(threads)
                value = best(lambda p=p, Xd=Xd, model=model: model.project(p, Xd))
                jac = best(lambda p=p, Xd=Xd, model=model: model.project_op.explicit_jacobians(p, Xd))
                # into buffers written before, as a Gauss-Newton loop reuses them: no first-touch page faults
                buffers = tuple(torch.empty_like(r) for r in model.project_op.explicit_jacobians(p, Xd))
                jac_out = best(
                    lambda p=p, Xd=Xd, buffers=buffers, model=model: model.project_op.explicit_jacobians(
                        p, Xd, out=buffers
                    )
                )
                del buffers

                def fwd_bwd(p=p, Xd=Xd, model=model) -> None:
                    Xr, pr = Xd.clone().requires_grad_(), p.clone().requires_grad_()
                    model.project(pr, Xr).sum().backward()

                both = best(fwd_bwd)
                torch_path = best(lambda p=p, Xd=Xd, model=model: model.project_jacobians(p, Xd), repeat=2)
                kornia_time = float("nan")
                if name == "OPENCV":
                    K = torch.tensor([[p[0], 0, p[2]], [0, p[1], p[3]], [0, 0, 1]], dtype=dtype)

                    def korn(Xd=Xd, K=K, p=p) -> None:
                        Xr, d = Xd.clone().requires_grad_(), p[4:].clone().requires_grad_()
                        # kornia distorts pixels of the undistorted pinhole
                        pinhole = Xr[:, :2] / Xr[:, 2:] * p[:2] + p[2:4]
                        kornia.geometry.calibration.distort_points(pinhole, K, d).sum().backward()

                    kornia_time = best(korn)
                colmap_time = (
                    best(lambda cam=cam, Xn=Xn: cam.img_from_cam(Xn)) if dtype == torch.float64 else float("nan")
                )
                lines.append(
                    f"| {name} | {str(dtype)[6:]} | {threads} | {value * 1e3:.1f} | {jac * 1e3:.1f} "
                    f"| {jac_out * 1e3:.1f} | {both * 1e3:.1f} "
                    f"| {torch_path * 1e3:.0f} | {kornia_time * 1e3:.1f} | {colmap_time * 1e3:.1f} "
                    f"| {kornia_time / both:.2f} | {colmap_time / value:.2f} | {colmap_time / jac_out:.2f} |"
                )
                print(lines[-1], flush=True)
    torch.set_num_threads(1)
    lines.append("")


def _kornia_opencv(params: torch.Tensor, X: torch.Tensor) -> torch.Tensor:
    """OPENCV's pixels (*, 2) by kornia's ``distort_points`` (pixels of the undistorted pinhole in)."""
    import kornia

    zero, one = params[0] * 0, params[0] * 0 + 1
    K = torch.stack(
        [
            torch.stack([params[0], zero, params[2]]),
            torch.stack([zero, params[1], params[3]]),
            torch.stack([zero, zero, one]),
        ]
    )
    pinhole = X[..., :2] / X[..., 2:] * params[:2] + params[2:4]
    return kornia.geometry.calibration.distort_points(pinhole[None], K, params[4:])[0]


def _plain_fisheye(params: torch.Tensor, X: torch.Tensor) -> torch.Tensor:
    """OPENCV_FISHEYE's pixels (*, 2) in plain torch ops, kornia's style (kornia has no fisheye):
    COLMAP's theta (1 + k1 theta^2 + ... + k4 theta^8) / r scaling of u = (X / Z, Y / Z), r > 0."""
    u = X[..., :2] / X[..., 2:]
    r = u.norm(dim=-1, keepdim=True)
    theta = torch.atan(r)
    t2 = theta * theta
    k1, k2, k3, k4 = params[4], params[5], params[6], params[7]
    thetad = theta * (1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))
    return u * (thetad / r) * params[:2] + params[2:4]


AUTOGRAD_PEERS = {
    "OPENCV": ("kornia distort_points", _kornia_opencv),
    "OPENCV_FISHEYE": ("plain torch", _plain_fisheye),
}


def jacobians_vs_autograd(lines: list[str]) -> None:
    """Value + both Jacobians per point, ours against a peer's function under autograd: the same
    outputs by ``vmap(jacrev)`` (per-point J_params and J_X, the torch.func idiom), and the
    cheapest route autograd has to part of them, J_X by two backward passes of one-hot
    gradients (the parameters shared, so no per-point J_params). 1 thread."""
    from torch.func import jacrev, vmap

    X = _camera_points(seed=0)
    torch.set_num_threads(1)
    lines += [
        f"## Value + Jacobians against autograd, N = {POINTS['n']:.0e}, 1 thread (ms)",
        "",
        "The peer is kornia's `distort_points` for OPENCV and a plain-torch fisheye in kornia's style for",
        "OPENCV_FISHEYE (kornia has none). `vmap(jacrev)` gives the same outputs as ours (x, J_params",
        "(N, 2, P), J_X (N, 2, 3)); two backward passes give only J_X (the parameters' gradient is summed",
        "over the points). One run of each peer, best of 5 of ours.",
        "",
        "| model | peer | dtype | ours value + Jacobians | ours, out= | peer vmap(jacrev) | peer / ours "
        "| peer J_X by 2 backward passes | peer / ours | max abs difference of x, J (relative) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, (peer_name, peer) in AUTOGRAD_PEERS.items():
        model = cameras.model(name)
        for dtype in (torch.float32, torch.float64):
            p, Xd = PARAMS[name].to(dtype), X.to(dtype)
            ours = best(lambda p=p, Xd=Xd, model=model: model.project_op.explicit_jacobians(p, Xd))
            buffers = tuple(torch.empty_like(r) for r in model.project_op.explicit_jacobians(p, Xd))
            ours_out = best(
                lambda p=p, Xd=Xd, b=buffers, model=model: model.project_op.explicit_jacobians(p, Xd, out=b)
            )
            del buffers

            def same_outputs(p=p, Xd=Xd, peer=peer):
                def f(params, X):
                    x = peer(params, X)
                    return x, x

                (J_params, J_X), x = vmap(jacrev(f, argnums=(0, 1), has_aux=True), in_dims=(None, 0))(p, Xd)
                return x, J_params, J_X

            def two_backward(p=p, Xd=Xd, peer=peer):
                Xr, pr = Xd.clone().requires_grad_(), p.clone().requires_grad_()
                x = peer(pr, Xr)
                rows = [
                    torch.autograd.grad(
                        x, Xr, torch.zeros_like(x).index_fill_(-1, torch.tensor(i), 1), retain_graph=i == 0
                    )[0]
                    for i in range(2)
                ]
                return x, torch.stack(rows, -2)

            start = time.perf_counter()
            x_peer, Jp_peer, JX_peer = same_outputs()
            vmapped = time.perf_counter() - start
            backward = best(two_backward, repeat=1)
            results = model.project_op.explicit_jacobians(p, Xd)
            diff = max(
                float((a - b).abs().max() / a.abs().max())
                for a, b in zip(results, (x_peer, Jp_peer, JX_peer), strict=True)
            )
            lines.append(
                f"| {name} | {peer_name} | {str(dtype)[6:]} | {ours * 1e3:.1f} | {ours_out * 1e3:.1f} "
                f"| {vmapped * 1e3:.0f} | {vmapped / ours:.0f} | {backward * 1e3:.1f} | {backward / ours:.1f} "
                f"| {diff:.1e} |"
            )
            print(lines[-1], flush=True)
    lines.append("")


def unprojections(lines: list[str]) -> None:
    """Unprojections at N = 1e6, 1 thread: ours (C++ kernels, the torch path) against pycolmap's
    batched ``cam_from_img`` (float64 value) and kornia's ``undistort_points`` with autograd (OPENCV)."""
    import kornia
    import pycolmap

    from torch_imgeom import use_backend

    torch.set_num_threads(1)
    X = _camera_points(seed=1)
    setups = PARAMS
    lines += [
        f"## Unprojections, N = {POINTS['n']:.0e}, 1 thread (ms, best of 3)",
        "",
        "| model | dtype | ours value | ours value + Jacobians | ours fwd+bwd | torch path value "
        "| pycolmap cam_from_img | kornia undistort fwd+bwd | pycolmap / ours value | torch path / ours value "
        "| kornia / ours fwd+bwd |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, params in setups.items():
        model = cameras.model(name)
        cam = pycolmap.Camera(model=name, width=640, height=480, params=params.numpy())
        for dtype in (torch.float32, torch.float64):
            p = params.to(dtype)
            x = model.project(params, X).to(dtype)
            value = best(lambda p=p, x=x, model=model: model.unproject(p, x), repeat=3)
            jac = best(lambda p=p, x=x, model=model: model.unproject_jacobians(p, x), repeat=3)

            def fwd_bwd(p=p, x=x, model=model) -> None:
                xr, pr = x.clone().requires_grad_(), p.clone().requires_grad_()
                model.unproject(pr, xr).sum().backward()

            both = best(fwd_bwd, repeat=3)
            with use_backend("torch"):
                torch_path = best(lambda p=p, x=x, model=model: model.unproject(p, x), repeat=1)
            colmap_time = float("nan")
            if dtype == torch.float64:
                xn = x.numpy()
                colmap_time = best(lambda cam=cam, xn=xn: cam.cam_from_img(xn), repeat=3)
            kornia_time = float("nan")
            if name == "OPENCV":
                K = torch.tensor([[p[0], 0, p[2]], [0, p[1], p[3]], [0, 0, 1]], dtype=dtype)

                def korn(x=x, K=K, p=p) -> None:
                    xr, d = x.clone().requires_grad_(), p[4:].clone().requires_grad_()
                    kornia.geometry.calibration.undistort_points(xr, K, d).sum().backward()

                kornia_time = best(korn, repeat=3)
            lines.append(
                f"| {name} | {str(dtype)[6:]} | {value * 1e3:.1f} | {jac * 1e3:.1f} | {both * 1e3:.1f} "
                f"| {torch_path * 1e3:.0f} | {colmap_time * 1e3:.1f} | {kornia_time * 1e3:.1f} "
                f"| {colmap_time / value:.2f} | {torch_path / value:.1f} | {kornia_time / both:.2f} |"
            )
            print(lines[-1], flush=True)
    lines += [
        "",
        "kornia's `undistort_points` runs 5 fixed-point iterations (its default) and differentiates through",
        "them; ours and pycolmap's run Newton to convergence (ours: to 4 eps, derivatives by the implicit",
        "function theorem).",
        "",
    ]


def _dataset(num_images: int, seed: int = 0):
    import pycolmap

    pycolmap.set_random_seed(seed)
    options = pycolmap.SyntheticDatasetOptions()
    options.num_rigs = 1
    options.num_frames_per_rig = num_images
    options.num_points3D = 35 * num_images
    options.track_length = 6
    reconstruction = pycolmap.synthesize_dataset(options)
    noise = pycolmap.SyntheticNoiseOptions()
    noise.point2D_stddev = 1.0
    noise.point3D_stddev = 0.02
    noise.rig_from_world_rotation_stddev = 0.2
    noise.rig_from_world_translation_stddev = 0.02
    pycolmap.synthesize_noise(noise, reconstruction)
    return reconstruction


def bundle_adjustment(lines: list[str], sizes: list[int]) -> list[dict]:
    import pycolmap

    torch.set_num_threads(1)
    rows = []
    lines += [
        "## Bundle adjustment vs pycolmap (1 thread)",
        "",
        "Synthetic: one SIMPLE_RADIAL camera, 35 points per image, track length 6, keypoint noise 1 px,",
        "noisy poses and points. pycolmap's own auto solver choice; ours `solver='auto'`. Best of 3 below",
        "400 images, one run above.",
        "",
        "| images | observations | pycolmap s (iterations, solver) | ours s (iterations, solver) | ours / pycolmap "
        "| final cost, relative difference |",
        "|---|---|---|---|---|---|",
    ]
    for size in sizes:
        reference = _dataset(size)
        with tempfile.TemporaryDirectory() as folder:
            reference.write_binary(folder)
            ours_input = colmap.read_model(folder)
        options = pycolmap.BundleAdjustmentOptions()
        options.print_summary = False
        options.ceres.solver_options.num_threads = 1
        config = pycolmap.BundleAdjustmentConfig()
        for image_id in sorted(reference.reg_image_ids()):
            config.add_image(image_id)
        config.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
        # best of 3 below 400 images (a solve of 0.1 s varies by 2x on this shared machine), once above;
        # each of pycolmap's solves on a fresh copy of the noisy model
        repeat = 3 if size < 400 else 1
        theirs = ours = float("inf")
        for _ in range(repeat):
            model = pycolmap.Reconstruction(reference)
            start = time.perf_counter()
            summary = pycolmap.create_default_bundle_adjuster(options, config, model).solve().ceres_summary
            theirs = min(theirs, time.perf_counter() - start)
        colmap.bundle_adjust(ours_input, max_iterations=1)  # warm (first-call setup)
        for _ in range(repeat):
            start = time.perf_counter()
            result = colmap.bundle_adjust(ours_input)
            ours = min(ours, time.perf_counter() - start)
        difference = (result.final_cost - summary.final_cost) / summary.final_cost
        steps = summary.num_successful_steps + summary.num_unsuccessful_steps
        solver = str(summary.linear_solver_type_used).split(".")[-1].lower()
        rows.append({"images": size, "pycolmap": theirs, "ours": ours})
        lines.append(
            f"| {size} | {ours_input.num_observations} | {theirs:.3f} ({steps}, {solver}) "
            f"| {ours:.3f} ({result.iterations}, {result.solver}) | {ours / theirs:.2f} | {difference:.1e} |"
        )
        print(lines[-1], flush=True)
    lines.append("")
    return rows


def plot(rows: list[dict], path: pathlib.Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    images = [r["images"] for r in rows]
    ax.loglog(images, [r["pycolmap"] for r in rows], "o-", label="pycolmap 4.2.1 (Ceres)")
    ax.loglog(images, [r["ours"] for r in rows], "s-", label="torch_imgeom colmap.bundle_adjust")
    ax.set_xlabel("images")
    ax.set_ylabel("seconds (1 thread)")
    ax.set_title("bundle adjustment, synthetic SIMPLE_RADIAL")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--full", action="store_true", help="bundle adjustment up to 1,000 images")
    parser.add_argument(
        "--quick", action="store_true", help="projection tables at N = 1e5, bundle adjustment of 40 and 100 images only"
    )
    parser.add_argument("--out", default=str(HERE / "results_colmap.md"))
    parser.add_argument("--skip-projections", action="store_true")
    parser.add_argument("--skip-ba", action="store_true", help="the camera tables only")
    args = parser.parse_args()
    if args.quick:
        POINTS["n"] = 100_000
    pathlib.Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    os.environ.setdefault("OMP_NUM_THREADS", "2")
    lines = ["# COLMAP cameras and bundle adjustment vs pycolmap", "", f"Machine: {os.cpu_count()} cores (shared).", ""]
    if not args.skip_projections:
        projections(lines)
        jacobians_vs_autograd(lines)
        unprojections(lines)
    if not args.skip_ba:
        sizes = [40, 100] if args.quick else [40, 100, 200, 400] + ([1000] if args.full else [])
        rows = bundle_adjustment(lines, sizes)
        plot(rows, pathlib.Path(args.out).parent / "results_colmap_ba.png")
        lines.append("![time against images](results_colmap_ba.png)")
    pathlib.Path(args.out).write_text("\n".join(lines) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()

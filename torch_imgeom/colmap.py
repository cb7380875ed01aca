"""COLMAP sparse reconstructions in and out (``read_model`` / ``write_model``, text or binary) and
their bundle adjustment (``bundle_adjust``, pycolmap's ``bundle_adjustment``).

The files are COLMAP's (``src/colmap/scene/reconstruction_io``): ``cameras``, ``images`` and
``points3D`` as ``.bin`` (little endian) or ``.txt``; COLMAP 4's ``rigs`` and ``frames`` are kept
as they were read (their bytes or text, written back unchanged) and not parsed yet. Poses are
COLMAP's ``cam_from_world``: a unit quaternion ``(w, x, y, z)`` and a translation, so a world
point ``X`` is ``R(q) X + t`` in the camera frame, which the camera model
(``torch_imgeom.cameras``) projects to pixels.
"""

from __future__ import annotations

import copy
import os
import struct
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

import torch

from . import cameras as camera_models
from .lm import CONVERGED, SolverOptions, Status

F64 = torch.float64
_NAMES = ("cameras", "images", "points3D")
_EXTRAS = ("rigs", "frames")
_BY_ID = {m.model_id: m for m in camera_models.MODELS.values()}


@dataclass
class Camera:
    """One COLMAP camera: its model (``torch_imgeom.cameras``), image size and parameters ``(P,)``."""

    camera_id: int
    model: str
    width: int
    height: int
    params: torch.Tensor

    @property
    def camera_model(self) -> camera_models.Model:
        return camera_models.model(self.model)


@dataclass
class Reconstruction:
    """A COLMAP sparse model as tensors (float64; ids int64).

    Attributes:
        cameras: camera id -> ``Camera``.
        image_ids, image_camera_ids: ``(I,)``.
        quaternions: ``(I, 4)`` ``cam_from_world`` rotations ``(w, x, y, z)``.
        translations: ``(I, 3)`` ``cam_from_world`` translations.
        image_names: ``I`` names.
        points2D: per image, its keypoints ``(n_i, 2)`` in pixels.
        points2D_point3D_ids: per image, the 3D point of each keypoint ``(n_i,)`` (-1: none).
        point3D_ids: ``(N,)``; points3D ``(N, 3)``; colors ``(N, 3)`` uint8; errors ``(N,)``.
        tracks: per 3D point, its observations ``(t, 2)``: ``(image_id, point2D_idx)``.
        extras: COLMAP 4's ``rigs`` and ``frames`` files as read (bytes for ``.bin``, text for ``.txt``).
    """

    cameras: dict[int, Camera]
    image_ids: torch.Tensor
    image_camera_ids: torch.Tensor
    quaternions: torch.Tensor
    translations: torch.Tensor
    image_names: list[str]
    points2D: list[torch.Tensor]  # noqa: N815 (COLMAP's names)
    points2D_point3D_ids: list[torch.Tensor]  # noqa: N815 (COLMAP's names)
    point3D_ids: torch.Tensor  # noqa: N815 (COLMAP's names)
    points3D: torch.Tensor  # noqa: N815 (COLMAP's names)
    colors: torch.Tensor
    errors: torch.Tensor
    tracks: list[torch.Tensor]
    extras: dict[str, tuple[str, bytes | str]] = field(default_factory=dict)

    @property
    def num_observations(self) -> int:
        return int(sum(int((ids >= 0).sum()) for ids in self.points2D_point3D_ids))

    def observations(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Every keypoint with a 3D point: ``(image_index (O,), point_index (O,), xy (O, 2))``,
        indices into ``image_ids`` and ``point3D_ids``."""
        counts = torch.tensor([int((ids >= 0).sum()) for ids in self.points2D_point3D_ids], dtype=torch.int64)
        images = torch.repeat_interleave(torch.arange(len(self.points2D_point3D_ids)), counts)
        if not self.points2D:
            return images, images.clone(), torch.empty(0, 2, dtype=F64)
        ids = torch.cat([ids[ids >= 0] for ids in self.points2D_point3D_ids])
        xy = torch.cat([k[i >= 0] for k, i in zip(self.points2D, self.points2D_point3D_ids, strict=True)]).reshape(
            -1, 2
        )
        order = torch.argsort(self.point3D_ids)
        sorted_ids = self.point3D_ids[order]
        at = torch.searchsorted(sorted_ids, ids).clamp_max(max(sorted_ids.numel() - 1, 0))
        if ids.numel() and (sorted_ids.numel() == 0 or not bool((sorted_ids[at] == ids).all())):
            missing = ids[sorted_ids[at] != ids] if sorted_ids.numel() else ids
            raise ValueError(
                f"Reconstruction: keypoints observe 3D points that are not in points3D: {missing[:10].tolist()}"
            )
        return images, order[at], xy

    def reprojection_residuals(self) -> torch.Tensor:
        """``project(R X + t) - xy`` per observation ``(O, 2)``, pixels (nan where a point is
        not projectable)."""
        return self._residuals(*self.observations())

    def _residuals(self, image_index: torch.Tensor, point_index: torch.Tensor, xy: torch.Tensor) -> torch.Tensor:
        R = quaternion_to_rotation_matrix(self.quaternions)
        X = (R[image_index] @ self.points3D[point_index].unsqueeze(-1)).squeeze(-1) + self.translations[image_index]
        residuals = torch.empty_like(xy)
        camera_of_image = self.image_camera_ids[image_index]
        for camera_id, camera in self.cameras.items():
            rows = camera_of_image == camera_id
            residuals[rows] = camera.camera_model.project(camera.params, X[rows]) - xy[rows]
        return residuals

    def point_errors(self) -> torch.Tensor:
        """``(N,)`` each point's mean reprojection error over its observations, pixels (COLMAP's
        ``UpdatePoint3DErrors``; what ``errors`` holds after ``bundle_adjust``)."""
        return self._point_errors(*self.observations())

    def _point_errors(self, image_index: torch.Tensor, point_index: torch.Tensor, xy: torch.Tensor) -> torch.Tensor:
        norms = torch.linalg.vector_norm(self._residuals(image_index, point_index, xy), dim=-1)
        total = torch.zeros(self.point3D_ids.numel(), dtype=F64).index_add_(0, point_index, norms)
        counts = torch.bincount(point_index, minlength=self.point3D_ids.numel())
        return torch.where(counts > 0, total / counts.clamp_min(1), torch.full_like(total, -1.0))

    def mean_reprojection_error(self) -> float:
        """The mean reprojection error in pixels over the observations (pycolmap's
        ``compute_mean_reprojection_error``)."""
        return float(torch.linalg.vector_norm(self.reprojection_residuals(), dim=-1).mean())


def quaternion_to_rotation_matrix(q: torch.Tensor) -> torch.Tensor:
    """Rotation matrices ``(*, 3, 3)`` of unit quaternions ``(*, 4)`` ``(w, x, y, z)`` (Hamilton,
    COLMAP's and Eigen's convention; normalized first, as Eigen's ``toRotationMatrix`` of COLMAP's
    normalized quaternions)."""
    q = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    return torch.stack([torch.stack(r, -1) for r in rows], -2)


# --- reading ----------------------------------------------------------------------------------


def _detect(path: str) -> str:
    names = set(os.listdir(path))
    for ext in (".bin", ".txt"):
        if all(n + ext in names for n in _NAMES):
            return ext
    raise FileNotFoundError(
        f"read_model: {path!r} holds no COLMAP model (cameras, images and points3D as .bin or .txt); "
        f"it has {sorted(names)}"
    )


def read_model(path: str | os.PathLike[str], ext: str | None = None) -> Reconstruction:
    """Read a COLMAP sparse model from a folder (text or binary, detected; ``ext`` ``".bin"`` or
    ``".txt"`` to choose).

    Args:
        path: the model's folder (``cameras``, ``images``, ``points3D``; ``rigs``, ``frames`` when
            present).
        ext: ``".bin"``, ``".txt"`` or None (binary when both are there).

    Returns:
        ``Reconstruction``.

    Example:
        >>> import tempfile, torch
        >>> from torch_imgeom import colmap
        >>> rec = colmap.synthetic_reconstruction(num_images=3, num_points=20, seed=0)
        >>> with tempfile.TemporaryDirectory() as d:
        ...     colmap.write_model(rec, d, format="bin")
        ...     back = colmap.read_model(d)
        >>> bool(torch.equal(back.points3D, rec.points3D)), back.num_observations == rec.num_observations
        (True, True)
    """
    path = os.fspath(path)
    ext = ext if ext is not None else _detect(path)
    if ext not in (".bin", ".txt"):
        raise ValueError(f"read_model: ext must be '.bin', '.txt' or None, got {ext!r}")
    parts = _read_binary(path) if ext == ".bin" else _read_text(path)
    extras = {}
    for name in _EXTRAS:
        file = os.path.join(path, name + ext)
        if os.path.exists(file):
            with open(file, "rb") as handle:
                data = handle.read()
            extras[name] = (ext, data if ext == ".bin" else data.decode())
    return Reconstruction(**parts, extras=extras)


class _Reader:
    def __init__(self, data: bytes, name: str) -> None:
        self.data, self.at, self.name = data, 0, name

    def take(self, fmt: str) -> tuple:
        size = struct.calcsize(fmt)
        if self.at + size > len(self.data):
            raise ValueError(f"read_model: {self.name} is truncated at byte {self.at} (wanted {size} more)")
        values = struct.unpack_from(fmt, self.data, self.at)
        self.at += size
        return values

    def name_string(self) -> str:
        end = self.data.find(b"\0", self.at)
        if end < 0:
            raise ValueError(f"read_model: {self.name} is truncated inside an image name at byte {self.at}")
        text = self.data[self.at : end].decode()
        self.at = end + 1
        return text


def _read_binary(path: str) -> dict:
    def load(name: str) -> _Reader:
        with open(os.path.join(path, name + ".bin"), "rb") as handle:
            return _Reader(handle.read(), name + ".bin")

    r = load("cameras")
    cameras = {}
    for _ in range(r.take("<Q")[0]):
        camera_id, model_id, width, height = r.take("<iiQQ")
        if model_id not in _BY_ID:
            raise ValueError(f"read_model: cameras.bin: camera {camera_id} has unknown model id {model_id}")
        model = _BY_ID[model_id]
        params = torch.tensor(r.take(f"<{model.num_params}d"), dtype=F64)
        cameras[camera_id] = Camera(camera_id, model.name, width, height, params)
    r = load("images")
    ids, cams, quats, trans, names, keypoints, keypoint_ids = [], [], [], [], [], [], []
    for _ in range(r.take("<Q")[0]):
        image_id, *pose, camera_id = r.take("<i7di")
        ids.append(image_id)
        quats.append(pose[:4])
        trans.append(pose[4:])
        cams.append(camera_id)
        names.append(r.name_string())
        n = r.take("<Q")[0]
        flat = r.take("<" + "ddq" * n)
        keypoints.append(torch.tensor([flat[3 * i : 3 * i + 2] for i in range(n)], dtype=F64).reshape(n, 2))
        keypoint_ids.append(torch.tensor(flat[2::3], dtype=torch.int64))
    r2 = load("points3D")
    pids, xyz, rgb, errors, tracks = [], [], [], [], []
    for _ in range(r2.take("<Q")[0]):
        point_id, x, y, z, red, green, blue, error, length = r2.take("<Q3d3BdQ")
        pids.append(point_id)
        xyz.append((x, y, z))
        rgb.append((red, green, blue))
        errors.append(error)
        tracks.append(torch.tensor(r2.take("<" + "ii" * length), dtype=torch.int64).reshape(length, 2))
    return _parts(cameras, ids, cams, quats, trans, names, keypoints, keypoint_ids, pids, xyz, rgb, errors, tracks)


def _parts(cameras, ids, cams, quats, trans, names, keypoints, keypoint_ids, pids, xyz, rgb, errors, tracks) -> dict:  # noqa: ANN001
    return {
        "cameras": cameras,
        "image_ids": torch.tensor(ids, dtype=torch.int64),
        "image_camera_ids": torch.tensor(cams, dtype=torch.int64),
        "quaternions": torch.tensor(quats, dtype=F64).reshape(-1, 4),
        "translations": torch.tensor(trans, dtype=F64).reshape(-1, 3),
        "image_names": names,
        "points2D": keypoints,
        "points2D_point3D_ids": keypoint_ids,
        "point3D_ids": torch.tensor(pids, dtype=torch.int64),
        "points3D": torch.tensor(xyz, dtype=F64).reshape(-1, 3),
        "colors": torch.tensor(rgb, dtype=torch.uint8).reshape(-1, 3),
        "errors": torch.tensor(errors, dtype=F64),
        "tracks": tracks,
    }


def _data_lines(path: str, name: str) -> list[str]:
    with open(os.path.join(path, name + ".txt")) as handle:
        return [line.strip() for line in handle if line.strip() and not line.lstrip().startswith("#")]


def _read_text(path: str) -> dict:
    cameras = {}
    for line in _data_lines(path, "cameras"):
        camera_id, model, width, height, *params = line.split()
        spec = camera_models.model(model)
        if len(params) != spec.num_params:
            raise ValueError(
                f"read_model: cameras.txt: camera {camera_id} ({model}) has {len(params)} parameters, "
                f"expected {spec.num_params}"
            )
        cameras[int(camera_id)] = Camera(
            int(camera_id), model, int(width), int(height), torch.tensor([float(p) for p in params], dtype=F64)
        )
    # images: two lines each (the second may be empty: read with the blank lines kept)
    with open(os.path.join(path, "images.txt")) as handle:
        lines = [line.rstrip("\n") for line in handle if not line.startswith("#")]
    ids, cams, quats, trans, names, keypoints, keypoint_ids = [], [], [], [], [], [], []
    i = 0
    while i < len(lines):
        if not lines[i].strip():
            i += 1
            continue
        fields = lines[i].split()
        ids.append(int(fields[0]))
        quats.append([float(v) for v in fields[1:5]])
        trans.append([float(v) for v in fields[5:8]])
        cams.append(int(fields[8]))
        names.append(" ".join(fields[9:]))
        points = lines[i + 1].split() if i + 1 < len(lines) else []
        keypoints.append(torch.tensor([float(v) for j, v in enumerate(points) if j % 3 != 2], dtype=F64).reshape(-1, 2))
        keypoint_ids.append(torch.tensor([int(v) for v in points[2::3]], dtype=torch.int64))
        i += 2
    pids, xyz, rgb, errors, tracks = [], [], [], [], []
    for line in _data_lines(path, "points3D"):
        fields = line.split()
        pids.append(int(fields[0]))
        xyz.append([float(v) for v in fields[1:4]])
        rgb.append([int(v) for v in fields[4:7]])
        errors.append(float(fields[7]))
        tracks.append(torch.tensor([int(v) for v in fields[8:]], dtype=torch.int64).reshape(-1, 2))
    return _parts(cameras, ids, cams, quats, trans, names, keypoints, keypoint_ids, pids, xyz, rgb, errors, tracks)


# --- writing ----------------------------------------------------------------------------------


def write_model(reconstruction: Reconstruction, path: str | os.PathLike[str], format: str = "bin") -> None:
    """Write a ``Reconstruction`` as a COLMAP sparse model into folder ``path`` (created).

    Args:
        reconstruction: what to write.
        path: the folder.
        format: ``"bin"`` (byte for byte COLMAP's writer) or ``"txt"`` (17 significant digits,
            as COLMAP's). COLMAP 4's rigs and frames are written back as they were read, when
            read in the same format.
    """
    if format not in ("bin", "txt"):
        raise ValueError(f"write_model: format must be 'bin' or 'txt', got {format!r}")
    path = os.fspath(path)
    os.makedirs(path, exist_ok=True)
    (_write_binary if format == "bin" else _write_text)(reconstruction, path)
    for name, (ext, data) in reconstruction.extras.items():
        if ext == "." + format:
            with open(os.path.join(path, name + ext), "wb") as handle:
                handle.write(data if isinstance(data, bytes) else data.encode())


def _write_binary(rec: Reconstruction, path: str) -> None:
    out = [struct.pack("<Q", len(rec.cameras))]
    for camera in rec.cameras.values():
        model = camera.camera_model
        out.append(struct.pack("<iiQQ", camera.camera_id, model.model_id, camera.width, camera.height))
        out.append(struct.pack(f"<{model.num_params}d", *camera.params.tolist()))
    with open(os.path.join(path, "cameras.bin"), "wb") as handle:
        handle.write(b"".join(out))
    out = [struct.pack("<Q", len(rec.image_names))]
    for i, name in enumerate(rec.image_names):
        pose = rec.quaternions[i].tolist() + rec.translations[i].tolist()
        out.append(struct.pack("<i7di", int(rec.image_ids[i]), *pose, int(rec.image_camera_ids[i])))
        out.append(name.encode() + b"\0")
        keypoints, ids = rec.points2D[i].tolist(), rec.points2D_point3D_ids[i].tolist()
        out.append(struct.pack("<Q", len(ids)))
        out.append(
            struct.pack(
                "<" + "ddq" * len(ids), *[v for (x, y), p in zip(keypoints, ids, strict=True) for v in (x, y, p)]
            )
        )
    with open(os.path.join(path, "images.bin"), "wb") as handle:
        handle.write(b"".join(out))
    out = [struct.pack("<Q", len(rec.point3D_ids))]
    for i, point_id in enumerate(rec.point3D_ids.tolist()):
        track = rec.tracks[i].flatten().tolist()
        out.append(
            struct.pack(
                "<Q3d3BdQ",
                point_id,
                *rec.points3D[i].tolist(),
                *rec.colors[i].tolist(),
                float(rec.errors[i]),
                len(track) // 2,
            )
        )
        out.append(struct.pack("<" + "i" * len(track), *track))
    with open(os.path.join(path, "points3D.bin"), "wb") as handle:
        handle.write(b"".join(out))


def _g(value: float) -> str:
    return f"{value:.17g}"


def _write_text(rec: Reconstruction, path: str) -> None:
    lines = [
        "# Camera list with one line of data per camera:",
        "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]",
        f"# Number of cameras: {len(rec.cameras)}",
    ]
    for camera in rec.cameras.values():
        params = " ".join(_g(p) for p in camera.params.tolist())
        lines.append(f"{camera.camera_id} {camera.model} {camera.width} {camera.height} {params}")
    with open(os.path.join(path, "cameras.txt"), "w") as handle:
        handle.write("\n".join(lines) + "\n")
    mean = rec.num_observations / max(len(rec.image_names), 1)
    lines = [
        "# Image list with two lines of data per image:",
        "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
        "#   POINTS2D[] as (X, Y, POINT3D_ID)",
        f"# Number of images: {len(rec.image_names)}, mean observations per image: {_g(mean)}",
    ]
    for i, name in enumerate(rec.image_names):
        pose = " ".join(_g(v) for v in rec.quaternions[i].tolist() + rec.translations[i].tolist())
        lines.append(f"{int(rec.image_ids[i])} {pose} {int(rec.image_camera_ids[i])} {name}")
        keypoints, ids = rec.points2D[i].tolist(), rec.points2D_point3D_ids[i].tolist()
        # COLMAP ends each triple with a space (the line too, when it has any)
        lines.append("".join(f"{_g(x)} {_g(y)} {p} " for (x, y), p in zip(keypoints, ids, strict=True)))
    with open(os.path.join(path, "images.txt"), "w") as handle:
        handle.write("\n".join(lines) + "\n")
    lengths = [t.shape[0] for t in rec.tracks]
    mean_track = sum(lengths) / max(len(lengths), 1)
    lines = [
        "# 3D point list with one line of data per point:",
        "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)",
        f"# Number of points: {len(lengths)}, mean track length: {_g(mean_track)}",
    ]
    for i, point_id in enumerate(rec.point3D_ids.tolist()):
        xyz = " ".join(_g(v) for v in rec.points3D[i].tolist())
        rgb = " ".join(str(v) for v in rec.colors[i].tolist())
        track = " ".join(str(v) for v in rec.tracks[i].flatten().tolist())
        lines.append(f"{point_id} {xyz} {rgb} {_g(float(rec.errors[i]))} {track}".rstrip())
    with open(os.path.join(path, "points3D.txt"), "w") as handle:
        handle.write("\n".join(lines) + "\n")


# --- a small synthetic reconstruction (tests, examples) --------------------------------------


def synthetic_reconstruction(
    num_images: int = 8, num_points: int = 200, model: str = "SIMPLE_RADIAL", noise: float = 0.0, seed: int = 0
) -> Reconstruction:
    """Cameras on a circle around points near the origin, all sharing one camera of ``model``
    (default parameters of a 640 x 480 image, f = 500, small distortions), every point seen by
    every image, observations with Gaussian pixel ``noise``."""
    g = torch.Generator().manual_seed(seed)
    spec = camera_models.model(model)
    params = spec.default_params(500.0, 640, 480)
    if spec.focal and spec.num_params > spec.focal + 2:  # half of a random draw of the extras
        drawn = camera_models._sample_params(spec, torch.Generator().manual_seed(seed + 1), ())
        params[spec.focal + 2 :] = 0.5 * drawn[spec.focal + 2 :]
    points = torch.randn(num_points, 3, generator=g, dtype=F64)
    # rotations about y within +-0.3 rad; every camera 6 units from the origin along its axis
    half = (torch.linspace(-0.3, 0.3, num_images, dtype=F64) / 2).unsqueeze(-1)
    zero = torch.zeros_like(half)
    quaternions = torch.cat([torch.cos(half), zero, torch.sin(half), zero], -1)
    translations = torch.tensor([0.0, 0.0, 6.0], dtype=F64).expand(num_images, 3).clone()
    R = quaternion_to_rotation_matrix(quaternions)
    keypoints, keypoint_ids = [], []
    for i in range(num_images):
        X = points @ R[i].T + translations[i]
        xy = spec.project(params, X)
        keypoints.append(xy + noise * torch.randn(xy.shape, generator=g, dtype=F64))
        keypoint_ids.append(torch.arange(1, num_points + 1, dtype=torch.int64))
    tracks = [
        torch.stack([torch.arange(1, num_images + 1), torch.full((num_images,), j)], -1) for j in range(num_points)
    ]
    return Reconstruction(
        cameras={1: Camera(1, model, 640, 480, params)},
        image_ids=torch.arange(1, num_images + 1, dtype=torch.int64),
        image_camera_ids=torch.ones(num_images, dtype=torch.int64),
        quaternions=quaternions,
        translations=translations,
        image_names=[f"image{i:04d}.png" for i in range(num_images)],
        points2D=keypoints,
        points2D_point3D_ids=keypoint_ids,
        point3D_ids=torch.arange(1, num_points + 1, dtype=torch.int64),
        points3D=points,
        colors=torch.zeros(num_points, 3, dtype=torch.uint8),
        errors=torch.zeros(num_points, dtype=F64),
        tracks=tracks,
    )


# --- bundle adjustment --------------------------------------------------------------------------

#: COLMAP's Ceres options for bundle adjustment (``BundleAdjustmentOptions``' solver options):
#: 100 iterations, no function or parameter tolerance, gradient tolerance 1e-4, 200 PCG
#: iterations, 10 invalid steps in a row.
COLMAP_SOLVER_OPTIONS = SolverOptions(
    max_iterations=100,
    function_tolerance=0.0,
    gradient_tolerance=1e-4,
    parameter_tolerance=0.0,
    max_linear_solver_iterations=200,
    max_consecutive_invalid_steps=10,
    backward="none",
)

#: ``solver="auto"``: ``dense_schur`` up to this many images, ``iterative_schur`` above. COLMAP
#: switches to sparse Schur at 50 images; here ``sparse_schur`` (cholespy's CHOLMOD, simplicial) is
#: slower than the dense solve wherever most images share points (pycolmap's synthetic scenes: 400
#: images, 4.2 s a factorization against 0.28 s dense; docs/bundle_adjustment.md), so it is chosen by
#: name only.
DENSE_LIMIT = 1000


@dataclass
class BundleAdjustmentResult:
    """What ``bundle_adjust`` found (pycolmap's ``BundleAdjustmentSummary`` fields where they exist).

    Attributes:
        reconstruction: the adjusted reconstruction (a new one; the input is unchanged; the two
            share the keypoint and track tensors, which the adjustment does not change).
        initial_cost, final_cost: ``0.5 * sum rho(|r|^2)``, ``r`` the reprojection errors in pixels
            (Ceres's cost, pycolmap's ``ceres_summary.initial_cost`` / ``final_cost``).
        iterations: Ceres's minimizer iterations (iteration 0 counted).
        status: the ``torch_imgeom.lm.Status``; ``message`` says why it stopped.
        history: one ``torch_imgeom.ba.IterationSummary`` per iteration.
        num_residuals, num_parameters: of the problem solved (Ceres's reduced counts).
        solver: the linear solver used. time: seconds.
    """

    reconstruction: Reconstruction
    initial_cost: float
    final_cost: float
    iterations: int
    status: Status
    message: str
    history: list
    num_residuals: int
    num_parameters: int
    solver: str
    time: float

    @property
    def converged(self) -> bool:
        return self.status in CONVERGED

    @property
    def status_name(self) -> str:
        return Status(self.status).name


def rotation_matrix_to_quaternion(R: torch.Tensor) -> torch.Tensor:
    """Unit quaternions ``(*, 4)`` ``(w, x, y, z)``, ``w >= 0``, of rotation matrices ``(*, 3, 3)``
    (Shepperd's method: the largest of the four squares, no loss of precision at any angle)."""
    m = R
    trace = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    squares = torch.stack(  # 4 w^2, 4 x^2, 4 y^2, 4 z^2
        [1 + trace, 1 + 2 * m[..., 0, 0] - trace, 1 + 2 * m[..., 1, 1] - trace, 1 + 2 * m[..., 2, 2] - trace], -1
    )
    pick = squares.argmax(-1, keepdim=True)
    s = torch.sqrt(squares.gather(-1, pick).clamp_min(0)).squeeze(-1) * 2  # 4 * the largest component
    a01, a10 = m[..., 0, 1], m[..., 1, 0]
    a02, a20 = m[..., 0, 2], m[..., 2, 0]
    a12, a21 = m[..., 1, 2], m[..., 2, 1]
    candidates = torch.stack(
        [
            torch.stack([s / 4, (a21 - a12) / s, (a02 - a20) / s, (a10 - a01) / s], -1),
            torch.stack([(a21 - a12) / s, s / 4, (a01 + a10) / s, (a02 + a20) / s], -1),
            torch.stack([(a02 - a20) / s, (a01 + a10) / s, s / 4, (a12 + a21) / s], -1),
            torch.stack([(a10 - a01) / s, (a02 + a20) / s, (a12 + a21) / s, s / 4], -1),
        ],
        -2,
    )
    q = candidates.gather(-2, pick.unsqueeze(-1).expand(*pick.shape[:-1], 1, 4)).squeeze(-2)
    q = torch.where(q[..., :1] < 0, -q, q)
    return q / torch.linalg.vector_norm(q, dim=-1, keepdim=True)


def _quaternion_to_angle_axis(q: torch.Tensor) -> torch.Tensor:
    q = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True)
    q = torch.where(q[..., :1] < 0, -q, q)
    w, v = q[..., 0], q[..., 1:]
    s = torch.linalg.vector_norm(v, dim=-1)
    scale = torch.where(s > 0, 2 * torch.atan2(s, w) / torch.where(s > 0, s, 1.0), 2 / w)
    return v * scale.unsqueeze(-1)


def _pose_constraints(
    rec: Reconstruction, R: torch.Tensor, constant: torch.Tensor, refine_poses: bool, gauge: str | None
) -> torch.Tensor:
    """``(I, 6)`` bool: the pose columns ``(w, t)`` held constant, with COLMAP's
    ``TWO_CAMS_FROM_WORLD`` gauge: the first image (by id) fixed, and of the next image whose
    baseline to it exceeds 1e-9 the translation coordinate of the largest baseline."""
    fixed = constant.unsqueeze(-1).expand(-1, 6).clone()
    if not refine_poses:
        return torch.ones_like(fixed)
    if gauge is None or int(constant.sum()) >= 2:
        return fixed
    order = torch.argsort(rec.image_ids).tolist()
    first = order[0]
    fixed[first] = True
    t = rec.translations
    for i in order[1:]:
        baseline = t[first] - R[first] @ R[i].T @ t[i]
        if float(baseline.abs().max()) > 1e-9:
            fixed[i, 3 + int(baseline.abs().argmax())] = True
            break
    else:
        raise ValueError("bundle_adjust: gauge 'two_cams_from_world' needs two images with a baseline (> 1e-9)")
    return fixed


def bundle_adjust(
    reconstruction: Reconstruction,
    *,
    refine_focal_length: bool = True,
    refine_principal_point: bool = False,
    refine_extra_params: bool = True,
    refine_rig_from_world: bool = True,
    refine_points3D: bool = True,
    constant_image_ids: Iterable[int] = (),
    constant_point3D_ids: Iterable[int] = (),
    gauge: str | None = "two_cams_from_world",
    loss: str = "trivial",
    loss_scale: float = 1.0,
    solver: str = "auto",
    callback: Callable[[Any], None] | None = None,
    options: SolverOptions | None = None,
    **overrides: Any,
) -> BundleAdjustmentResult:
    """Bundle adjustment of a COLMAP reconstruction, as pycolmap's ``bundle_adjustment``.

    Refines the images' poses, the cameras' intrinsics (shared by the images of a camera) and
    the 3D points to minimize ``0.5 * sum rho(|project(params, R X + t) - xy|^2)`` over every
    observation, pixels. Options and defaults are pycolmap's ``BundleAdjustmentOptions`` (its
    Ceres solver options: ``COLMAP_SOLVER_OPTIONS``); the gauge is COLMAP's
    ``TWO_CAMS_FROM_WORLD``. It runs on ``torch_imgeom.ba.bundle_adjust`` (Ceres's
    Levenberg-Marquardt, the C++ Schur kernels) with ``torch_imgeom.ba.ColmapCamera``: the pose
    as an angle-axis and a translation, the intrinsics shared through ``shared_intrinsics``.

    Args:
        reconstruction: a ``Reconstruction`` (``read_model``); every image registered, one
            camera per rig (COLMAP 4 rigs of several sensors raise NotImplementedError).
        refine_focal_length, refine_principal_point, refine_extra_params: which intrinsics of
            every camera are free (COLMAP's parameter groups; equirectangular has none).
        refine_rig_from_world: refine the images' poses.
        refine_points3D: refine the points.
        constant_image_ids, constant_point3D_ids: COLMAP ids held constant (poses, points).
        gauge: ``"two_cams_from_world"`` (COLMAP's choice) or None (no gauge fixed: the damping
            holds the 7 free directions).
        loss: ``"trivial"``, ``"huber"`` or ``"cauchy"`` (pycolmap's ``loss_function_type``), of
            scale ``loss_scale`` pixels.
        solver: ``"auto"`` (by the number of images: ``DENSE_LIMIT``), ``"dense_schur"``,
            ``"sparse_schur"`` (needs cholespy) or ``"iterative_schur"``.
        callback: called with each iteration's ``IterationSummary``.
        options: ``SolverOptions`` (default ``COLMAP_SOLVER_OPTIONS``); ``**overrides`` its fields.

    Returns:
        ``BundleAdjustmentResult`` with the adjusted ``reconstruction``. The result carries no
        gradient (a ``Reconstruction`` is data; use ``torch_imgeom.ba.bundle_adjust`` for gradients).

    Raises:
        ValueError: an unknown loss, solver or gauge, ids not in the reconstruction, no observations.
        NotImplementedError: cameras of several models, or rigs of several sensors.

    Example:
        >>> from torch_imgeom import colmap
        >>> rec = colmap.synthetic_reconstruction(num_images=4, num_points=40, noise=0.5, seed=0)
        >>> result = colmap.bundle_adjust(rec)
        >>> result.converged, result.final_cost < result.initial_cost
        (True, True)
    """
    from .ba import ColmapCamera
    from .ba import bundle_adjust as adjust

    fn = "colmap.bundle_adjust"
    if not isinstance(reconstruction, Reconstruction):
        raise TypeError(
            f"{fn}: argument 'reconstruction' must be a Reconstruction, got {type(reconstruction).__name__}"
        )
    for name, value in (
        ("refine_focal_length", refine_focal_length),
        ("refine_principal_point", refine_principal_point),
        ("refine_extra_params", refine_extra_params),
        ("refine_rig_from_world", refine_rig_from_world),
        ("refine_points3D", refine_points3D),
    ):
        if not isinstance(value, bool):
            raise TypeError(f"{fn}: argument '{name}' must be a bool, got {value!r}")
    if gauge not in ("two_cams_from_world", None):
        raise ValueError(f"{fn}: 'gauge' must be 'two_cams_from_world' or None, got {gauge!r}")
    if solver not in ("auto", "dense_schur", "sparse_schur", "iterative_schur"):
        raise ValueError(
            f"{fn}: 'solver' must be 'auto', 'dense_schur', 'sparse_schur' or 'iterative_schur', got {solver!r}"
        )
    if loss == "soft_l1":
        raise ValueError(
            f"{fn}: loss 'soft_l1' (pycolmap's SOFT_L1) is not implemented; use 'trivial', 'huber' or 'cauchy'"
        )
    rec = reconstruction
    _check_single_sensor_rigs(fn, rec)
    models = {camera.model for camera in rec.cameras.values()}
    if len(models) != 1:
        raise NotImplementedError(f"{fn}: cameras of one model are supported, got {sorted(models)}")
    spec = camera_models.model(models.pop())
    image_index, point_index, xy = rec.observations()
    if xy.shape[0] == 0:
        raise ValueError(f"{fn}: the reconstruction has no observations")
    num_images, P = rec.image_ids.numel(), spec.num_params
    camera_ids = sorted(rec.cameras)
    missing = sorted(set(rec.image_camera_ids.tolist()) - set(camera_ids))
    if missing:
        raise ValueError(f"{fn}: images name cameras that are not in the reconstruction: {missing[:10]}")
    group = torch.tensor([camera_ids.index(int(c)) for c in rec.image_camera_ids.tolist()], dtype=torch.int64)
    params = torch.stack([rec.cameras[c].params.to(F64) for c in camera_ids])[group]
    R = quaternion_to_rotation_matrix(rec.quaternions)
    cameras = torch.cat([_quaternion_to_angle_axis(rec.quaternions), rec.translations, params], -1)

    constant_images = _id_mask(fn, "constant_image_ids", constant_image_ids, rec.image_ids)
    constant_points = _id_mask(fn, "constant_point3D_ids", constant_point3D_ids, rec.point3D_ids)
    intrinsic_fixed = torch.zeros(P, dtype=torch.bool)
    if spec.focal == 0:  # equirectangular: nothing COLMAP refines
        intrinsic_fixed[:] = True
    else:
        intrinsic_fixed[: spec.focal] = not refine_focal_length
        intrinsic_fixed[spec.focal : spec.focal + 2] = not refine_principal_point
        intrinsic_fixed[spec.focal + 2 :] = not refine_extra_params
    pose_fixed = _pose_constraints(rec, R, constant_images, refine_rig_from_world, gauge)
    fixed_parameters = torch.cat([pose_fixed, intrinsic_fixed.expand(num_images, P)], -1)
    point_fixed = constant_points | (not refine_points3D)
    if solver == "auto":
        solver = _auto_solver(num_images)
    out = adjust(
        cameras,
        rec.points3D.to(F64),
        image_index,
        point_index,
        xy.to(F64),
        camera_model=ColmapCamera(spec),
        fixed_points=point_fixed,
        shared_intrinsics=group,
        fixed_parameters=fixed_parameters,
        solver=solver,
        loss=loss,
        loss_scale=loss_scale,
        callback=callback,
        options=options if options is not None else COLMAP_SOLVER_OPTIONS,
        **overrides,
    )
    # a new reconstruction: what the adjustment changes is new, the rest (keypoints, tracks) shared
    adjusted = copy.copy(rec)
    adjusted.cameras = {c: copy.copy(camera) for c, camera in rec.cameras.items()}
    adjusted.extras = dict(rec.extras)
    refined = out.cameras
    quaternions = rotation_matrix_to_quaternion(_rotation(refined[:, :3]))
    moved = ~pose_fixed[:, :3].all(-1)  # a constant pose keeps its quaternion bit for bit
    adjusted.quaternions = torch.where(moved.unsqueeze(-1), quaternions, rec.quaternions)
    adjusted.translations = refined[:, 3:6].clone()
    for k, c in enumerate(camera_ids):
        members = (group == k).nonzero().squeeze(-1)
        if members.numel():
            adjusted.cameras[c].params = refined[int(members[0]), 6:].clone()
    adjusted.points3D = out.points.clone()
    _update_frame_poses(adjusted)
    adjusted.errors = adjusted._point_errors(image_index, point_index, xy)  # the observations did not change
    return BundleAdjustmentResult(
        reconstruction=adjusted,
        initial_cost=out.initial_cost,
        final_cost=out.final_cost,
        iterations=out.iterations,
        status=out.status,
        message=out.message,
        history=out.history,
        num_residuals=out.num_residuals,
        num_parameters=out.num_parameters,
        solver=solver,
        time=out.time,
    )


def _auto_solver(num_images: int) -> str:
    return "dense_schur" if num_images <= DENSE_LIMIT else "iterative_schur"


def _rotation(omega: torch.Tensor) -> torch.Tensor:
    from .rotation import angle_axis_to_rotation_matrix

    return angle_axis_to_rotation_matrix(omega)


def _id_mask(fn: str, name: str, ids: Iterable[int], known: torch.Tensor) -> torch.Tensor:
    if isinstance(ids, str | bytes) or not isinstance(ids, Iterable):
        raise TypeError(f"{fn}: argument '{name}' must be a sequence of COLMAP ids, got {ids!r}")
    wanted = [int(i) for i in ids]
    index = {int(v): k for k, v in enumerate(known.tolist())}
    missing = [i for i in wanted if i not in index]
    if missing:
        raise ValueError(f"{fn}: argument '{name}' has ids not in the reconstruction: {missing[:10]}")
    mask = torch.zeros(known.numel(), dtype=torch.bool)
    mask[[index[i] for i in wanted]] = True
    return mask


def _check_single_sensor_rigs(fn: str, rec: Reconstruction) -> None:
    """COLMAP 4 frames with several images (rigs of several sensors) couple poses: not supported."""
    if "frames" not in rec.extras:
        return
    ext, data = rec.extras["frames"]
    if ext == ".txt":
        counts = [int(fields[9]) for fields in map(_text_frame, str(data).splitlines()) if fields]
    else:
        counts = [num_data for _, num_data, _ in _binary_frames(bytes(data))]  # type: ignore[arg-type]
    if any(c > 1 for c in counts):
        raise NotImplementedError(
            f"{fn}: frames of several images (COLMAP 4 rigs of several sensors) are not supported yet; "
            f"{sum(c > 1 for c in counts)} frame(s) have {max(counts)} images"
        )


def _update_frame_poses(rec: Reconstruction) -> None:
    """Give each single-image frame of COLMAP 4's ``frames`` file its image's pose: COLMAP reads
    poses from the frames (``rig_from_world``; one sensor, so ``sensor_from_rig`` is the identity
    and the rig's pose is the camera's), so an adjusted model written without this would be
    read back with its old poses."""
    if "frames" not in rec.extras:
        return
    ext, data = rec.extras["frames"]
    row = {int(i): k for k, i in enumerate(rec.image_ids.tolist())}

    def pose(image_id: int) -> list[float]:
        k = row[image_id]
        return rec.quaternions[k].tolist() + rec.translations[k].tolist()

    if ext == ".txt":
        lines = []
        for line in str(data).splitlines(keepends=True):
            fields = _text_frame(line)
            if fields and int(fields[9]) == 1 and int(fields[12]) in row:
                fields[2:9] = [_g(v) for v in pose(int(fields[12]))]
                line = " ".join(fields) + ("\n" if line.endswith("\n") else "")
            lines.append(line)
        rec.extras["frames"] = (ext, "".join(lines))
        return
    raw = bytearray(data)  # type: ignore[arg-type]
    for pose_at, num_data, first_data_id in _binary_frames(bytes(raw)):
        if num_data == 1 and first_data_id in row:
            struct.pack_into("<7d", raw, pose_at, *pose(first_data_id))
    rec.extras["frames"] = (ext, bytes(raw))


def _text_frame(line: str) -> list[str] | None:
    """A frames.txt line's fields (FRAME_ID, RIG_ID, QW..TZ, NUM_DATA_IDS, then per data id
    SENSOR_TYPE, SENSOR_ID, DATA_ID), None for a comment or blank line."""
    fields = line.split()
    return fields if fields and not fields[0].startswith("#") else None


def _binary_frames(raw: bytes) -> list[tuple[int, int, int | None]]:
    """frames.bin's records as ``(offset of rig_from_world (7 doubles), number of data ids, the
    first data id or None)``: u64 count, then per frame u32 frame id, u32 rig id, 7 doubles, u32
    count, and per data id i32 sensor type, u32 sensor id, u64 data id."""
    (num_frames,) = struct.unpack_from("<Q", raw, 0)
    offset, records = 8, []
    for _ in range(num_frames):
        pose_at = offset + 8
        (num_data,) = struct.unpack_from("<I", raw, pose_at + 56)
        first = struct.unpack_from("<Q", raw, pose_at + 60 + 8)[0] if num_data else None
        records.append((pose_at, num_data, None if first is None else int(first)))
        offset = pose_at + 60 + num_data * 16
    return records

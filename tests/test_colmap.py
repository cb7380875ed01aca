"""COLMAP reconstructions in and out (torch_imgeom/colmap.py) against pycolmap 4.2.1 (a test extra):
byte-exact round trips of pycolmap's own files (binary and text, COLMAP 4's rigs and frames
included), pycolmap reading what we write, the same reprojection error, bad files."""

import filecmp
import os

import pycolmap
import pytest
import torch

from torch_imgeom import colmap

NAMES = ("cameras", "images", "points3D", "rigs", "frames")


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    """A pycolmap synthetic reconstruction (two rigs, noisy keypoints) written by pycolmap as .bin and .txt."""
    options = pycolmap.SyntheticDatasetOptions()
    options.num_rigs = 2
    options.num_points3D = 60
    reconstruction = pycolmap.synthesize_dataset(options)
    pycolmap.synthesize_noise(pycolmap.SyntheticNoiseOptions(point2D_stddev=0.5), reconstruction)
    root = tmp_path_factory.mktemp("colmap")
    for ext in ("bin", "txt"):
        os.makedirs(root / ext)
    reconstruction.write_binary(str(root / "bin"))
    reconstruction.write_text(str(root / "txt"))
    return root, reconstruction


@pytest.mark.parametrize("ext", ["bin", "txt"])
def test_round_trips_are_byte_exact(written, tmp_path, ext):
    root, _ = written
    ours = colmap.read_model(root / ext)
    assert set(ours.extras) == {"rigs", "frames"}
    colmap.write_model(ours, tmp_path, format=ext)
    for name in NAMES:
        assert filecmp.cmp(root / ext / f"{name}.{ext}", tmp_path / f"{name}.{ext}", shallow=False), name


def test_text_and_binary_read_the_same(written):
    root, _ = written
    binary, text = colmap.read_model(root / "bin"), colmap.read_model(root / "txt")
    for field in ("image_ids", "image_camera_ids", "quaternions", "translations", "point3D_ids", "points3D", "colors"):
        assert torch.equal(getattr(binary, field), getattr(text, field)), field
    assert binary.image_names == text.image_names
    assert all(torch.equal(a, b) for a, b in zip(binary.points2D, text.points2D, strict=True))
    assert all(torch.equal(a, b) for a, b in zip(binary.tracks, text.tracks, strict=True))
    assert {k: (c.model, c.width, c.height) for k, c in binary.cameras.items()} == {
        k: (c.model, c.width, c.height) for k, c in text.cameras.items()
    }


def test_the_reprojection_error_is_pycolmap_s_and_pycolmap_reads_ours(written, tmp_path):
    root, reconstruction = written
    ours = colmap.read_model(root / "bin")
    assert ours.num_observations == reconstruction.compute_num_observations()
    expected = reconstruction.compute_mean_reprojection_error()
    assert expected > 0.1  # the noise is there
    assert abs(ours.mean_reprojection_error() - expected) <= 1e-12 * expected
    for ext in ("bin", "txt"):
        colmap.write_model(ours, tmp_path / ext, format=ext)
        back = pycolmap.Reconstruction(str(tmp_path / ext))
        back.update_point_3d_errors()
        assert back.num_points3D() == ours.point3D_ids.numel() and back.num_images() == len(ours.image_names)
        assert abs(back.compute_mean_reprojection_error() - expected) <= 1e-12 * expected


@pytest.mark.parametrize("model", ["SIMPLE_RADIAL", "OPENCV", "OPENCV_FISHEYE", "EUCM"])
def test_a_synthetic_reconstruction_of_any_model_goes_through_pycolmap(model, tmp_path):
    rec = colmap.synthetic_reconstruction(num_images=4, num_points=30, model=model, noise=0.3, seed=1)
    colmap.write_model(rec, tmp_path, format="bin")
    theirs = pycolmap.Reconstruction(str(tmp_path))
    theirs.update_point_3d_errors()  # its mean error is of the points' stored errors (ours: 0)
    assert abs(theirs.compute_mean_reprojection_error() - rec.mean_reprojection_error()) <= 1e-12 * (
        rec.mean_reprojection_error()
    )
    residuals = rec.reprojection_residuals()
    assert residuals.shape == (4 * 30, 2) and torch.isfinite(residuals).all()


def test_quaternions_are_colmap_s_rotations():
    q = torch.randn(20, 4, dtype=torch.float64, generator=torch.Generator().manual_seed(3))
    q = q / q.norm(dim=-1, keepdim=True)
    ours = colmap.quaternion_to_rotation_matrix(q)
    for qi, R in zip(q.tolist(), ours, strict=True):
        w, x, y, z = qi
        theirs = pycolmap.Rotation3d([x, y, z, w]).matrix()  # pycolmap takes (x, y, z, w)
        assert torch.allclose(R, torch.from_numpy(theirs), atol=1e-15)


def test_bad_folders_and_files_are_clear_errors(written, tmp_path):
    root, _ = written
    with pytest.raises(FileNotFoundError, match="holds no COLMAP model"):
        colmap.read_model(tmp_path)
    with pytest.raises(ValueError, match="ext must be"):
        colmap.read_model(root / "bin", ext=".json")
    with pytest.raises(ValueError, match="format must be 'bin' or 'txt'"):
        colmap.write_model(colmap.read_model(root / "bin"), tmp_path, format="json")
    cut = tmp_path / "cut"
    os.makedirs(cut)
    for name in ("cameras", "images", "points3D"):
        data = (root / "bin" / f"{name}.bin").read_bytes()
        (cut / f"{name}.bin").write_bytes(data[: len(data) - 5] if name == "points3D" else data)
    with pytest.raises(ValueError, match=r"points3D.bin is truncated at byte"):
        colmap.read_model(cut)

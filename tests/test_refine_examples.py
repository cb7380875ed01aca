"""The refinement examples run end to end on small sizes and report what they claim."""

import pathlib
import sys

import pytest
import torch

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "examples"))

import homography_refinement
import learn_through_refinement
import pose_refinement
import training_pose_loss


def test_pose_refinement_example(capsys):
    args = ["--cameras", "40", "--points", "30", "--jacrev-cameras", "8", "--threads", str(torch.get_num_threads())]
    assert pose_refinement.main(args) == 0
    out = capsys.readouterr().out
    assert "converged 40/40" in out
    assert "vmap(jacrev) Jacobians, first 8 cameras" in out
    difference = float(out.rsplit("largest solution difference ", 1)[1].split()[0])
    assert difference < 1e-10
    jacrev_ms, analytic_ms = (float(out.split(f"{side} ")[-1].split(" ms")[0]) for side in ("cameras:", "vs analytic"))
    assert jacrev_ms > 0 and analytic_ms > 0  # both sides timed, with digits enough to show it
    assert "backend: cpp (" in out or "backend: torch (" in out


def test_refined_poses_beat_the_start():
    p = pose_refinement.make_pose_problems(30, 40)
    result = pose_refinement.refine_pose(p["omega0"], p["t0"], p["X"], p["x"], loss="huber", loss_scale=3e-3)
    start_rot, _ = pose_refinement.pose_errors(p["omega0"], p["t0"], p)
    rot, trans = pose_refinement.pose_errors(result.omega, result.t, p)
    assert (rot < start_rot).all() and rot.max() < 1.0 and trans.max() < 0.1


def test_homography_example(capsys):
    args = ["--homographies", "30", "--points", "20", "--threads", str(torch.get_num_threads())]
    assert homography_refinement.main(args) == 0
    out = capsys.readouterr().out
    assert "converged 30/30" in out and "within the ball |v| <= pi: True" in out


@pytest.mark.parametrize("steps", [300])
def test_training_loss_falls(capsys, steps):
    # Tiny tensors: one thread avoids OpenMP's overhead (large on a busy 2-core machine).
    threads = torch.get_num_threads()
    try:
        assert training_pose_loss.main(["--steps", str(steps), "--batch", "64", "--threads", "1"]) == 0
    finally:
        torch.set_num_threads(threads)
    assert "lower" in capsys.readouterr().out


def test_learning_through_refinement_trains_only_with_a_gradient():
    data = learn_through_refinement.make_data(16, 30, 1 / 3, seed=0)
    test = learn_through_refinement.make_data(16, 30, 1 / 3, seed=1)
    implicit = learn_through_refinement.train("implicit", data, test, epochs=6)
    detached = learn_through_refinement.train("none", data, test, epochs=6)
    assert implicit[-1] < 0.1 * implicit[0]  # the weights learn to drop the outliers
    assert detached[-1] == detached[0]  # no gradient through the solver: nothing to learn

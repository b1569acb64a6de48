"""Pose metrics on synthetic trajectories with exact answers, plus an optional evo cross-check."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from evict3r_jax.eval.pose_metrics import (
    DegenerateAlignmentError,
    align_trajectory_sim3,
    average_pose_metrics,
    cam_to_world_from_pose_encoding,
    evaluate_trajectory,
    relative_pose_errors,
    umeyama_alignment,
)


def random_trajectory(num_poses: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    poses = np.tile(np.eye(4), (num_poses, 1, 1))
    poses[:, :3, :3] = Rotation.random(num_poses, random_state=seed).as_matrix()
    poses[:, :3, 3] = np.cumsum(rng.normal(size=(num_poses, 3)), axis=0)
    return poses


def sim3_matrix(scale: float, rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    matrix = np.eye(4)
    matrix[:3, :3], matrix[:3, 3] = scale * rotation, translation
    return matrix


def apply_sim3(scale, rotation, translation, poses):
    """Move a whole trajectory by a similarity: positions scaled, orientations rotated."""
    moved = poses.copy()
    moved[:, :3, :3] = rotation @ poses[:, :3, :3]
    moved[:, :3, 3] = scale * poses[:, :3, 3] @ rotation.T + translation
    return moved


def test_pose_encoding_is_world_to_camera():
    cam_to_world = random_trajectory(8, seed=2)
    world_to_cam = np.linalg.inv(cam_to_world)
    # scipy's xyzw quaternions scaled by 3: the model's quaternions are not unit, and need not be.
    quaternions = 3.0 * Rotation.from_matrix(world_to_cam[:, :3, :3]).as_quat()
    encoding = np.concatenate([world_to_cam[:, :3, 3], quaternions, np.ones((8, 2))], axis=-1)
    np.testing.assert_allclose(cam_to_world_from_pose_encoding(encoding), cam_to_world, atol=1e-10)


def test_umeyama_recovers_similarity_and_handles_reflection():
    rng = np.random.default_rng(4)
    source = rng.normal(size=(50, 3))
    rotation = Rotation.random(random_state=5).as_matrix()
    target = 2.5 * source @ rotation.T + np.array([1.0, -2.0, 0.5])
    scale, fitted_rotation, translation = umeyama_alignment(source, target, with_scale=True)
    assert scale == pytest.approx(2.5, rel=1e-12)
    np.testing.assert_allclose(fitted_rotation, rotation, atol=1e-12)
    np.testing.assert_allclose(translation, [1.0, -2.0, 0.5], atol=1e-12)
    # A mirrored target must still yield a proper rotation (the determinant sign fix).
    _, mirrored_rotation, _ = umeyama_alignment(source, source * np.array([1, 1, -1]), with_scale=False)
    assert np.linalg.det(mirrored_rotation) == pytest.approx(1.0)


def test_ate_and_rpe_zero_under_sim3():
    gt = random_trajectory(20, seed=6)
    estimate = apply_sim3(0.3, Rotation.random(random_state=7).as_matrix(), np.array([4.0, 5.0, -6.0]), gt)
    metrics = evaluate_trajectory(estimate, gt)
    assert metrics["ate"] < 1e-10
    assert metrics["rpe_trans"] < 1e-10
    assert metrics["rpe_rot"] < 1e-6


def rotation_drift_case(num_poses=12, step_deg=2.0):
    """GT: identity orientations on a planar circle; estimate: same positions, yaw drifting by step per frame.

    Positions match exactly, so the Sim(3) fit is the identity, and for the pair (i, i+1)
    E = [R_z(step) | R_z(-i*step) d - d] with d = p_{i+1} - p_i in the z = 0 plane: the rotation
    error is ``step`` and the translation error is ``2 |d| sin(i * step / 2)``.
    """
    angle = np.linspace(0, 1.5 * np.pi, num_poses)
    gt = np.tile(np.eye(4), (num_poses, 1, 1))
    gt[:, :3, 3] = np.stack([np.cos(angle), np.sin(angle), np.zeros(num_poses)], -1)
    estimate = gt.copy()
    estimate[:, :3, :3] = Rotation.from_euler("z", step_deg * np.arange(num_poses)[:, None], degrees=True).as_matrix()
    steps = np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=-1)
    expected_trans = 2 * steps * np.sin(np.radians(step_deg * np.arange(num_poses - 1)) / 2)
    return gt, estimate, expected_trans


def test_known_rpe_for_rotation_drift():
    gt, estimate, expected_trans = rotation_drift_case()
    translation_errors, rotation_errors = relative_pose_errors(estimate, gt)
    np.testing.assert_allclose(rotation_errors, 2.0, atol=1e-9)
    np.testing.assert_allclose(translation_errors, expected_trans, atol=1e-12)
    metrics = evaluate_trajectory(estimate, gt)
    assert metrics["ate"] < 1e-12
    assert metrics["rpe_rot"] == pytest.approx(2.0, abs=1e-9)
    assert metrics["rpe_trans"] == pytest.approx(np.sqrt(np.mean(expected_trans**2)), rel=1e-9)


def test_rpe_is_measured_on_the_sim3_aligned_estimate():
    # evo aligns the estimate in place, so RPE-trans is in GT units whatever the estimate's scale.
    gt, estimate, _ = rotation_drift_case()
    expected = evaluate_trajectory(estimate, gt)
    moved = apply_sim3(7.0, Rotation.random(random_state=8).as_matrix(), np.array([1.0, 2.0, 3.0]), estimate)
    metrics = evaluate_trajectory(moved, gt)
    for key in ("ate", "rpe_trans", "rpe_rot"):
        assert metrics[key] == pytest.approx(expected[key], abs=1e-9)


def test_known_ate_for_position_noise_after_alignment():
    gt = random_trajectory(30, seed=9)
    offsets = np.random.default_rng(10).normal(scale=0.05, size=(30, 3))
    estimate = gt.copy()
    estimate[:, :3, 3] += offsets
    aligned = align_trajectory_sim3(estimate, gt)
    residual = np.linalg.norm(aligned[:, :3, 3] - gt[:, :3, 3], axis=-1)
    assert evaluate_trajectory(estimate, gt)["ate"] == pytest.approx(np.sqrt(np.mean(residual**2)))
    # Least squares: the aligned residual is no larger than the raw perturbation.
    assert np.sqrt(np.mean(residual**2)) <= np.sqrt(np.mean(np.sum(offsets**2, -1)))


def test_degenerate_trajectory_raises():
    gt = np.tile(np.eye(4), (5, 1, 1))
    gt[:, 0, 3] = np.arange(5.0)  # a straight line
    with pytest.raises(DegenerateAlignmentError, match="Degenerate covariance rank"):
        evaluate_trajectory(gt.copy(), gt)


def test_mismatched_lengths_raise():
    gt = random_trajectory(6)
    with pytest.raises(ValueError, match="5 predicted poses but 6"):
        evaluate_trajectory(gt[:5], gt)


def test_average_is_unweighted():
    average = average_pose_metrics([{"ate": 1.0, "rpe_trans": 0.0, "rpe_rot": 2.0},
                                    {"ate": 3.0, "rpe_trans": 1.0, "rpe_rot": 4.0}])
    assert average == {"ate": 2.0, "rpe_trans": 0.5, "rpe_rot": 3.0}


@pytest.mark.optional_xcheck
def test_matches_evo():
    """Same numbers as evo's APE/RPE with CUT3R's settings (evo is GPL: only ever a test oracle)."""
    pytest.importorskip("evo")
    from evo.core import metrics, trajectory

    gt_poses = random_trajectory(25, seed=11)
    rng = np.random.default_rng(12)
    est_poses = apply_sim3(0.5, Rotation.random(random_state=13).as_matrix(), np.ones(3), gt_poses)
    est_poses[:, :3, 3] += rng.normal(scale=0.1, size=(25, 3))
    est_poses[:, :3, :3] = Rotation.from_rotvec(rng.normal(scale=0.05, size=(25, 3))).as_matrix() @ est_poses[:, :3, :3]
    stamps = np.arange(25.0)
    reference = trajectory.PoseTrajectory3D(poses_se3=list(gt_poses), timestamps=stamps)
    estimate = trajectory.PoseTrajectory3D(poses_se3=list(est_poses), timestamps=stamps)
    estimate.align(reference, correct_scale=True)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((reference, estimate))
    expected = {"ate": ape.get_statistic(metrics.StatisticsType.rmse)}
    for key, relation in (("rpe_trans", metrics.PoseRelation.translation_part),
                          ("rpe_rot", metrics.PoseRelation.rotation_angle_deg)):
        rpe = metrics.RPE(relation, delta=1, delta_unit=metrics.Unit.frames, rel_delta_tol=0.01, all_pairs=True)
        rpe.process_data((reference, estimate))
        expected[key] = rpe.get_statistic(metrics.StatisticsType.rmse)
    ours = evaluate_trajectory(est_poses, gt_poses)
    for key, value in expected.items():
        assert ours[key] == pytest.approx(value, rel=1e-7, abs=1e-10)

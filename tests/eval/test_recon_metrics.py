"""Reconstruction metrics on synthetic scenes with exact answers, plus an optional Open3D cross-check."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from evict3r_jax.eval.fake_data import camera_path, render_room
from evict3r_jax.eval.recon_metrics import (
    accuracy_completion_normal_consistency,
    average_recon_metrics,
    central_crop,
    estimate_normals,
    evaluate_reconstruction,
    icp_point_to_point,
    lower_median,
    normalise_shift_scale,
    points_in_first_camera,
    select_valid_point_pairs,
)


def plane_grid(normal, offset, spacing=0.02, size=40, seed=0):
    """(size*size, 3) points of the plane n.x = offset, on a slightly jittered grid."""
    normal = np.asarray(normal, float) / np.linalg.norm(normal)
    basis_u = np.cross(normal, [0.3, 0.5, 0.8])
    basis_u /= np.linalg.norm(basis_u)
    basis_v = np.cross(normal, basis_u)
    jitter = np.random.default_rng(seed).uniform(-0.2, 0.2, size=(size * size, 2)) * spacing
    uv = np.stack(np.meshgrid(np.arange(size), np.arange(size)), -1).reshape(-1, 2) * spacing + jitter
    return offset * normal + uv[:, :1] * basis_u + uv[:, 1:] * basis_v


def corner_scene():
    """Three orthogonal planes (a room corner): ICP has a unique rigid fit."""
    return np.concatenate([
        plane_grid([1, 0, 0], 0.0, seed=1),
        plane_grid([0, 1, 0], 0.0, seed=2),
        plane_grid([0, 0, 1], 0.0, seed=3),
    ])


def rendered_sequence(num_frames=2, size=(518, 392), keep_every=3):
    """World points and validity of a rendered room, like a reader's output at 518x392.

    Only every ``keep_every``-th pixel in each direction is valid (holes in the GT), which keeps
    the clouds small and the tests fast.
    """
    intrinsics = np.array([[400.0, 0, 259.0], [0, 400.0, 196.0], [0, 0, 1]])
    poses = camera_path(num_frames)
    points = np.stack([render_room(pose, intrinsics, *size)[1] for pose in poses])
    valid = np.zeros(points.shape[:3], dtype=bool)
    valid[:, ::keep_every, ::keep_every] = True
    return points, valid, poses


def test_lower_median_takes_the_lower_middle():
    assert lower_median(np.array([4.0, 1.0, 3.0, 2.0])) == 2.0  # np.median would give 2.5
    assert lower_median(np.array([5.0, 1.0, 3.0])) == 3.0


def test_central_crop_window_at_518x392():
    maps = np.arange(392 * 518).reshape(1, 392, 518)
    crop = central_crop(maps)
    assert crop.shape == (1, 224, 224)
    assert crop[0, 0, 0] == maps[0, 84, 147] and crop[0, -1, -1] == maps[0, 307, 370]


def test_normals_are_exact_on_planes():
    normal = np.array([0.2, -0.5, 0.8]) / np.linalg.norm([0.2, -0.5, 0.8])
    normals = estimate_normals(plane_grid(normal, 1.3), chunk_size=500)
    np.testing.assert_allclose(np.abs(normals @ normal), 1.0, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(normals, axis=-1), 1.0, atol=1e-12)


def test_normals_default_for_tiny_clouds():
    np.testing.assert_array_equal(estimate_normals(np.zeros((2, 3))), [[0, 0, 1], [0, 0, 1]])
    np.testing.assert_array_equal(estimate_normals(np.ones((5, 3))), np.tile([0.0, 0, 1], (5, 1)))


def test_nc_is_one_on_planes_and_acc_comp_zero_for_identical_clouds():
    points = np.concatenate([plane_grid([0, 0, 1], 0.0), plane_grid([0, 0, 1], 2.0, seed=4)])
    normals = estimate_normals(points)
    metrics = accuracy_completion_normal_consistency(points, points, normals, normals)
    for key in ("acc", "acc_med", "comp", "comp_med"):
        assert metrics[key] == 0.0
    for key in ("nc1", "nc1_med", "nc2", "nc2_med", "nc", "nc_med"):
        assert metrics[key] == pytest.approx(1.0, abs=1e-9)


def test_acc_and_comp_directions():
    gt = plane_grid([0, 0, 1], 0.0, spacing=0.1, size=10)
    pred = np.concatenate([gt, [[0.0, 0.0, 3.0]]])  # one stray predicted point, 3 m off the plane
    normals_gt, normals_pred = estimate_normals(gt), estimate_normals(pred)
    metrics = accuracy_completion_normal_consistency(pred, gt, normals_pred, normals_gt)
    stray_distance = np.linalg.norm(gt - [0.0, 0.0, 3.0], axis=-1).min()
    assert metrics["acc"] == pytest.approx(stray_distance / len(pred))  # only accuracy sees the stray point
    assert metrics["comp"] == 0.0  # every GT point is still covered
    assert metrics["acc_med"] == 0.0


def test_icp_recovers_a_known_rigid_motion():
    target = corner_scene()
    rotation = Rotation.from_rotvec([0.02, -0.03, 0.015]).as_matrix()
    translation = np.array([0.015, -0.01, 0.02])
    source = target @ rotation.T + translation
    result = icp_point_to_point(source, target)
    np.testing.assert_allclose(result.transformation[:3, :3], rotation.T, atol=1e-9)
    np.testing.assert_allclose(result.transformation[:3, 3], -rotation.T @ translation, atol=1e-9)
    assert result.fitness == 1.0 and result.inlier_rmse < 1e-9
    assert result.iterations < 30
    moved = source @ result.transformation[:3, :3].T + result.transformation[:3, 3]
    normals = estimate_normals(target)
    metrics = accuracy_completion_normal_consistency(moved, target, estimate_normals(moved), normals)
    assert metrics["acc"] < 1e-9 and metrics["comp"] < 1e-9


def test_icp_ignores_matches_beyond_the_threshold():
    target = corner_scene()
    result = icp_point_to_point(target + 5.0, target)  # everything is beyond 0.1 m
    np.testing.assert_array_equal(result.transformation, np.eye(4))
    assert result.fitness == 0.0 and result.iterations == 1


def test_shift_scale_normalisation_is_exact_for_scale_and_translation():
    gt, valid, _ = rendered_sequence(num_frames=2, size=(64, 48))
    pred = 0.37 * gt + np.array([0.2, -0.1, 1.5])
    pred_normalised, gt_shifted = normalise_shift_scale(pred, gt, valid)
    # The scale ratio is exact; the x/y translation is left for ICP (the shift is z only).
    np.testing.assert_allclose(pred_normalised[valid], gt_shifted[valid] + np.array([0.2, -0.1, 0.0]) / 0.37,
                               atol=1e-9)
    assert lower_median(gt_shifted[..., 2][valid]) == 0.0


def test_finite_filter_drops_whole_rows_and_keeps_pairs_aligned():
    pred = np.arange(12.0).reshape(4, 3)
    gt = pred + 100.0
    pred[1, 2] = np.nan
    gt[2, 0] = np.inf
    valid = np.array([True, True, True, False])
    kept_pred, kept_gt = select_valid_point_pairs(pred, gt, valid)
    np.testing.assert_array_equal(kept_pred, pred[[0]])
    np.testing.assert_array_equal(kept_gt, gt[[0]])


def test_full_pipeline_zero_under_sim3_of_scale_and_translation():
    gt_world, valid, poses = rendered_sequence()
    gt_first = points_in_first_camera(gt_world, poses[0])
    pred = 2.3 * gt_first + np.array([0.01, -0.015, 0.7])  # what the point head would predict, up to Sim(3)
    metrics = evaluate_reconstruction(pred, gt_world, valid, poses[0])
    assert metrics["acc"] < 1e-6 and metrics["comp"] < 1e-6
    assert metrics["acc_med"] < 1e-6 and metrics["comp_med"] < 1e-6
    assert metrics["nc"] > 1 - 1e-6 and metrics["icp_fitness"] == 1.0
    assert metrics["num_points"] == int(central_crop(valid).sum())


def test_full_pipeline_degrades_with_noise():
    gt_world, valid, poses = rendered_sequence()
    gt_first = points_in_first_camera(gt_world, poses[0])
    noisy = gt_first + np.random.default_rng(5).normal(scale=0.02, size=gt_first.shape)
    metrics = evaluate_reconstruction(noisy, gt_world, valid, poses[0])
    assert 0.005 < metrics["acc"] < 0.05 and 0.005 < metrics["comp"] < 0.05
    assert metrics["nc"] < 0.995


def test_average_is_unweighted_over_sequences():
    average = average_recon_metrics([
        {"acc": 1.0, "nc": 0.5, "icp_fitness": 1.0, "num_points": 10},
        {"acc": 3.0, "nc": 0.7, "icp_fitness": 0.5, "num_points": 1000},
    ])
    assert average == {"acc": 2.0, "nc": pytest.approx(0.6)}


@pytest.mark.optional_xcheck
def test_matches_open3d_icp_and_normals():
    o3d = pytest.importorskip("open3d")
    rng = np.random.default_rng(6)
    target = corner_scene() + rng.normal(scale=0.003, size=(4800, 3))
    rotation = Rotation.from_rotvec([0.03, 0.02, -0.02]).as_matrix()
    source = target[::2] @ rotation.T + np.array([0.02, 0.01, -0.015])
    source_cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(source))
    target_cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(target))
    expected = o3d.pipelines.registration.registration_icp(
        source_cloud, target_cloud, 0.1, np.eye(4),
        o3d.pipelines.registration.TransformationEstimationPointToPoint(),
    )
    ours = icp_point_to_point(source, target)
    np.testing.assert_allclose(ours.transformation, expected.transformation, atol=1e-6)
    assert ours.fitness == pytest.approx(expected.fitness)
    assert ours.inlier_rmse == pytest.approx(expected.inlier_rmse, rel=1e-5)
    target_cloud.estimate_normals()
    open3d_normals = np.asarray(target_cloud.normals)
    agreement = np.abs(np.sum(open3d_normals * estimate_normals(target), axis=-1))
    assert np.median(agreement) > 1 - 1e-6 and agreement.mean() > 0.999

"""Video-depth metrics on synthetic depth with exact answers, plus an optional OpenCV resize cross-check."""

import numpy as np
import pytest

from evict3r_jax.eval.depth_metrics import (
    DEPTH_PROTOCOLS,
    average_depth_metrics,
    depth_metrics,
    evaluate_depth_sequence,
    l1_scale,
    resize_bicubic,
    valid_depth_mask,
)


def smooth_depth(frames=3, height=24, width=40, seed=0):
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:height, 0:width] / 10.0
    return np.stack([2.0 + np.sin(x + phase) + 0.5 * np.cos(y) for phase in rng.uniform(0, 3, frames)])


def test_abs_rel_zero_under_pure_scale():
    gt = smooth_depth()
    metrics = evaluate_depth_sequence(gt / 3.7, gt, DEPTH_PROTOCOLS["kitti"])
    assert metrics["abs_rel"] < 1e-12
    assert metrics["rmse"] < 1e-12
    assert metrics["delta_1.25"] == 1.0
    assert metrics["scale"] == pytest.approx(3.7, rel=1e-12)
    assert metrics["valid_pixels"] == gt.size


def test_one_scale_per_sequence_not_per_frame():
    gt = smooth_depth(frames=2)
    pred = gt / np.array([2.0, 4.0])[:, None, None]  # frame-wise scales differ
    metrics = evaluate_depth_sequence(pred, gt, DEPTH_PROTOCOLS["kitti"])
    assert 2.0 <= metrics["scale"] <= 4.0
    assert metrics["abs_rel"] > 0.1


def test_l1_scale_is_robust_to_outliers():
    rng = np.random.default_rng(1)
    gt = rng.uniform(1, 10, size=2000)
    pred = gt / 2.5
    pred[:200] *= rng.uniform(1.5, 3, size=200)  # 10% outliers
    assert l1_scale(pred, gt) == pytest.approx(2.5, rel=1e-6)
    least_squares = np.sum(pred * gt) / np.sum(pred**2)
    assert abs(least_squares - 2.5) > 0.1


def test_l1_scale_runs_exactly_ten_iterations():
    # Far outliers slow the reweighting down: upstream stops after 10 steps, short of the L1 optimum.
    rng = np.random.default_rng(1)
    gt = rng.uniform(1, 10, size=2000)
    pred = gt / 2.5
    pred[:200] *= rng.uniform(3, 10, size=200)
    assert l1_scale(pred, gt, iterations=30) == pytest.approx(2.5, rel=1e-4)
    assert l1_scale(pred, gt) == pytest.approx(2.4593, abs=1e-4)


def test_l1_scale_starts_from_mean_ratio_and_clamps():
    # With a single pixel the iterations stay at the exact ratio; tiny ratios clamp at 1e-3.
    assert l1_scale(np.array([2.0]), np.array([3.0])) == pytest.approx(1.5)
    assert l1_scale(np.array([1e6]), np.array([1.0])) == 1e-3
    # Zero iterations is the mean-ratio initialisation.
    assert l1_scale(np.array([1.0, 3.0]), np.array([2.0, 2.0]), iterations=0) == pytest.approx(1.0)


def test_metric_formulas_and_clamp_order():
    pred = np.array([1.0, 2.0, 6.0, 0.0])
    gt = np.array([1.0, 1.0, 4.0, 2.0])
    metrics = depth_metrics(pred, gt)
    assert metrics["abs_rel"] == pytest.approx(np.mean([0, 1, 0.5, 1]))  # pred 0 counts before the clamp
    assert metrics["sq_rel"] == pytest.approx(np.mean([0, 1, 1, 2]))
    assert metrics["rmse"] == pytest.approx(np.sqrt(np.mean([0, 1, 4, 4])))
    # after the 1e-5 clamp: ratios 1, 2, 1.5, 2e5
    assert metrics["delta_1.25"] == pytest.approx(0.25)
    assert metrics["delta_1.25^2"] == pytest.approx(0.5)
    assert metrics["delta_1.25^3"] == pytest.approx(0.5)
    assert metrics["delta_1"] == 0.0
    expected_log = np.sqrt(np.mean(np.log([1, 2, 1.5, 1e-5 / 2]) ** 2))
    assert metrics["log_rmse"] == pytest.approx(expected_log)


def test_sintel_mask_and_post_clip():
    gt = np.full((1, 10, 10), 10.0)
    gt[0, 0, 0] = 80.0  # >= 70: masked
    gt[0, 0, 1] = 0.0  # invalid
    gt[0, 0, 2] = 69.0
    pred = gt / 2.0
    pred[0, 0, 2] = 50.0  # scaled to about 100, clipped to 70
    protocol = DEPTH_PROTOCOLS["sintel"]
    assert valid_depth_mask(gt, protocol).sum() == 98
    metrics = evaluate_depth_sequence(pred, gt, protocol)
    scale = metrics["scale"]
    assert metrics["valid_pixels"] == 98
    assert scale == pytest.approx(2.0, rel=1e-4)  # L1: one outlier barely moves it
    expected = (97 * abs(5 * scale - 10) / 10 + abs(min(50 * scale, 70.0) - 69.0) / 69.0) / 98
    assert metrics["abs_rel"] == pytest.approx(expected, rel=1e-9)
    assert metrics["abs_rel"] == pytest.approx(1 / 69 / 98, rel=1e-2)


def test_kitti_mask_uses_only_positive_gt():
    gt = smooth_depth(frames=2)
    gt[:, ::2] = -1.0  # the KITTI reader's invalid value
    gt[0, 1, 1] = 500.0  # no depth cap for KITTI
    metrics = evaluate_depth_sequence(gt * 0.5, gt, DEPTH_PROTOCOLS["kitti"])
    assert metrics["valid_pixels"] == int((gt > 0).sum())
    assert metrics["abs_rel"] < 1e-12


def test_prediction_resized_to_gt_size():
    gt = np.full((2, 36, 60), 5.0)
    pred = np.full((2, 12, 20), 1.0)  # constant maps stay constant under bicubic resampling
    metrics = evaluate_depth_sequence(pred, gt, DEPTH_PROTOCOLS["kitti"])
    assert metrics["abs_rel"] < 1e-12
    assert metrics["scale"] == pytest.approx(5.0)


def test_no_valid_pixel_gives_zeros():
    metrics = evaluate_depth_sequence(np.ones((1, 4, 4)), -np.ones((1, 4, 4)), DEPTH_PROTOCOLS["kitti"])
    assert metrics["valid_pixels"] == 0 and metrics["abs_rel"] == 0.0


def test_average_weights_by_valid_pixels():
    sequences = [
        {"abs_rel": 0.1, "delta_1.25": 0.9, "scale": 1.0, "valid_pixels": 100},
        {"abs_rel": 0.4, "delta_1.25": 0.6, "scale": 2.0, "valid_pixels": 300},
    ]
    average = average_depth_metrics(sequences)
    assert average["abs_rel"] == pytest.approx((0.1 * 100 + 0.4 * 300) / 400)
    assert average["delta_1.25"] == pytest.approx((0.9 * 100 + 0.6 * 300) / 400)
    assert average["valid_pixels"] == 400 and "scale" not in average


def test_bicubic_kernel_is_opencv_keys_a_minus_075():
    # 2x upsampling of an impulse: output pixel 2j+1 sits at fraction 0.25 past source pixel j,
    # so its weights on source pixels j-1..j+2 are Keys(a=-0.75) at offsets 1.25, 0.25, 0.75, 1.75.
    impulse = np.zeros((1, 8))
    impulse[0, 4] = 1.0
    row = resize_bicubic(impulse, (1, 16))[0]
    expected_weights = {11: -0.10546875, 9: 0.87890625, 7: 0.26171875, 5: -0.03515625}
    for column, weight in expected_weights.items():
        assert row[column] == pytest.approx(weight, abs=1e-12)
    assert resize_bicubic(impulse, (1, 8)) is not impulse
    np.testing.assert_array_equal(resize_bicubic(impulse, (1, 8)), impulse)


def test_bicubic_replicates_edges():
    # The first 2x output sample sits at -0.25: taps -2..1 clamp to 0, 0, 0, 1, so on the ramp
    # 0, 1, 2, ... only the last tap (Keys at 1.25) sees a non-zero value. Reflection would not.
    ramp = np.tile(np.arange(6.0), (4, 1))
    up = resize_bicubic(ramp, (4, 12))
    assert up[0, 0] == pytest.approx(-0.10546875, abs=1e-12)
    np.testing.assert_allclose(up, up[:1].repeat(4, 0))  # rows stay equal


@pytest.mark.optional_xcheck
def test_matches_opencv_inter_cubic():
    cv2 = pytest.importorskip("cv2")
    rng = np.random.default_rng(2)
    for source_shape, target_hw in (((210, 518), (436, 1024)), ((154, 518), (375, 1242)), ((30, 40), (13, 17))):
        image = rng.uniform(0.5, 80.0, size=source_shape).astype(np.float32)
        expected = cv2.resize(image, target_hw[::-1], interpolation=cv2.INTER_CUBIC)
        np.testing.assert_allclose(resize_bicubic(image, target_hw), expected, rtol=2e-5, atol=2e-4)

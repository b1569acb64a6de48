"""Video-depth metrics for Sintel and KITTI, as StreamVGGT's ``eval/video_depth/eval_depth.py --align scale``.

Per sequence (``tools.depth_evaluation(align_with_scale=True)``):

1. the predicted depth maps (model resolution) are resized to the ground-truth size with OpenCV's
   ``INTER_CUBIC`` (:func:`resize_bicubic`, a port of that kernel, so OpenCV is not needed);
2. pixels are masked by the ground truth only (:data:`DEPTH_PROTOCOLS`); the prediction is never masked;
3. the whole sequence gets **one** scale, fitted for L1 by reweighted iterations (:func:`l1_scale`);
4. Sintel clips the scaled prediction at 70 (``post_clip_max``);
5. metrics (:func:`depth_metrics`); Abs Rel, Sq Rel and RMSE before, Log RMSE and the deltas after
   clamping the prediction at 1e-5.

Across sequences every metric is averaged with the valid-pixel counts as weights
(:func:`average_depth_metrics`). Upstream computes in float32 (Sintel) or float64 (KITTI); this
module uses float64 throughout, which changes results only at round-off level.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class DepthProtocol:
    """Per-dataset masking and clipping of ``depth_evaluation``.

    Attributes:
        max_depth: ground-truth pixels count only when ``0 < gt < max_depth``; ``None``: only ``gt > 0``.
        post_clip_max: the scaled prediction is clipped to at most this; ``None``: no clip.
    """

    max_depth: float | None
    post_clip_max: float | None


# eval_depth.py passes max_depth=70, post_clip_max=70 for Sintel and max_depth=None for KITTI.
DEPTH_PROTOCOLS: dict[str, DepthProtocol] = {
    "sintel": DepthProtocol(max_depth=70.0, post_clip_max=70.0),
    "kitti": DepthProtocol(max_depth=None, post_clip_max=None),
}

DEPTH_METRIC_NAMES = ("abs_rel", "sq_rel", "rmse", "log_rmse",
                      "delta_1", "delta_1.25", "delta_1.25^2", "delta_1.25^3")

_CUBIC_A = -0.75  # OpenCV's INTER_CUBIC coefficient (Keys' kernel with a = -0.75, not -0.5).


def _cubic_weights(fraction: np.ndarray) -> np.ndarray:
    """(n,) fractional offsets -> (n, 4) weights for taps at floor-1 .. floor+2 (OpenCV interpolateCubic)."""
    a = _CUBIC_A
    x = fraction
    w0 = ((a * (x + 1) - 5 * a) * (x + 1) + 8 * a) * (x + 1) - 4 * a
    w1 = ((a + 2) * x - (a + 3)) * x * x + 1
    w2 = ((a + 2) * (1 - x) - (a + 3)) * (1 - x) * (1 - x) + 1
    w3 = 1.0 - w0 - w1 - w2
    return np.stack([w0, w1, w2, w3], axis=-1)


def _cubic_resize_matrix(src_size: int, dst_size: int) -> np.ndarray:
    """(dst_size, src_size) matrix of OpenCV's cubic resampling along one axis.

    Half-pixel centres (``(d + 0.5) * src/dst - 0.5``) and edge replication, which is what
    ``cv2.resize(..., INTER_CUBIC)`` does for floating-point images.
    """
    position = (np.arange(dst_size) + 0.5) * (src_size / dst_size) - 0.5
    base = np.floor(position).astype(np.int64)
    weights = _cubic_weights(position - base)
    taps = np.clip(base[:, None] + np.arange(-1, 3)[None, :], 0, src_size - 1)
    matrix = np.zeros((dst_size, src_size))
    np.add.at(matrix, (np.repeat(np.arange(dst_size), 4), taps.ravel()), weights.ravel())
    return matrix


def resize_bicubic(image: np.ndarray, size_hw: tuple[int, int]) -> np.ndarray:
    """Resize one map as ``cv2.resize(image, (W, H), interpolation=cv2.INTER_CUBIC)`` does.

    Args:
        image: (h, w) float map (a predicted depth map).
        size_hw: (H, W) target size (the ground-truth size).
    Returns:
        (H, W) float64 map; equal to the input when the sizes already match.
    """
    image = np.asarray(image, dtype=np.float64)
    height, width = size_hw
    if image.shape == (height, width):
        return image.copy()
    rows = _cubic_resize_matrix(image.shape[0], height)
    cols = _cubic_resize_matrix(image.shape[1], width)
    return rows @ image @ cols.T


def l1_scale(pred: np.ndarray, gt: np.ndarray, iterations: int = 10) -> float:
    """One scale ``s`` minimising ``sum |s * pred - gt|``, by upstream's reweighted iterations.

    Starts from ``mean(gt) / mean(pred)``, then ``iterations`` steps of
    ``w = 1 / (|s*pred - gt| + 1e-8)``, ``s = sum(w*pred*gt) / sum(w*pred^2)``, then clamps ``s`` at
    1e-3 from below. Not median scaling, not least squares, no shift.

    Args:
        pred: (N,) predicted depths at valid pixels (the whole sequence, flattened).
        gt: (N,) ground-truth depths there.
    Returns:
        The scale.
    """
    pred = np.asarray(pred, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    scale = np.mean(gt) / np.mean(pred)
    for _ in range(iterations):
        weights = 1.0 / (np.abs(scale * pred - gt) + 1e-8)
        scale = np.sum(weights * pred * gt) / np.sum(weights * pred**2)
    return float(max(scale, 1e-3))


def depth_metrics(pred: np.ndarray, gt: np.ndarray) -> dict[str, float]:
    """Standard depth metrics of aligned predictions (``tools.depth_evaluation``'s formulas).

    Abs Rel, Sq Rel and RMSE use the prediction as is; Log RMSE and the delta accuracies use it
    clamped at 1e-5 (upstream clamps between the two groups).

    Args:
        pred: (N,) aligned (and clipped) predicted depths at valid pixels.
        gt: (N,) ground-truth depths there.
    Returns:
        One value per :data:`DEPTH_METRIC_NAMES`; ``delta_t`` is the fraction of pixels with
        ``max(pred/gt, gt/pred) < t``.
    """
    pred = np.asarray(pred, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    metrics = {
        "abs_rel": float(np.mean(np.abs(pred - gt) / gt)),
        "sq_rel": float(np.mean((pred - gt) ** 2 / gt)),
        "rmse": float(np.sqrt(np.mean((pred - gt) ** 2))),
    }
    pred = np.maximum(pred, 1e-5)
    metrics["log_rmse"] = float(np.sqrt(np.mean((np.log(pred) - np.log(gt)) ** 2)))
    max_ratio = np.maximum(pred / gt, gt / pred)
    for name, threshold in (("delta_1", 1.0), ("delta_1.25", 1.25),
                            ("delta_1.25^2", 1.25**2), ("delta_1.25^3", 1.25**3)):
        metrics[name] = float(np.mean(max_ratio < threshold))
    return metrics


def valid_depth_mask(gt_depth: np.ndarray, protocol: DepthProtocol) -> np.ndarray:
    """(F, H, W) bool: ground-truth pixels that count (``gt > 0``, and ``gt < max_depth`` if set)."""
    mask = gt_depth > 0
    if protocol.max_depth is not None:
        mask &= gt_depth < protocol.max_depth
    return mask


def evaluate_depth_sequence(
    pred_depth: np.ndarray, gt_depth: np.ndarray, protocol: DepthProtocol
) -> dict[str, float]:
    """Metrics of one video (one scale for the whole sequence), as ``depth_evaluation(align_with_scale=True)``.

    Args:
        pred_depth: (F, h, w) predicted depth maps at model resolution (the depth head's output).
        gt_depth: (F, H, W) ground-truth depth; invalid pixels <= 0 (KITTI's reader writes -1).
        protocol: the dataset's entry of :data:`DEPTH_PROTOCOLS`.
    Returns:
        :func:`depth_metrics` plus "scale" and "valid_pixels" (the averaging weight). With no
        valid pixel every metric is 0, as upstream.
    """
    gt_depth = np.asarray(gt_depth, dtype=np.float64)
    if len(pred_depth) != len(gt_depth):
        raise ValueError(f"{len(pred_depth)} predicted frames but {len(gt_depth)} ground-truth frames")
    resized = np.stack([resize_bicubic(frame, gt_depth.shape[1:]) for frame in pred_depth])
    mask = valid_depth_mask(gt_depth, protocol)
    valid_pixels = int(mask.sum())
    if valid_pixels == 0:
        return {**{name: 0.0 for name in DEPTH_METRIC_NAMES}, "scale": 0.0, "valid_pixels": 0}
    pred, gt = resized[mask], gt_depth[mask]
    scale = l1_scale(pred, gt)
    aligned = scale * pred
    if protocol.post_clip_max is not None:
        aligned = np.minimum(aligned, protocol.post_clip_max)
    return {**depth_metrics(aligned, gt), "scale": scale, "valid_pixels": valid_pixels}


def average_depth_metrics(per_sequence: list[dict[str, float]]) -> dict[str, float]:
    """Average per-sequence results with valid-pixel counts as weights (``np.average(weights=...)``).

    Args:
        per_sequence: outputs of :func:`evaluate_depth_sequence`.
    Returns:
        Each metric's pixel-weighted mean, plus the total "valid_pixels"; "scale" is dropped.
    """
    weights = np.array([metrics["valid_pixels"] for metrics in per_sequence], dtype=np.float64)
    if weights.sum() == 0:
        raise ValueError("no valid ground-truth pixel in any sequence")
    keys = [key for key in per_sequence[0] if key not in ("valid_pixels", "scale")]
    averaged = {
        key: float(np.average([metrics[key] for metrics in per_sequence], weights=weights))
        for key in keys
    }
    averaged["valid_pixels"] = int(weights.sum())
    return averaged

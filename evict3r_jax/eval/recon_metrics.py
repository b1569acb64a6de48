"""3D-reconstruction metrics for 7-Scenes and NRGBD: Acc, Comp, NC, as StreamVGGT's ``eval/mv_recon/launch.py``.

Per sequence (:func:`evaluate_reconstruction`):

1. the ground-truth world points go into the first camera's frame, ``inv(c2w_0) @ X``; the
   prediction is the point head's ``world_points`` (already in that frame), taken as is;
2. ``Regr3D_t_ScaleShiftInv(norm_mode=False, gt_scale=True)``: subtract from z the (lower) median z,
   separately for GT and prediction, jointly over all frames and GT-valid pixels of the **full**
   maps; then multiply the prediction (about the shifted origin) by ``gt_radius / pred_radius``,
   where a radius is the median distance to the per-axis median centre (:func:`normalise_shift_scale`);
3. keep each frame's **central 224x224** window (:func:`central_crop`), and its GT-valid pixels;
4. rigid point-to-point ICP of prediction onto GT, threshold 0.1, 30 iterations, from identity
   (:func:`icp_point_to_point`, a port of Open3D's ``registration_icp`` loop); no Umeyama step;
5. unoriented 30-nearest-neighbour PCA normals of both clouds, after ICP (:func:`estimate_normals`);
6. Acc, Comp and NC with scipy's cKDTree (:func:`accuracy_completion_normal_consistency`).

The final table is the unweighted mean over sequences (:func:`average_recon_metrics`).
Confidence is never used upstream, and is not used here.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from evict3r_jax.eval.pose_metrics import umeyama_alignment

CROP_SIZE = 224
ICP_THRESHOLD = 0.1  # metres; upstream uses 100 only for DTU (millimetres)
ICP_MAX_ITERATIONS = 30
NORMAL_NEIGHBOURS = 30


def lower_median(values: np.ndarray) -> float:
    """Median that takes the lower middle value for an even count, like ``torch.nanmedian``.

    Args:
        values: (N,) finite values, N >= 1.
    """
    values = np.asarray(values, dtype=np.float64).ravel()
    middle = (len(values) - 1) // 2
    return float(np.partition(values, middle)[middle])


def points_in_first_camera(world_points: np.ndarray, first_cam_to_world: np.ndarray) -> np.ndarray:
    """Express world points in the first camera's frame (upstream ``Regr3D_t``'s ``inv(pose_0)``).

    Args:
        world_points: (..., 3) points in world coordinates.
        first_cam_to_world: (4, 4) pose of the sequence's first frame.
    Returns:
        (..., 3) points in first-camera coordinates.
    """
    world_to_cam = np.linalg.inv(np.asarray(first_cam_to_world, dtype=np.float64))
    return world_points @ world_to_cam[:3, :3].T + world_to_cam[:3, 3]


def _median_radius(points: np.ndarray) -> float:
    # Per-axis median centre, then the median distance to it (criterion.get_joint_pointcloud_center_scale).
    centre = np.array([lower_median(points[:, axis]) for axis in range(3)])
    return lower_median(np.linalg.norm(points - centre, axis=-1))


def normalise_shift_scale(
    pred_points: np.ndarray, gt_points: np.ndarray, valid: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Upstream's median z-shift and median-radius scale, jointly over all frames.

    The statistics use every GT-valid pixel of the full maps (not the crop). The shift is not added
    back (CUT3R adds it back to both clouds, a common rigid motion that leaves the metrics unchanged).
    Note the scale is applied about the shifted origin and the per-axis median centre is not
    rotation-equivariant: the step is exact for a prediction that differs from GT by a positive
    scale and a translation, and only approximate when it is also rotated (ICP is rigid only).

    Args:
        pred_points: (F, H, W, 3) predicted points in the first camera's frame.
        gt_points: (F, H, W, 3) ground-truth points in the first camera's frame.
        valid: (F, H, W) bool, ground-truth validity (used for both clouds).
    Returns:
        (pred_normalised, gt_shifted), both (F, H, W, 3) float64.
    """
    pred = np.array(pred_points, dtype=np.float64)
    gt = np.array(gt_points, dtype=np.float64)
    # Upstream uses nanmedian; non-finite predictions are left out of the statistics here too.
    pred_valid = valid & np.isfinite(pred).all(axis=-1)
    gt[..., 2] -= lower_median(gt[..., 2][valid])
    pred[..., 2] -= lower_median(pred[..., 2][pred_valid])
    gt_radius = _median_radius(gt[valid])
    pred_radius = np.clip(_median_radius(pred[pred_valid]), 1e-3, 1e3)
    pred *= gt_radius / pred_radius
    return pred, gt


def central_crop(maps: np.ndarray, size: int = CROP_SIZE) -> np.ndarray:
    """Central ``size`` x ``size`` window of every frame (rows 84:308, cols 147:371 at 518x392).

    Args:
        maps: (F, H, W, ...) per-frame maps.
    Returns:
        (F, size, size, ...) view.
    """
    height, width = maps.shape[1:3]
    top, left = height // 2 - size // 2, width // 2 - size // 2
    return maps[:, top : top + size, left : left + size]


def select_valid_point_pairs(
    pred_points: np.ndarray, gt_points: np.ndarray, valid: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Masked points of both clouds, dropping whole rows where either is non-finite.

    Upstream's filter is buggy (launch.py): ``mask = np.isfinite(pred)`` is (N, 3), so ``pred[mask]``
    and ``gt[mask]`` flatten to 1-D, the GT is filtered with the *prediction's* mask (the GT mask is
    computed and unused), and the later ``reshape(-1, 3)`` silently misaligns coordinates as soon as
    one value is non-finite. It is harmless when everything is finite; it is not reproduced here.

    Args:
        pred_points: (...,  3) predicted points.
        gt_points: (..., 3) ground-truth points, same pixels.
        valid: (...) bool GT validity.
    Returns:
        (pred (N, 3), gt (N, 3)) with row i of both from the same pixel.
    """
    pred = pred_points[valid].reshape(-1, 3)
    gt = gt_points[valid].reshape(-1, 3)
    finite_rows = np.isfinite(pred).all(axis=-1) & np.isfinite(gt).all(axis=-1)
    return pred[finite_rows], gt[finite_rows]


@dataclass(frozen=True)
class IcpResult:
    """Outcome of :func:`icp_point_to_point` (Open3D's ``RegistrationResult``).

    Attributes:
        transformation: (4, 4) rigid transform applied to the source.
        fitness: fraction of source points with a target neighbour within the threshold.
        inlier_rmse: RMSE of those correspondences.
        iterations: transform updates performed.
    """

    transformation: np.ndarray
    fitness: float
    inlier_rmse: float
    iterations: int


def _transform_points(points: np.ndarray, transformation: np.ndarray) -> np.ndarray:
    return points @ transformation[:3, :3].T + transformation[:3, 3]


def _correspondences(source: np.ndarray, target_tree: cKDTree, threshold: float):
    distances, target_index = target_tree.query(
        source, k=1, distance_upper_bound=threshold, workers=-1
    )
    matched = np.isfinite(distances)
    fitness = float(matched.mean()) if len(source) else 0.0
    inlier_rmse = float(np.sqrt(np.mean(distances[matched] ** 2))) if matched.any() else 0.0
    return np.flatnonzero(matched), target_index[matched], fitness, inlier_rmse


def icp_point_to_point(
    source: np.ndarray,
    target: np.ndarray,
    threshold: float = ICP_THRESHOLD,
    max_iterations: int = ICP_MAX_ITERATIONS,
    relative_fitness: float = 1e-6,
    relative_rmse: float = 1e-6,
) -> IcpResult:
    """Rigid point-to-point ICP from the identity, following Open3D's ``RegistrationICP`` loop.

    Each iteration fits a rigid (no-scale) Umeyama transform to the current nearest-neighbour
    matches within ``threshold``, applies it, re-matches, and stops once fitness and inlier RMSE
    both changed by less than their tolerances (Open3D's ``ICPConvergenceCriteria`` defaults).

    Args:
        source: (N, 3) points to move (the prediction).
        target: (M, 3) fixed points (the ground truth).
    Returns:
        An :class:`IcpResult`; apply ``transformation`` to ``source``.
    """
    target_tree = cKDTree(target)
    transformation = np.eye(4)
    moved = np.asarray(source, dtype=np.float64)
    source_index, target_index, fitness, inlier_rmse = _correspondences(moved, target_tree, threshold)
    iterations = 0
    for iterations in range(1, max_iterations + 1):
        update = np.eye(4)
        if len(source_index):
            _, rotation, translation = umeyama_alignment(
                moved[source_index], target[target_index], with_scale=False
            )
            update[:3, :3], update[:3, 3] = rotation, translation
        transformation = update @ transformation
        moved = _transform_points(moved, update)
        previous_fitness, previous_rmse = fitness, inlier_rmse
        source_index, target_index, fitness, inlier_rmse = _correspondences(
            moved, target_tree, threshold
        )
        if (abs(previous_fitness - fitness) < relative_fitness
                and abs(previous_rmse - inlier_rmse) < relative_rmse):
            break
    return IcpResult(transformation, fitness, inlier_rmse, iterations)


def estimate_normals(
    points: np.ndarray, neighbours: int = NORMAL_NEIGHBOURS, chunk_size: int = 65536
) -> np.ndarray:
    """Unoriented PCA normals as Open3D's ``estimate_normals()`` with its default KNN(30).

    The neighbourhood includes the point itself; the normal is the covariance's eigenvector of the
    smallest eigenvalue, with arbitrary sign (the metrics use ``|dot|``). Points with fewer than
    3 neighbours, or with an all-zero covariance, get (0, 0, 1), as in Open3D.

    Args:
        points: (N, 3) points.
        neighbours: neighbourhood size.
        chunk_size: points processed at once (bounds memory for millions of points).
    Returns:
        (N, 3) unit normals.
    """
    points = np.asarray(points, dtype=np.float64)
    normals = np.tile(np.array([0.0, 0.0, 1.0]), (len(points), 1))
    k = min(neighbours, len(points))
    if k < 3:
        return normals
    tree = cKDTree(points)
    for start in range(0, len(points), chunk_size):
        chunk = points[start : start + chunk_size]
        _, neighbour_index = tree.query(chunk, k=k, workers=-1)
        neighbourhood = points[neighbour_index]
        # Open3D's cumulant form, E[x x^T] - E[x] E[x]^T (and much faster than centring first).
        mean = neighbourhood.mean(axis=1)
        covariance = np.swapaxes(neighbourhood, 1, 2) @ neighbourhood / k - mean[:, :, None] * mean[:, None, :]
        _, eigenvectors = np.linalg.eigh(covariance)
        nonzero = np.abs(covariance).max(axis=(1, 2)) > 0
        normals[start : start + chunk_size][nonzero] = eigenvectors[nonzero, :, 0]
    return normals


def accuracy_completion_normal_consistency(
    pred_points: np.ndarray,
    gt_points: np.ndarray,
    pred_normals: np.ndarray,
    gt_normals: np.ndarray,
) -> dict[str, float]:
    """Acc, Comp and NC with means and medians (``eval/mv_recon/utils.py`` accuracy/completion).

    Acc: distance from each predicted point to its nearest GT point; Comp: from each GT point to its
    nearest predicted point. NC1 = |n_gt[nn(pred)] . n_pred| (accuracy direction), NC2 =
    |n_gt . n_pred[nn(gt)]|; NC = (NC1 + NC2) / 2, NC_med = (NC1_med + NC2_med) / 2. Plain
    Euclidean distances, no clipping.

    Args:
        pred_points: (N, 3) aligned prediction.
        gt_points: (M, 3) ground truth.
        pred_normals: (N, 3) unit normals of the prediction.
        gt_normals: (M, 3) unit normals of the ground truth.
    Returns:
        {"acc", "acc_med", "comp", "comp_med", "nc1", "nc1_med", "nc2", "nc2_med", "nc", "nc_med"}.
    """
    acc_distances, nearest_gt = cKDTree(gt_points).query(pred_points, workers=-1)
    comp_distances, nearest_pred = cKDTree(pred_points).query(gt_points, workers=-1)
    nc1 = np.abs(np.sum(gt_normals[nearest_gt] * pred_normals, axis=-1))
    nc2 = np.abs(np.sum(gt_normals * pred_normals[nearest_pred], axis=-1))
    metrics = {
        "acc": float(np.mean(acc_distances)),
        "acc_med": float(np.median(acc_distances)),
        "comp": float(np.mean(comp_distances)),
        "comp_med": float(np.median(comp_distances)),
        "nc1": float(np.mean(nc1)),
        "nc1_med": float(np.median(nc1)),
        "nc2": float(np.mean(nc2)),
        "nc2_med": float(np.median(nc2)),
    }
    metrics["nc"] = (metrics["nc1"] + metrics["nc2"]) / 2
    metrics["nc_med"] = (metrics["nc1_med"] + metrics["nc2_med"]) / 2
    return metrics


def evaluate_reconstruction(
    pred_points: np.ndarray,
    gt_world_points: np.ndarray,
    gt_valid: np.ndarray,
    first_cam_to_world: np.ndarray,
    icp_threshold: float = ICP_THRESHOLD,
) -> dict[str, float]:
    """Acc/Comp/NC of one sequence, the whole upstream pipeline (module docstring, steps 1-6).

    Args:
        pred_points: (F, H, W, 3) predicted ``world_points`` (first-camera frame) at the model's
            input resolution (518x392 for 7-Scenes and NRGBD).
        gt_world_points: (F, H, W, 3) ground-truth points in world coordinates, same pixels.
        gt_valid: (F, H, W) bool ground-truth validity (depth > 0 and finite points).
        first_cam_to_world: (4, 4) ground-truth pose of the first frame.
        icp_threshold: ICP correspondence distance in GT units.
    Returns:
        :func:`accuracy_completion_normal_consistency`'s metrics plus "icp_fitness" and "num_points".
    """
    if not np.any(gt_valid):
        raise ValueError("no valid ground-truth pixel in the sequence")
    gt_points = points_in_first_camera(np.asarray(gt_world_points, dtype=np.float64), first_cam_to_world)
    pred, gt = normalise_shift_scale(pred_points, gt_points, gt_valid)
    pred, gt = select_valid_point_pairs(central_crop(pred), central_crop(gt), central_crop(gt_valid))
    icp = icp_point_to_point(pred, gt, threshold=icp_threshold)
    pred = _transform_points(pred, icp.transformation)
    metrics = accuracy_completion_normal_consistency(
        pred, gt, estimate_normals(pred), estimate_normals(gt)
    )
    return {**metrics, "icp_fitness": icp.fitness, "num_points": int(len(gt))}


def average_recon_metrics(per_sequence: list[dict[str, float]]) -> dict[str, float]:
    """Unweighted mean over sequences, as upstream's ``logs_all.txt`` summary line."""
    if not per_sequence:
        raise ValueError("no sequences to average")
    keys = [key for key in per_sequence[0] if key not in ("icp_fitness", "num_points")]
    return {key: float(np.mean([metrics[key] for metrics in per_sequence])) for key in keys}

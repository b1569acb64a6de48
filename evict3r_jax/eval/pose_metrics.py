"""Camera-pose metrics for Sintel and TUM-dynamics: ATE and RPE, as evo computes them.

Upstream StreamVGGT ships no pose script for these datasets; the protocol is CUT3R's
``eval/relpose`` (``evo_utils.eval_metrics``), which calls

- ``evo.main_ape.ape(translation_part, align=True, correct_scale=True)`` -> ``stats["rmse"]``;
- ``evo.main_rpe.rpe(translation_part | rotation_angle_deg, delta=1 frame, all_pairs=True,
  align=True, correct_scale=True)`` -> ``stats["rmse"]``.

Both align the estimate to the ground truth with a Sim(3) Umeyama fit on camera positions. evo's
``align`` mutates the estimate in place, so RPE is computed on the *scaled* estimate and its
translation error is in ground-truth units. evo is GPL-3.0, so this is an independent numpy
implementation; the test suite cross-checks it against evo only when evo happens to be installed.

All poses here are camera-to-world 4x4 matrices (OpenCV axes; the axes do not matter under Sim(3)).
StreamVGGT's pose encoding is world-to-camera, see :func:`cam_to_world_from_pose_encoding`.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from evict3r_jax import geometry


class DegenerateAlignmentError(ValueError):
    """Umeyama alignment is impossible (evo: "Degenerate covariance rank").

    Upstream (CUT3R) catches this and skips the sequence; callers should do the same.
    """


def cam_to_world_from_pose_encoding(pose_encoding: np.ndarray) -> np.ndarray:
    """Camera-to-world poses from StreamVGGT's ``absT_quaR_FoV`` pose encoding.

    The encoding ``[t(3), quat_xyzw(4), fov_h, fov_w]`` decodes (``pose_encoding_to_extri_intri``)
    to a **world-to-camera** ``[R|t]``; it must be inverted before trajectory alignment. CUT3R's own
    decoder (c2w, quaternion wxyz) is a different convention and must not be used here. The model's
    quaternions are not normalised; ``geometry.quat_to_mat`` (as upstream) needs no normalisation.

    Args:
        pose_encoding: (..., 9) pose encodings; the field-of-view entries are ignored.
    Returns:
        (..., 4, 4) float64 camera-to-world poses.
    """
    world_to_cam = geometry.pose_encoding_to_extrinsic(np.asarray(pose_encoding, dtype=np.float64))
    return geometry.camera_to_world(world_to_cam)


def umeyama_alignment(
    source: np.ndarray, target: np.ndarray, with_scale: bool
) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares similarity (or rigid) transform taking ``source`` onto ``target`` (Umeyama 1991).

    Same estimator as evo's ``umeyama_alignment`` and Eigen's ``umeyama`` (used by Open3D's
    point-to-point ICP): 1/n covariances, the determinant sign fix, ``c = tr(D S) / var(source)``.

    Args:
        source: (N, 3) points.
        target: (N, 3) corresponding points.
        with_scale: fit a scale as well (Sim(3)); otherwise the scale is 1 (SE(3)).
    Returns:
        (scale, rotation (3, 3), translation (3,)) with ``target ~ scale * rotation @ source + t``.
    """
    source = np.asarray(source, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    source_mean = source.mean(axis=0)
    target_mean = target.mean(axis=0)
    source_centred = source - source_mean
    target_centred = target - target_mean
    covariance = target_centred.T @ source_centred / len(source)
    u, singular_values, vt = np.linalg.svd(covariance)
    sign_fix = np.ones(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0.0:
        sign_fix[-1] = -1.0
    rotation = (u * sign_fix) @ vt
    if with_scale:
        source_variance = np.mean(np.sum(source_centred**2, axis=-1))
        scale = float(np.sum(singular_values * sign_fix) / source_variance)
    else:
        scale = 1.0
    translation = target_mean - scale * rotation @ source_mean
    return scale, rotation, translation


def _require_alignable(source_positions: np.ndarray, target_positions: np.ndarray) -> None:
    # evo refuses when fewer than m-1 singular values of the cross-covariance exceed machine
    # epsilon (e.g. a trajectory that is a single point or a straight line segment).
    covariance = (target_positions - target_positions.mean(0)).T @ (
        source_positions - source_positions.mean(0)
    ) / len(source_positions)
    singular_values = np.linalg.svd(covariance, compute_uv=False)
    if np.count_nonzero(singular_values > np.finfo(np.float64).eps) < 2:
        raise DegenerateAlignmentError(
            "Degenerate covariance rank, Umeyama alignment is not possible"
        )


def align_trajectory_sim3(
    est_cam_to_world: np.ndarray, gt_cam_to_world: np.ndarray
) -> np.ndarray:
    """Sim(3)-align an estimated trajectory to the ground truth, as evo's ``traj.align(correct_scale=True)``.

    The fit uses positions only; positions are scaled, then every pose is left-multiplied by the
    rigid part, so orientations are rotated but never scaled.

    Args:
        est_cam_to_world: (N, 4, 4) estimated poses.
        gt_cam_to_world: (N, 4, 4) ground-truth poses, same timestamps.
    Returns:
        (N, 4, 4) aligned estimate.
    Raises:
        DegenerateAlignmentError: the positions do not determine a Sim(3).
    """
    est = np.asarray(est_cam_to_world, dtype=np.float64)
    gt = np.asarray(gt_cam_to_world, dtype=np.float64)
    if est.shape != gt.shape:
        raise ValueError(f"trajectory shapes differ: estimate {est.shape}, ground truth {gt.shape}")
    _require_alignable(est[:, :3, 3], gt[:, :3, 3])
    scale, rotation, translation = umeyama_alignment(est[:, :3, 3], gt[:, :3, 3], with_scale=True)
    aligned = est.copy()
    aligned[:, :3, :3] = rotation @ est[:, :3, :3]
    aligned[:, :3, 3] = scale * est[:, :3, 3] @ rotation.T + translation
    return aligned


def _rmse(errors: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(errors))))


def absolute_trajectory_error(
    aligned_est_cam_to_world: np.ndarray, gt_cam_to_world: np.ndarray
) -> float:
    """ATE: RMSE of camera-position errors of an already-aligned estimate (evo APE, translation_part).

    Args:
        aligned_est_cam_to_world: (N, 4, 4) estimate after :func:`align_trajectory_sim3`.
        gt_cam_to_world: (N, 4, 4) ground truth.
    Returns:
        RMSE in ground-truth units.
    """
    position_errors = aligned_est_cam_to_world[:, :3, 3] - gt_cam_to_world[:, :3, 3]
    return _rmse(np.linalg.norm(position_errors, axis=-1))


def relative_pose_errors(
    aligned_est_cam_to_world: np.ndarray, gt_cam_to_world: np.ndarray, delta: int = 1
) -> tuple[np.ndarray, np.ndarray]:
    """Per-pair relative pose errors over frame pairs (i, i+delta), as evo's RPE.

    evo's error for pair (i, j) is ``E = (Q_i^-1 Q_j)^-1 (P_i^-1 P_j)`` with Q the reference and P
    the estimate; translation error ``|t(E)|``, rotation error the angle of ``R(E)`` in degrees.
    With ``delta=1`` evo's ``all_pairs=True`` and the default pairing coincide.

    Args:
        aligned_est_cam_to_world: (N, 4, 4) estimate (aligned: evo's RPE sees the Sim(3)-scaled one).
        gt_cam_to_world: (N, 4, 4) ground truth.
        delta: frame offset of each pair.
    Returns:
        (translation_errors (N-delta,), rotation_errors_deg (N-delta,)).
    """
    est = np.asarray(aligned_est_cam_to_world, dtype=np.float64)
    gt = np.asarray(gt_cam_to_world, dtype=np.float64)
    est_relative = np.linalg.inv(est[:-delta]) @ est[delta:]
    gt_relative = np.linalg.inv(gt[:-delta]) @ gt[delta:]
    error = np.linalg.inv(gt_relative) @ est_relative
    translation_errors = np.linalg.norm(error[:, :3, 3], axis=-1)
    rotvecs = Rotation.from_matrix(error[:, :3, :3]).as_rotvec()
    rotation_errors_deg = np.degrees(np.linalg.norm(rotvecs, axis=-1))
    return translation_errors, rotation_errors_deg


def evaluate_trajectory(est_cam_to_world: np.ndarray, gt_cam_to_world: np.ndarray) -> dict[str, float]:
    """ATE, RPE-trans and RPE-rot of one sequence, as CUT3R's ``eval_metrics`` reports them.

    Poses are paired by index: upstream replaces the estimate's timestamps with the ground truth's
    when the counts match, which makes evo's association the identity. Upstream would go on with
    mismatched counts and associate meaningless timestamps; here that is an error.

    Args:
        est_cam_to_world: (N, 4, 4) predicted poses (see :func:`cam_to_world_from_pose_encoding`).
        gt_cam_to_world: (N, 4, 4) ground-truth poses.
    Returns:
        {"ate", "rpe_trans", "rpe_rot"}: RMSEs; ATE and RPE-trans in GT units, RPE-rot in degrees.
    Raises:
        DegenerateAlignmentError: alignment impossible (upstream skips such sequences).
    """
    est = np.asarray(est_cam_to_world, dtype=np.float64)
    gt = np.asarray(gt_cam_to_world, dtype=np.float64)
    if len(est) != len(gt):
        raise ValueError(f"{len(est)} predicted poses but {len(gt)} ground-truth poses")
    aligned = align_trajectory_sim3(est, gt)
    translation_errors, rotation_errors_deg = relative_pose_errors(aligned, gt, delta=1)
    return {
        "ate": absolute_trajectory_error(aligned, gt),
        "rpe_trans": _rmse(translation_errors),
        "rpe_rot": _rmse(rotation_errors_deg),
    }


def average_pose_metrics(per_sequence: list[dict[str, float]]) -> dict[str, float]:
    """Unweighted mean over sequences (upstream averages the per-sequence ``*_eval_metric.txt``)."""
    if not per_sequence:
        raise ValueError("no sequences to average")
    return {key: float(np.mean([metrics[key] for metrics in per_sequence])) for key in per_sequence[0]}

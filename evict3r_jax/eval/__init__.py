"""Evaluation of the paper's benchmarks: metrics and dataset readers as the upstream code computes them.

- :mod:`~evict3r_jax.eval.depth_metrics`: video depth (Sintel, KITTI), Abs Rel and delta < 1.25.
- :mod:`~evict3r_jax.eval.recon_metrics`: 3D reconstruction (7-Scenes, NRGBD), Acc, Comp, NC.
- :mod:`~evict3r_jax.eval.pose_metrics`: camera pose (Sintel, TUM-dynamics), ATE, RPE.
- :mod:`~evict3r_jax.eval.datasets`: readers for the on-disk layouts, sampling and input sizes.
- :mod:`~evict3r_jax.eval.fake_data`: tiny fake trees in those layouts with known ground truth.

All of it works on numpy arrays (numpy/scipy/Pillow); camera geometry (quaternions, pose inversion,
unprojection) is :mod:`evict3r_jax.geometry`'s, used through its numpy path. ``shared/reference/eval_protocol.md``
in the project's steering repo records the upstream behaviour each function follows.
"""

from evict3r_jax.eval.depth_metrics import (
    DEPTH_PROTOCOLS,
    average_depth_metrics,
    evaluate_depth_sequence,
)
from evict3r_jax.eval.pose_metrics import (
    DegenerateAlignmentError,
    average_pose_metrics,
    cam_to_world_from_pose_encoding,
    evaluate_trajectory,
)
from evict3r_jax.eval.recon_metrics import average_recon_metrics, evaluate_reconstruction

__all__ = [
    "DEPTH_PROTOCOLS",
    "DegenerateAlignmentError",
    "average_depth_metrics",
    "average_pose_metrics",
    "average_recon_metrics",
    "cam_to_world_from_pose_encoding",
    "evaluate_depth_sequence",
    "evaluate_reconstruction",
    "evaluate_trajectory",
]

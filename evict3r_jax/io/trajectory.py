"""Cameras on disk: TUM trajectories (camera-to-world) and per-frame intrinsics JSON."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from evict3r_jax.geometry import camera_to_world, mat_to_quat, quat_to_mat
from evict3r_jax.io.writers import atomic_output, read_json, write_json


def write_tum(
    path: str | os.PathLike, extrinsics: np.ndarray, timestamps: Sequence[float] | np.ndarray | None = None
) -> Path:
    """Atomically write a TUM trajectory: one line "timestamp tx ty tz qx qy qz qw" per frame.

    extrinsics: [N, 3, 4] (or [N, 4, 4]) camera-from-world; the file holds camera-to-world poses
    (the camera centre and orientation in the world), as the TUM format and evaluation tools expect.
    timestamps: [N] seconds; defaults to the frame index.
    """
    extrinsics = np.asarray(extrinsics, dtype=np.float64)[..., :3, :4].reshape(-1, 3, 4)
    if timestamps is None:
        timestamps = np.arange(len(extrinsics), dtype=np.float64)
    timestamps = np.asarray(timestamps, dtype=np.float64).reshape(-1)
    if len(timestamps) != len(extrinsics):
        raise ValueError(f"{len(timestamps)} timestamps for {len(extrinsics)} poses (writing {path})")
    cam_to_world = camera_to_world(extrinsics)
    quaternions = mat_to_quat(cam_to_world[:, :3, :3])
    quaternions /= np.linalg.norm(quaternions, axis=-1, keepdims=True)  # unit even for float32-rounded rotations
    lines = ["# timestamp tx ty tz qx qy qz qw (camera-to-world, OpenCV camera axes)"]
    for stamp, pose, quaternion in zip(timestamps, cam_to_world, quaternions):
        values = [stamp, *pose[:3, 3], *quaternion]
        lines.append(" ".join(f"{value:.9g}" for value in values))
    with atomic_output(path) as handle:
        handle.write(("\n".join(lines) + "\n").encode("ascii"))
    return Path(path)


def read_tum(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM trajectory ("timestamp tx ty tz qx qy qz qw" rows; blank and '#' lines skipped, commas
    accepted as separators; quaternions of any non-zero norm). This is also the reader of the TUM-dynamics
    ground truth (eval.datasets).

    Returns (timestamps float64 [N], camera-to-world float64 [N, 4, 4]).
    """
    rows = []
    for line_number, line in enumerate(Path(path).read_text().splitlines(), start=1):
        values = line.replace(",", " ").split()
        if not values or values[0].startswith("#"):
            continue
        if len(values) != 8:
            raise ValueError(f"{path}:{line_number}: expected 8 columns, got {len(values)} in {line!r}")
        rows.append([float(value) for value in values])
    data = np.array(rows, dtype=np.float64).reshape(-1, 8)
    poses = np.tile(np.eye(4), (len(data), 1, 1))
    poses[:, :3, :3] = quat_to_mat(data[:, 4:8])
    poses[:, :3, 3] = data[:, 1:4]
    return data[:, 0], poses


def write_intrinsics_json(
    path: str | os.PathLike,
    intrinsics: np.ndarray,
    image_size: tuple[int, int],
    names: Sequence[str] | None = None,
) -> Path:
    """Atomically write per-frame intrinsics.

    intrinsics: [N, 3, 3]; image_size: (width, height) of the model's input (the pixels they refer to);
    names: optional [N] frame labels. Layout: {"image_width", "image_height", "convention", "frames":
    [{"index", "name", "fx", "fy", "cx", "cy", "K"}]}.
    """
    intrinsics = np.asarray(intrinsics, dtype=np.float64).reshape(-1, 3, 3)
    if names is not None and len(names) != len(intrinsics):
        raise ValueError(f"{len(names)} names for {len(intrinsics)} intrinsics (writing {path})")
    frames = []
    for index, matrix in enumerate(intrinsics):
        frames.append(
            {
                "index": index,
                "name": None if names is None else str(names[index]),
                "fx": float(matrix[0, 0]),
                "fy": float(matrix[1, 1]),
                "cx": float(matrix[0, 2]),
                "cy": float(matrix[1, 2]),
                "K": matrix.tolist(),
            }
        )
    return write_json(
        path,
        {
            "image_width": int(image_size[0]),
            "image_height": int(image_size[1]),
            "convention": "pinhole; pixel (row v, column u) at (u, v); OpenCV camera axes",
            "frames": frames,
        },
    )


def read_intrinsics_json(path: str | os.PathLike) -> dict[str, Any]:
    """Returns {"intrinsics": float64 [N, 3, 3], "names": [N], "image_size": (width, height)}."""
    data = read_json(path)
    return {
        "intrinsics": np.array([frame["K"] for frame in data["frames"]], dtype=np.float64).reshape(-1, 3, 3),
        "names": [frame.get("name") for frame in data["frames"]],
        "image_size": (int(data["image_width"]), int(data["image_height"])),
    }

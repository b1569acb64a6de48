"""Point clouds: confidence filtering, merging per-frame npz files, PLY, and GLB scenes with camera frusta."""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Sequence

import numpy as np

from evict3r_jax.geometry import camera_to_world, pixel_rays, transform_points
from evict3r_jax.io.writers import atomic_output, image_to_uint8

logger = logging.getLogger(__name__)


_PLY_VERTEX_DTYPE = np.dtype(
    [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")]
)
_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "<i2", "int16": "<i2",
    "ushort": "<u2", "uint16": "<u2", "int": "<i4", "int32": "<i4", "uint": "<u4", "uint32": "<u4",
    "float": "<f4", "float32": "<f4", "double": "<f8", "float64": "<f8",
}


def write_ply(path: str | os.PathLike, points: np.ndarray, colors: np.ndarray) -> Path:
    """Atomically write a binary little-endian PLY of coloured points.

    points: [N, 3] float (stored float32); colors: [N, 3] uint8, or float in [0, 1].
    """
    points = np.asarray(points).reshape(-1, 3)
    colors = image_to_uint8(np.asarray(colors)).reshape(-1, 3)
    if len(points) != len(colors):
        raise ValueError(f"{len(points)} points but {len(colors)} colours (writing {path})")
    vertices = np.empty(len(points), dtype=_PLY_VERTEX_DTYPE)
    for axis, name in enumerate("xyz"):
        vertices[name] = points[:, axis]
    for channel, name in enumerate(("red", "green", "blue")):
        vertices[name] = colors[:, channel]
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment written by evict3r_jax\n"
        f"element vertex {len(vertices)}\n"
        "property float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    )
    with atomic_output(path) as handle:
        handle.write(header.encode("ascii"))
        handle.write(vertices.tobytes())
    return Path(path)


def read_ply(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Read a binary little-endian PLY's vertices. Returns (points float32 [N, 3], colors uint8 [N, 3]).

    Any scalar vertex properties are accepted; colours are zero when the file has none.
    """
    with open(path, "rb") as handle:
        if handle.readline().strip() != b"ply":
            raise ValueError(f"{path} is not a PLY file")
        fields: list[tuple[str, str]] = []
        count = None
        current_element = None
        while True:
            line = handle.readline()
            if not line:
                raise ValueError(f"{path}: PLY header has no end_header")
            words = line.decode("ascii").split()
            if not words or words[0] in ("comment", "obj_info"):
                continue
            if words[0] == "end_header":
                break
            if words[0] == "format" and words[1] != "binary_little_endian":
                raise ValueError(f"{path}: only binary_little_endian PLY is supported (got {words[1]})")
            if words[0] == "element":
                current_element = words[1]
                if current_element == "vertex":
                    count = int(words[2])
            if words[0] == "property" and current_element == "vertex":
                if words[1] == "list":
                    raise ValueError(f"{path}: list properties on vertices are not supported")
                if words[1] not in _PLY_TYPES:
                    raise ValueError(f"{path}: unknown PLY property type {words[1]!r}")
                fields.append((words[2], _PLY_TYPES[words[1]]))
        if count is None:
            raise ValueError(f"{path}: PLY has no vertex element")
        vertices = np.frombuffer(handle.read(np.dtype(fields).itemsize * count), dtype=np.dtype(fields), count=count)
    points = np.stack([vertices[name] for name in "xyz"], axis=-1).astype(np.float32)
    names = vertices.dtype.names
    if all(name in names for name in ("red", "green", "blue")):
        colors = np.stack([vertices[name] for name in ("red", "green", "blue")], axis=-1).astype(np.uint8)
    else:
        colors = np.zeros((count, 3), dtype=np.uint8)
    return points, colors


def confidence_mask(
    conf: np.ndarray,
    threshold: float | None = None,
    percentile: float | None = None,
) -> np.ndarray:
    """bool mask of confident values: conf >= threshold, and/or conf >= its ``percentile``-th percentile
    (percentile 50 keeps the most confident half). Non-finite confidences are never kept."""
    conf = np.asarray(conf)
    mask = np.isfinite(conf)
    if threshold is not None:
        mask &= conf >= threshold
    if percentile is not None and mask.any():
        mask &= conf >= np.percentile(conf[np.isfinite(conf)], percentile)
    return mask


def filter_points(
    points: np.ndarray,
    colors: np.ndarray,
    conf: np.ndarray,
    threshold: float | None = None,
    percentile: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Keep finite points whose confidence passes (see confidence_mask).

    points: [..., 3]; colors: [..., 3]; conf: [...]. Returns points float32 [N, 3], colors uint8 [N, 3].
    """
    points = np.asarray(points).reshape(-1, 3)
    colors = image_to_uint8(np.asarray(colors)).reshape(-1, 3)
    mask = confidence_mask(np.asarray(conf).reshape(-1), threshold, percentile)
    mask &= np.isfinite(points).all(axis=-1)
    return points[mask].astype(np.float32), colors[mask]


PERCENTILE_SAMPLE_BUDGET = 2_000_000


def _even_subsample(values: np.ndarray, at_most: int) -> np.ndarray:
    """Every k-th value so that at most ``at_most`` remain (deterministic, spread over the whole frame)."""
    step = max(1, -(-len(values) // max(at_most, 1)))
    return values[::step]


def merge_point_cloud(
    npz_paths: Sequence[str | os.PathLike],
    *,
    conf_threshold: float | None = None,
    conf_percentile: float | None = None,
    points_key: str = "world_points",
    conf_key: str = "world_points_conf",
    max_points: int | None = None,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """Merge the confident points of per-frame npz files into one cloud, reading one frame at a time.

    conf_threshold: keep conf >= this. conf_percentile: keep conf >= the global percentile over all
    frames (estimated in a first pass from an even subsample of at most PERCENTILE_SAMPLE_BUDGET values,
    so memory stays bounded on long sequences). With both, the stricter wins.
    Colours come from each npz's "image" (grey when absent).
    max_points: a seeded uniform random subset of at most this many, drawn per frame so that the full
    cloud never has to be held.
    Returns points float32 [N, 3], colors uint8 [N, 3].
    """
    threshold = conf_threshold
    frame_count = len(npz_paths)
    if conf_percentile is not None and frame_count:
        per_frame_budget = PERCENTILE_SAMPLE_BUDGET // frame_count
        samples = []
        for path in npz_paths:
            with np.load(path) as data:
                values = data[conf_key].reshape(-1)
            samples.append(_even_subsample(values[np.isfinite(values)], per_frame_budget))
        everything = np.concatenate(samples)
        if everything.size:
            percentile_threshold = float(np.percentile(everything, conf_percentile))
            threshold = percentile_threshold if threshold is None else max(threshold, percentile_threshold)
    rng = np.random.default_rng(seed)
    per_frame_cap = None if max_points is None else -(-max_points // max(frame_count, 1))
    kept_points, kept_colors = [], []
    for path in npz_paths:
        with np.load(path) as data:
            points = data[points_key]
            conf = data[conf_key]
            colors = data["image"] if "image" in data.files else np.full(points.shape, 128, dtype=np.uint8)
        frame_points, frame_colors = filter_points(points, colors, conf, threshold=threshold)
        if per_frame_cap is not None and len(frame_points) > per_frame_cap:
            chosen = np.sort(rng.choice(len(frame_points), size=per_frame_cap, replace=False))
            frame_points, frame_colors = frame_points[chosen], frame_colors[chosen]
        kept_points.append(frame_points)
        kept_colors.append(frame_colors)
    points = np.concatenate(kept_points) if kept_points else np.zeros((0, 3), np.float32)
    colors = np.concatenate(kept_colors) if kept_colors else np.zeros((0, 3), np.uint8)
    if max_points is not None and len(points) > max_points:
        chosen = np.sort(rng.choice(len(points), size=max_points, replace=False))
        points, colors = points[chosen], colors[chosen]
    logger.info(
        "merged point cloud: %d points from %d frames (confidence threshold %s)", len(points), frame_count, threshold
    )
    return points, colors


OPENCV_TO_GLTF = np.diag([1.0, -1.0, -1.0])


def camera_frustum_segments(
    extrinsic: np.ndarray, intrinsic: np.ndarray, image_size: tuple[int, int], scale: float
) -> np.ndarray:
    """Line segments of a camera's viewing pyramid in world coordinates: float64 [8, 2, 3].

    Four edges from the centre to the image corners at depth ``scale`` and the four sides of that
    image rectangle.
    """
    width, height = image_size
    corner_u = np.array([0, width - 1, width - 1, 0], dtype=np.float64)
    corner_v = np.array([0, 0, height - 1, height - 1], dtype=np.float64)
    rays = pixel_rays(np.asarray(intrinsic, dtype=np.float64), corner_u, corner_v)
    cam_to_world = camera_to_world(np.asarray(extrinsic, dtype=np.float64))
    corners = transform_points(cam_to_world, rays * scale)
    centre = cam_to_world[:3, 3]
    edges = [(centre, corner) for corner in corners]
    sides = [(corners[i], corners[(i + 1) % 4]) for i in range(4)]
    return np.array(edges + sides)


def write_glb(
    path: str | os.PathLike,
    points: np.ndarray,
    colors: np.ndarray,
    extrinsics: np.ndarray | None = None,
    intrinsics: np.ndarray | None = None,
    image_size: tuple[int, int] | None = None,
    frustum_scale: float | None = None,
) -> Path:
    """Atomically write a GLB with the point cloud and (optionally) one wireframe frustum per camera.

    points: [N, 3]; colors: [N, 3] uint8 or float in [0, 1]; extrinsics: [F, 3, 4] camera-from-world;
    intrinsics: [F, 3, 3]; image_size: (width, height). Coordinates are the OpenCV world rotated by
    OPENCV_TO_GLTF so glTF viewers show it upright. frustum_scale defaults to 5% of the cloud's extent.
    Frusta are coloured from blue (first frame) to red (last). Needs the optional package ``trimesh``.
    """
    try:
        import trimesh
    except ImportError as error:  # pragma: no cover - depends on the environment
        raise RuntimeError("writing GLB needs the optional package 'trimesh' (pip install trimesh)") from error
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    colors = image_to_uint8(np.asarray(colors)).reshape(-1, 3)
    scene = trimesh.Scene()
    if len(points):
        rgba = np.concatenate([colors, np.full((len(colors), 1), 255, np.uint8)], axis=1)
        scene.add_geometry(trimesh.PointCloud(points @ OPENCV_TO_GLTF.T, colors=rgba), geom_name="points")
    if extrinsics is not None:
        if intrinsics is None or image_size is None:
            raise ValueError("camera frusta need intrinsics and image_size")
        extrinsics = np.asarray(extrinsics).reshape(-1, 3, 4)
        intrinsics = np.asarray(intrinsics).reshape(-1, 3, 3)
        if frustum_scale is None:
            extent = float(np.ptp(points, axis=0).max()) if len(points) else 1.0
            frustum_scale = 0.05 * extent if extent > 0 else 0.1
        for index, (extrinsic, intrinsic) in enumerate(zip(extrinsics, intrinsics)):
            segments = camera_frustum_segments(extrinsic, intrinsic, image_size, frustum_scale)
            path3d = trimesh.load_path(segments @ OPENCV_TO_GLTF.T)
            fraction = index / max(len(extrinsics) - 1, 1)
            color = np.array([255 * fraction, 64, 255 * (1 - fraction), 255], dtype=np.uint8)
            path3d.colors = np.tile(color, (len(path3d.entities), 1))
            scene.add_geometry(path3d, geom_name=f"camera_{index:06d}")
    data = scene.export(file_type="glb")
    with atomic_output(path) as handle:
        handle.write(data)
    return Path(path)


def read_glb_points(path: str | os.PathLike) -> tuple[np.ndarray, int]:
    """Read back a GLB written by write_glb: (points in OpenCV world float64 [N, 3], number of cameras)."""
    import trimesh

    scene = trimesh.load(path, force="scene")
    points = np.zeros((0, 3))
    cameras = 0
    for name, geometry in scene.geometry.items():
        if isinstance(geometry, trimesh.PointCloud):
            points = np.asarray(geometry.vertices) @ OPENCV_TO_GLTF  # the rotation is its own inverse
        elif name.startswith("camera_"):
            cameras += 1
    return points, cameras

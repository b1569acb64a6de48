"""Ground-truth point tracks of a generated sequence (``evict3r_jax.scenes``): query points on frame 0, their
world points from frame 0's exact depth, projected into every frame.

    seq = scenes.random_sequence(3, 16, (112, 84))
    truth = track_truth.ground_truth_tracks(seq, track_truth.grid_queries((84, 112), 8))
    truth.tracks [S, Q, 2], truth.visible [S, Q], truth.depth [S, Q], truth.query_points [Q, 2]

Conventions are the scenes' (and the model's): extrinsics are camera-from-world [R | t] ([3, 4], OpenCV axes),
intrinsics OpenCV-style pinholes, pixel (x, y) = (column, row) with integer pixel centres (``geometry.pixel_rays``),
z-depth. A query pixel's world point lies on its ray at frame 0's depth there: inverse depth interpolated
bilinearly (exact on a plane, where inverse depth is affine in the pixel) when the four neighbouring pixels are
one surface (their depths within ``tolerance``), the nearest pixel's depth across a depth edge (so no point floats
between a foreground and a background surface). Projected into frame 0, a query lands on itself.

A point is visible in a frame when it is in front of the camera, projects inside the image (x in [0, W - 1],
y in [0, H - 1], the range the tracker samples and the tool accepts), and its projected depth exceeds that frame's
depth at the projected pixel (inverse depth interpolated bilinearly, as above) by no more than ``tolerance``
relative; otherwise something nearer hides it (occluded) or it left the view.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

DEFAULT_TOLERANCE = 0.03  # relative depth slack of the visibility test (and of "one surface" at a query)


@dataclass(frozen=True)
class Tracks:
    """Ground-truth tracks of Q query points over S frames.

    query_points: float32 [Q, 2] pixel (x, y) on frame 0; world_points: float64 [Q, 3] (world = the sequence's
    world, the first camera); tracks: float32 [S, Q, 2] projected pixels (frame 0: the queries); depth: float32
    [S, Q] projected z-depth; visible: bool [S, Q]; inside: bool [S, Q] in front of the camera and inside the image
    (visible = inside and not occluded).
    """

    query_points: np.ndarray
    world_points: np.ndarray
    tracks: np.ndarray
    depth: np.ndarray
    visible: np.ndarray
    inside: np.ndarray


def grid_queries(image_hw: tuple[int, int], n: int) -> np.ndarray:
    """float32 [n * n, 2]: an n x n grid of pixel (x, y), inset half a cell (as ``track_stream.grid_points``)."""
    from evict3r_jax import track_stream

    return track_stream.grid_points(image_hw, n)


def random_queries(rng: np.random.Generator, image_hw: tuple[int, int], n: int, margin: float = 0.0) -> np.ndarray:
    """float32 [n, 2] pixel (x, y) drawn uniformly over [margin, W - 1 - margin] x [margin, H - 1 - margin]."""
    h, w = image_hw
    x = rng.uniform(margin, w - 1 - margin, n)
    y = rng.uniform(margin, h - 1 - margin, n)
    return np.stack([x, y], -1).astype(np.float32)


def _bilinear_setup(xy: np.ndarray, hw: tuple[int, int]):
    """Corner indices (rows [N, 4], cols [N, 4]) and weights [N, 4] at pixel (x, y), clamped into the image."""
    h, w = hw
    x = np.clip(xy[:, 0], 0.0, w - 1.0)
    y = np.clip(xy[:, 1], 0.0, h - 1.0)
    x0 = np.minimum(np.floor(x), w - 2).astype(int) if w > 1 else np.zeros(len(x), int)
    y0 = np.minimum(np.floor(y), h - 2).astype(int) if h > 1 else np.zeros(len(y), int)
    fx, fy = x - x0, y - y0
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    rows = np.stack([y0, y0, y1, y1], -1)
    cols = np.stack([x0, x1, x0, x1], -1)
    weights = np.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], -1)
    return rows, cols, weights


def depth_at(depth: np.ndarray, xy: np.ndarray, tolerance: float = DEFAULT_TOLERANCE) -> np.ndarray:
    """float64 [N]: a depth map [H, W] at pixel (x, y) [N, 2] (clamped into the image): inverse depth interpolated
    bilinearly where the four neighbours are within ``tolerance`` of each other (one surface), the nearest pixel's
    depth across a depth edge."""
    h, w = depth.shape
    depth = depth.astype(np.float64)
    rows, cols, weights = _bilinear_setup(np.asarray(xy, np.float64), (h, w))
    corners = depth[rows, cols]
    smooth = corners.max(-1) <= corners.min(-1) * (1 + tolerance)
    interpolated = 1.0 / np.sum(weights / corners, -1)
    x = np.clip(np.rint(xy[:, 0]), 0, w - 1).astype(int)
    y = np.clip(np.rint(xy[:, 1]), 0, h - 1).astype(int)
    return np.where(smooth, interpolated, depth[y, x])


def project(world_points: np.ndarray, extrinsic: np.ndarray, intrinsic: np.ndarray):
    """Pixels (x, y) [N, 2] and z-depth [N] of world points [N, 3] in a camera (camera-from-world [3, 4],
    intrinsic [3, 3]); points at or behind the camera get z <= 0 and meaningless pixels."""
    extrinsic = np.asarray(extrinsic, np.float64)
    cam = world_points @ extrinsic[:3, :3].T + extrinsic[:3, 3]
    z = cam[:, 2]
    safe = np.where(np.abs(z) > 1e-9, z, 1e-9)
    k = np.asarray(intrinsic, np.float64)
    x = k[0, 0] * cam[:, 0] / safe + k[0, 1] * cam[:, 1] / safe + k[0, 2]
    y = k[1, 1] * cam[:, 1] / safe + k[1, 2]
    return np.stack([x, y], -1), z


def unproject(xy: np.ndarray, depth: np.ndarray, extrinsic: np.ndarray, intrinsic: np.ndarray) -> np.ndarray:
    """World points [N, 3] of pixels (x, y) [N, 2] at z-depths [N] in a camera (inverse of :func:`project`)."""
    k = np.asarray(intrinsic, np.float64)
    y_cam = (xy[:, 1] - k[1, 2]) / k[1, 1]
    x_cam = (xy[:, 0] - k[0, 2] - k[0, 1] * y_cam) / k[0, 0]
    cam = np.stack([x_cam, y_cam, np.ones_like(x_cam)], -1) * depth[:, None]
    extrinsic = np.asarray(extrinsic, np.float64)
    return (cam - extrinsic[:3, 3]) @ extrinsic[:3, :3]  # R^T (p - t)


@dataclass(frozen=True)
class SequenceCameras:
    """What ``ground_truth_tracks`` reads of a sequence: depths [S, H, W], extrinsics [S, 3, 4] (camera-from-world),
    intrinsics [S, 3, 3] (e.g. the example's ground_truth.npz)."""

    depths: np.ndarray
    extrinsics: np.ndarray
    intrinsics: np.ndarray


def ground_truth_tracks(seq, query_points: np.ndarray, *, tolerance: float = DEFAULT_TOLERANCE) -> Tracks:
    """Tracks of ``query_points`` [Q, 2] (pixel (x, y) of frame 0, inside the image) through a sequence with
    ``depths`` [S, H, W], ``extrinsics`` [S, 3, 4] (camera-from-world) and ``intrinsics`` [S, 3, 3]
    (a ``scenes.Sequence``, or anything with those fields)."""
    query_points = np.asarray(query_points, np.float64).reshape(-1, 2)
    depths = np.asarray(seq.depths)
    s, h, w = depths.shape
    if np.any((query_points < 0) | (query_points > np.array([w - 1, h - 1]))):
        raise ValueError(f"query points must lie inside frame 0 (x in [0, {w - 1}], y in [0, {h - 1}])")
    world = unproject(query_points, depth_at(depths[0], query_points, tolerance), seq.extrinsics[0],
                      seq.intrinsics[0])
    tracks, z_all, visible, inside = [], [], [], []
    for frame in range(s):
        xy, z = project(world, seq.extrinsics[frame], seq.intrinsics[frame])
        in_view = (z > 1e-6) & np.all(np.isfinite(xy), -1) & (xy[:, 0] >= 0) & (xy[:, 0] <= w - 1) \
            & (xy[:, 1] >= 0) & (xy[:, 1] <= h - 1)
        surface = depth_at(depths[frame], np.where(in_view[:, None], xy, 0.0), tolerance)
        tracks.append(xy)
        z_all.append(z)
        inside.append(in_view)
        visible.append(in_view & (z <= surface * (1 + tolerance)))
    tracks = np.asarray(tracks)
    tracks[0] = query_points  # exact (the round trip is within float64 rounding)
    visible = np.asarray(visible)
    inside = np.asarray(inside)
    return Tracks(query_points=query_points.astype(np.float32), world_points=world,
                  tracks=tracks.astype(np.float32), depth=np.asarray(z_all, np.float32), visible=visible,
                  inside=inside)

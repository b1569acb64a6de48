"""Camera geometry: the absT_quaR_FoV pose encoding, rotations, camera inversion, pixel rays, unprojection.

Conventions (upstream ``utils/pose_enc.py``): extrinsics are camera-from-world [R | t] (OpenCV axes: x right,
y down, z forward); quaternions are xyzw (scalar last); intrinsics put the principal point at the image centre.
These work on numpy or jax arrays (``xp`` is picked from the input).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float


def _xp(x):
    return np if isinstance(x, np.ndarray) else jnp


def quat_to_mat(q: Float[Array, "... 4"]) -> Float[Array, "... 3 3"]:
    """xyzw quaternion to rotation; a non-unit q is normalised implicitly (two_s = 2 / |q|^2), as upstream."""
    xp = _xp(q)
    i, j, k, r = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    s = 2.0 / (q * q).sum(-1)
    rows = [1 - s * (j * j + k * k), s * (i * j - k * r), s * (i * k + j * r),
            s * (i * j + k * r), 1 - s * (i * i + k * k), s * (j * k - i * r),
            s * (i * k - j * r), s * (j * k + i * r), 1 - s * (i * i + j * j)]
    return xp.stack(rows, -1).reshape(*q.shape[:-1], 3, 3)


def mat_to_quat(m: Float[Array, "... 3 3"]) -> Float[Array, "... 4"]:
    """Rotation to xyzw quaternion with w >= 0, from the best-conditioned of four candidates (as upstream)."""
    xp = _xp(m)
    m00, m01, m02 = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    m10, m11, m12 = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    m20, m21, m22 = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    trace_terms = xp.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22,
                            1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1)
    q_abs = xp.sqrt(xp.maximum(trace_terms, 0.0))
    # Row c is the quaternion (r, i, j, k) multiplied by 2 * q_abs[c].
    cand = xp.stack([
        xp.stack([q_abs[..., 0] ** 2, m21 - m12, m02 - m20, m10 - m01], -1),
        xp.stack([m21 - m12, q_abs[..., 1] ** 2, m10 + m01, m02 + m20], -1),
        xp.stack([m02 - m20, m10 + m01, q_abs[..., 2] ** 2, m12 + m21], -1),
        xp.stack([m10 - m01, m20 + m02, m21 + m12, q_abs[..., 3] ** 2], -1),
    ], -2)
    cand = cand / (2.0 * xp.maximum(q_abs, 0.1))[..., None]
    best = xp.argmax(q_abs, -1)
    rijk = xp.take_along_axis(cand, best[..., None, None], axis=-2)[..., 0, :]
    xyzw = xp.concatenate([rijk[..., 1:], rijk[..., :1]], -1)
    return xp.where(xyzw[..., 3:4] < 0, -xyzw, xyzw)


def pose_encoding_to_extrinsic(enc: Float[Array, "... 9"]) -> Float[Array, "... 3 4"]:
    """pose_enc -> camera-from-world extrinsic [..., 3, 4] (the field-of-view entries are not used)."""
    xp = _xp(enc)
    return xp.concatenate([quat_to_mat(enc[..., 3:7]), enc[..., :3, None]], -1)


def pose_encoding_to_extri_intri(enc: Float[Array, "... 9"], image_hw: tuple[int, int]):
    """pose_enc -> (camera-from-world extrinsic [..., 3, 4], intrinsic [..., 3, 3]) in pixels."""
    xp = _xp(enc)
    H, W = image_hw
    extrinsic = pose_encoding_to_extrinsic(enc)
    fy = (H / 2.0) / xp.tan(enc[..., 7] / 2.0)
    fx = (W / 2.0) / xp.tan(enc[..., 8] / 2.0)
    zero, one = xp.zeros_like(fx), xp.ones_like(fx)
    intrinsic = xp.stack([fx, zero, zero + W / 2, zero, fy, zero + H / 2, zero, zero, one], -1)
    return extrinsic, intrinsic.reshape(*enc.shape[:-1], 3, 3)


def extri_intri_to_pose_encoding(extrinsic: Float[Array, "... 3 4"], intrinsic: Float[Array, "... 3 3"],
                                 image_hw: tuple[int, int]) -> Float[Array, "... 9"]:
    xp = _xp(extrinsic)
    H, W = image_hw
    fov_h = 2 * xp.arctan((H / 2) / intrinsic[..., 1, 1])
    fov_w = 2 * xp.arctan((W / 2) / intrinsic[..., 0, 0])
    return xp.concatenate([extrinsic[..., :3, 3], mat_to_quat(extrinsic[..., :3, :3]),
                           fov_h[..., None], fov_w[..., None]], -1)


def camera_to_world(extrinsic: Float[Array, "... 3 4"]) -> Float[Array, "... 4 4"]:
    """Invert a camera-from-world [R | t] ([..., 3, 4] or [..., 4, 4]) into a 4x4 camera-to-world matrix
    (closed form [R^T | -R^T t])."""
    xp = _xp(extrinsic)
    R, t = extrinsic[..., :3, :3], extrinsic[..., :3, 3]
    Rt = xp.swapaxes(R, -1, -2)
    top = xp.concatenate([Rt, -(Rt @ t[..., None])], -1)
    bottom = xp.broadcast_to(xp.asarray([0.0, 0.0, 0.0, 1.0], dtype=top.dtype), (*top.shape[:-2], 1, 4))
    return xp.concatenate([top, bottom], -2)


def transform_points(pose: Float[Array, "r 4"], points: Float[Array, "... 3"]) -> Float[Array, "... 3"]:
    """R p + t for one rigid pose [R | t] ([3, 4] or [4, 4]) and points [..., 3]."""
    return points @ pose[:3, :3].T + pose[:3, 3]


def intrinsic_matrix(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """float64 [3, 3] pinhole intrinsics without skew."""
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def pixel_rays(intrinsic: Float[Array, "3 3"], u: Float[Array, "..."], v: Float[Array, "..."]) -> Float[Array, "... 3"]:
    """Camera-frame rays scaled to z = 1 through image points (u, v) (broadcast together), so a ray times a
    z-depth is the camera-frame point.

    Pixel convention, the one of every caller (upstream's ``depth_to_cam_coords_points``, dust3r's
    ``depthmap_to_absolute_camera_coordinates``, the example and fake-dataset renderers): the pixel in row v
    and column u has its centre at image coordinates (u, v), i.e. integer pixel centres (``np.arange`` grids).
    """
    xp = _xp(u)
    x = (u - intrinsic[0, 2]) / intrinsic[0, 0]
    y = (v - intrinsic[1, 2]) / intrinsic[1, 1]
    return xp.stack([x, y, xp.ones_like(x)], -1)


def image_rays(intrinsic: Float[Array, "3 3"], image_hw: tuple[int, int], dtype=None) -> Float[Array, "h w 3"]:
    """pixel_rays through every pixel of an image of image_hw = (H, W): [H, W, 3], in ``dtype`` (default:
    the intrinsic's)."""
    xp = _xp(intrinsic)
    dtype = intrinsic.dtype if dtype is None else dtype
    h, w = image_hw
    v, u = xp.meshgrid(xp.arange(h, dtype=dtype), xp.arange(w, dtype=dtype), indexing="ij")
    return pixel_rays(intrinsic, u, v)


def unproject_depth(depth: Float[Array, "h w"], extrinsic: Float[Array, "3 4"],
                    intrinsic: Float[Array, "3 3"]) -> Float[Array, "h w 3"]:
    """World points of a z-depth map given the camera-from-world extrinsic (integer pixel centres, see
    pixel_rays; as upstream's unprojection)."""
    camera_points = image_rays(intrinsic, depth.shape, depth.dtype) * depth[..., None]
    return transform_points(camera_to_world(extrinsic), camera_points)

"""A deterministic synthetic sequence: a textured box room seen by a smoothly moving camera.

The room is convex, so every surface point a camera sees is the first hit of its ray and nothing is
ever occluded; this makes the ground truth exact and easy to check (back-project one frame's depth,
re-project into another, and it lands on that frame's depth). Each surface has its own colours and a
mix of procedural patterns (soft checker tiles, value noise, colour gradients, stripes and coloured
discs), so frames are recognisable and textured enough for a reconstruction model.

Rendering is plain numpy ray casting against the six planes of the box: a 518x392 frame takes a few
tens of milliseconds.

Conventions (as the model's, spec B.12): extrinsics are camera-from-world [R | t] (3x4) in OpenCV axes
(x right, y down, z forward); the world frame is the first camera's frame (its extrinsic is [I | 0]),
as VGGT predicts; intrinsics have cx = W/2, cy = H/2 and pixel (row v, column u) sits at (u, v);
depth is z-depth (distance along the camera's z axis), in metres of the room.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from evict3r_jax import geometry
from evict3r_jax import io as eio

logger = logging.getLogger(__name__)

DEFAULT_SIZE = (518, 392)  # (width, height): what crop-mode preprocessing makes of any 4:3 image
ROOM_HALF_EXTENT = np.array([2.5, 1.5, 3.0])  # half of (width, height, length) in metres; y points down
HORIZONTAL_FOV_DEGREES = 70.0

# Per face: (normal axis, sign). Faces 0..5: left wall, right wall, ceiling, floor, back wall, front wall.
_FACE_AXES = np.array([0, 0, 1, 1, 2, 2])
_FACE_SIGNS = np.array([-1, 1, -1, 1, -1, 1])
# In-plane texture axes of each face (two world axes other than the normal).
_FACE_UV_AXES = np.array([[2, 1], [2, 1], [0, 2], [0, 2], [0, 1], [0, 1]])

# Two colours per face (a gradient runs between them across the face), then checker cell size (m) and
# checker contrast, stripe contrast. Values chosen so that each face has a clearly different look.
_FACE_COLOR_A = np.array(
    [[0.80, 0.30, 0.25], [0.20, 0.45, 0.80], [0.90, 0.90, 0.80], [0.55, 0.40, 0.25], [0.25, 0.65, 0.35], [0.75, 0.60, 0.20]]
)
_FACE_COLOR_B = np.array(
    [[0.95, 0.70, 0.30], [0.40, 0.80, 0.85], [0.70, 0.75, 0.90], [0.35, 0.25, 0.20], [0.70, 0.85, 0.30], [0.85, 0.35, 0.55]]
)
_FACE_CHECKER_CELL = np.array([0.6, 0.45, 0.75, 0.5, 0.4, 0.55])
_FACE_CHECKER_CONTRAST = np.array([0.25, 0.30, 0.15, 0.45, 0.30, 0.25])
_FACE_STRIPE_CONTRAST = np.array([0.15, 0.0, 0.0, 0.0, 0.12, 0.10])

# Coloured discs ("posters"): face, centre (a, b) in the face's texture axes (m), radius (m), colour.
_DISCS = [
    (0, (-1.0, -0.3), 0.35, (0.10, 0.10, 0.60)),
    (0, (1.2, 0.2), 0.25, (0.95, 0.95, 0.20)),
    (1, (0.5, -0.4), 0.40, (0.90, 0.20, 0.20)),
    (1, (-1.6, 0.3), 0.30, (0.15, 0.60, 0.15)),
    (4, (0.0, -0.2), 0.50, (0.95, 0.55, 0.10)),
    (4, (-1.6, 0.4), 0.25, (0.50, 0.10, 0.60)),
    (5, (1.0, -0.5), 0.45, (0.10, 0.50, 0.70)),
    (5, (-1.3, 0.1), 0.30, (0.95, 0.95, 0.95)),
    (3, (0.8, 1.0), 0.40, (0.20, 0.20, 0.25)),
    (2, (-0.8, -1.2), 0.35, (1.00, 1.00, 0.85)),
]


@dataclass(frozen=True)
class ExampleSequence:
    """A rendered sequence and its ground truth.

    images: float32 [N, H, W, 3] in [0, 1], quantised to multiples of 1/255 (exactly what its PNGs hold).
    depths: float32 [N, H, W] z-depth.
    intrinsics: float32 [N, 3, 3] (all equal).
    extrinsics: float32 [N, 3, 4] camera-from-world, world = first camera.
    names: N frame names (the PNG stems written by write_example).
    """

    images: np.ndarray
    depths: np.ndarray
    intrinsics: np.ndarray
    extrinsics: np.ndarray
    names: tuple[str, ...]


@dataclass(frozen=True)
class ExampleFiles:
    """What write_example wrote: the frame PNGs (in order) and the ground-truth files."""

    folder: Path
    frames: tuple[Path, ...]
    ground_truth_npz: Path
    ground_truth_json: Path
    trajectory_tum: Path


# ----------------------------------------------------------------------------------------------------
# Camera
# ----------------------------------------------------------------------------------------------------


def example_intrinsics(size: tuple[int, int] = DEFAULT_SIZE) -> np.ndarray:
    """float64 [3, 3] pinhole with the example's horizontal field of view and cx = W/2, cy = H/2."""
    width, height = size
    focal = (width / 2) / np.tan(np.radians(HORIZONTAL_FOV_DEGREES) / 2)
    return geometry.intrinsic_matrix(focal, focal, width / 2, height / 2)


def look_rotation(forward: np.ndarray) -> np.ndarray:
    """float64 [3, 3] camera-to-world rotation (columns: camera x, y, z in world axes) whose z axis is
    ``forward`` and whose y axis leans towards world +y (down), so the horizon stays level.

    x = down cross z and y = z cross x keep the frame right-handed, as OpenCV's is.
    """
    z_axis = forward / np.linalg.norm(forward)
    x_axis = np.cross(np.array([0.0, 1.0, 0.0]), z_axis)
    x_axis /= np.linalg.norm(x_axis)
    y_axis = np.cross(z_axis, x_axis)
    return np.stack([x_axis, y_axis, z_axis], axis=1)


def camera_pose_in_room(frame_index: int, degrees_per_frame: float = 7.5) -> np.ndarray:
    """float64 [4, 4] room-from-camera pose of one frame.

    The camera circles the room centre on an ellipse (one loop every 360 / degrees_per_frame frames),
    looking across the room (25 degrees off its centre), bobbing gently and tilting down by 7-21 degrees
    so that the floor, two or three walls and their corners are in view. Consecutive frames overlap a lot.
    """
    angle = np.radians(degrees_per_frame) * frame_index
    position = np.array([1.4 * np.cos(angle), -0.3 + 0.12 * np.sin(2.0 * angle), 1.8 * np.sin(angle)])
    heading = angle + np.radians(180.0 + 25.0)  # across the room, turned a little off the centre
    pitch = np.radians(14.0 + 7.0 * np.sin(3.0 * angle))  # positive looks down (y is down)
    forward = np.array([np.cos(heading) * np.cos(pitch), np.sin(pitch), np.sin(heading) * np.cos(pitch)])
    pose = np.eye(4)
    pose[:3, :3] = look_rotation(forward)
    pose[:3, 3] = position
    return pose


# ----------------------------------------------------------------------------------------------------
# Procedural texture
# ----------------------------------------------------------------------------------------------------


def _hash_to_unit(ix: np.ndarray, iy: np.ndarray, seed: int) -> np.ndarray:
    """Deterministic pseudo-random float32 in [0, 1) per integer lattice point.

    uint32 arithmetic wraps the same way on every platform, so the texture is bit-reproducible.
    """
    n = ix * np.uint32(374761393) + iy * np.uint32(668265263) + np.uint32((seed * 2246822519) & 0xFFFFFFFF)
    n = (n ^ (n >> np.uint32(13))) * np.uint32(1274126177)
    n = n ^ (n >> np.uint32(16))
    return (n >> np.uint32(8)).astype(np.float32) * np.float32(1.0 / (1 << 24))


def value_noise(a: np.ndarray, b: np.ndarray, frequency: float, seed: int) -> np.ndarray:
    """Smooth value noise in [0, 1] at ``frequency`` cycles per metre (bilinear with smoothstep)."""
    x, y = a * np.float32(frequency), b * np.float32(frequency)
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = x - x0, y - y0
    fx, fy = fx * fx * (3 - 2 * fx), fy * fy * (3 - 2 * fy)
    # int64 first so negative lattice coordinates wrap modulo 2**32 instead of being undefined.
    ix = x0.astype(np.int64).astype(np.uint32)
    iy = y0.astype(np.int64).astype(np.uint32)
    one = np.uint32(1)
    v00 = _hash_to_unit(ix, iy, seed)
    v10 = _hash_to_unit(ix + one, iy, seed)
    v01 = _hash_to_unit(ix, iy + one, seed)
    v11 = _hash_to_unit(ix + one, iy + one, seed)
    top = v00 + (v10 - v00) * fx
    bottom = v01 + (v11 - v01) * fx
    return top + (bottom - top) * fy


def fractal_noise(a: np.ndarray, b: np.ndarray, seed: int) -> np.ndarray:
    """Three octaves of value noise, in [0, 1]: large blotches plus fine grain for texture."""
    octaves = ((1.2, 0.5), (3.7, 0.3), (11.0, 0.2))
    total = np.zeros_like(a)
    for k, (frequency, weight) in enumerate(octaves):
        total += np.float32(weight) * value_noise(a, b, frequency, seed + 101 * k)
    return total


def surface_color(face: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """float32 [..., 3] colour in [0, 1] of room surface points.

    face: int [...] face index 0..5; a, b: float [...] coordinates (m) along the face's texture axes.
    """
    a = a.astype(np.float32)
    b = b.astype(np.float32)
    half = ROOM_HALF_EXTENT.astype(np.float32)[_FACE_UV_AXES[face]]  # [..., 2]
    # Gradient: 0 at one corner of the face, 1 at the opposite one.
    gradient = np.clip(0.5 + 0.25 * (a / half[..., 0] + b / half[..., 1]), 0.0, 1.0)[..., None]
    color = _FACE_COLOR_A.astype(np.float32)[face] * (1 - gradient) + _FACE_COLOR_B.astype(np.float32)[face] * gradient

    # Soft checker (tanh of a product of sines) so that edges do not alias into jaggies when far away.
    cell = _FACE_CHECKER_CELL.astype(np.float32)[face]
    checker = np.tanh(4.0 * np.sin(np.float32(np.pi) * a / cell) * np.sin(np.float32(np.pi) * b / cell))
    stripes = np.sin(np.float32(2 * np.pi / 0.23) * (a + 0.5 * b))
    shade = 1.0 + _FACE_CHECKER_CONTRAST.astype(np.float32)[face] * checker
    shade += _FACE_STRIPE_CONTRAST.astype(np.float32)[face] * stripes

    # Shifting each face's coordinates by a large per-face offset gives it its own patch of noise.
    offset = np.float32(97.0) * face.astype(np.float32)
    noise = fractal_noise(a + offset, b - offset, seed=17)
    color *= (shade * (0.7 + 0.6 * noise))[..., None]

    for disc_face, (centre_a, centre_b), radius, disc_color in _DISCS:
        # Cheap bounding-square test first: most pixels are far from any disc.
        near = (face == disc_face) & (np.abs(a - centre_a) < radius + 0.07) & (np.abs(b - centre_b) < radius + 0.07)
        if not near.any():
            continue
        rows = np.nonzero(near)
        distance = np.hypot(a[rows] - centre_a, b[rows] - centre_b)
        inside = distance < radius
        # A dark ring around each disc makes its outline a sharp, well-localised feature.
        ring = np.abs(distance - radius - 0.04) < 0.025
        patch = color[rows]
        patch[inside] = np.asarray(disc_color, np.float32) * (0.85 + 0.3 * noise[rows][inside])[..., None]
        patch[ring] = 0.05
        color[rows] = patch
    return np.clip(color, 0.0, 1.0)


# ----------------------------------------------------------------------------------------------------
# Ray casting
# ----------------------------------------------------------------------------------------------------


def render_view(
    room_from_camera: np.ndarray, intrinsic: np.ndarray, size: tuple[int, int], rays_camera: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Ray-cast the room from one camera.

    room_from_camera: [4, 4] pose (camera inside the room); intrinsic: [3, 3]; size: (width, height);
    rays_camera: optional precomputed geometry.image_rays(intrinsic, (H, W)) (z = 1, so the ray parameter at
    a hit is the z-depth itself), shared by all frames.
    Returns (image float32 [H, W, 3] in [0, 1], z-depth float64 [H, W]).
    """
    if rays_camera is None:
        rays_camera = geometry.image_rays(np.asarray(intrinsic, dtype=np.float64), size[::-1])
    rays = rays_camera @ room_from_camera[:3, :3].T  # [H, W, 3] in room axes, still z-depth scaled
    origin = room_from_camera[:3, 3]
    # Inside a box, a ray leaves through the plane it heads towards on each axis; the nearest one wins.
    # copysign picks that plane; a zero component gives +inf (the plane is never reached).
    with np.errstate(divide="ignore", invalid="ignore"):
        reach = [(np.copysign(ROOM_HALF_EXTENT[i], rays[..., i]) - origin[i]) / rays[..., i] for i in range(3)]
    nearest_yz = np.minimum(reach[1], reach[2])
    depth = np.minimum(reach[0], nearest_yz)
    axis = np.where(reach[0] <= nearest_yz, 0, np.where(reach[1] <= reach[2], 1, 2))
    hit_x, hit_y, hit_z = (origin[i] + rays[..., i] * depth for i in range(3))
    heading_positive = np.where(axis == 0, rays[..., 0], np.where(axis == 1, rays[..., 1], rays[..., 2])) > 0
    face = 2 * axis + heading_positive
    # Texture axes per _FACE_UV_AXES: x walls use (z, y), floor/ceiling (x, z), z walls (x, y).
    a = np.where(axis == 0, hit_z, hit_x)
    b = np.where(axis == 1, hit_z, hit_y)
    return surface_color(face, a, b), depth


def make_example(
    n_frames: int = 16,
    size: tuple[int, int] = DEFAULT_SIZE,
    *,
    degrees_per_frame: float = 7.5,
) -> ExampleSequence:
    """Render the example sequence (deterministic: same arguments, same bytes).

    n_frames: number of frames (the camera path repeats every 360 / degrees_per_frame frames);
    size: (width, height); keep both multiples of 14 (the default is 518x392) so that crop-mode
    preprocessing leaves the frames, and hence the ground truth, untouched.
    """
    if n_frames < 1:
        raise ValueError(f"n_frames must be >= 1 (got {n_frames})")
    width, height = int(size[0]), int(size[1])
    intrinsic = example_intrinsics((width, height))
    room_poses = [camera_pose_in_room(index, degrees_per_frame) for index in range(n_frames)]
    # Express everything in the first camera's frame: world_from_room = inverse(room_from_camera_0).
    world_from_room = np.linalg.inv(room_poses[0])
    rays_camera = geometry.image_rays(intrinsic, (height, width))
    images, depths, extrinsics = [], [], []
    for room_from_camera in room_poses:
        image, depth = render_view(room_from_camera, intrinsic, (width, height), rays_camera)
        images.append(np.rint(image * 255.0) / 255.0)  # what a PNG round trip gives back
        depths.append(depth)
        camera_from_world = np.linalg.inv(world_from_room @ room_from_camera)
        extrinsics.append(camera_from_world[:3, :4])
    logger.debug("rendered %d example frames at %dx%d", n_frames, width, height)
    return ExampleSequence(
        images=np.asarray(images, dtype=np.float32),
        depths=np.asarray(depths, dtype=np.float32),
        intrinsics=np.tile(intrinsic.astype(np.float32), (n_frames, 1, 1)),
        extrinsics=np.asarray(extrinsics, dtype=np.float32),
        names=tuple(frame_name(index) for index in range(n_frames)),
    )


def frame_name(index: int) -> str:
    return f"frame_{index:04d}"


# ----------------------------------------------------------------------------------------------------
# Writing to a folder
# ----------------------------------------------------------------------------------------------------

GROUND_TRUTH_NPZ = "ground_truth.npz"
GROUND_TRUTH_JSON = "ground_truth.json"
GROUND_TRUTH_TUM = "ground_truth_trajectory.txt"


def write_example(
    folder: str | os.PathLike,
    n_frames: int = 16,
    size: tuple[int, int] = DEFAULT_SIZE,
    *,
    degrees_per_frame: float = 7.5,
) -> ExampleFiles:
    """Render the example and write it as a user folder would look, plus its ground truth.

    Writes frame_0000.png, ... (the only images, so ``list_frames(folder)`` finds exactly the frames),
    ground_truth.npz (depth [N, H, W], extrinsic [N, 3, 4], intrinsic [N, 3, 3], names [N]),
    ground_truth.json (the same cameras, sizes and conventions, human-readable) and
    ground_truth_trajectory.txt (TUM, camera-to-world).
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    sequence = make_example(n_frames, size, degrees_per_frame=degrees_per_frame)
    frames = tuple(
        eio.write_png(folder / f"{name}.png", image) for name, image in zip(sequence.names, sequence.images)
    )
    npz_path = folder / GROUND_TRUTH_NPZ
    with eio.atomic_output(npz_path) as handle:
        # Uncompressed: float depth barely compresses and zlib would double the time to write the example.
        np.savez(
            handle,
            depth=sequence.depths,
            extrinsic=sequence.extrinsics,
            intrinsic=sequence.intrinsics,
            names=np.array(sequence.names),
        )
    height, width = sequence.depths.shape[1:]
    json_path = eio.write_json(
        folder / GROUND_TRUTH_JSON,
        {
            "generator": "evict3r_jax.example",
            "n_frames": n_frames,
            "image_width": width,
            "image_height": height,
            "degrees_per_frame": degrees_per_frame,
            "conventions": {
                "extrinsic": "camera-from-world [R|t] 3x4, OpenCV axes (x right, y down, z forward)",
                "world": "the first camera's frame",
                "depth": "z-depth along the camera's z axis, metres",
                "intrinsic": "pixel (row v, column u) at (u, v); cx = W/2, cy = H/2",
            },
            "frames": [
                {"name": name, "intrinsic": intrinsic, "extrinsic": extrinsic}
                for name, intrinsic, extrinsic in zip(sequence.names, sequence.intrinsics, sequence.extrinsics)
            ],
        },
    )
    tum_path = eio.write_tum(folder / GROUND_TRUTH_TUM, sequence.extrinsics)
    logger.info("wrote the %d-frame example (%dx%d) to %s", n_frames, width, height, folder)
    return ExampleFiles(folder, frames, npz_path, json_path, tum_path)


def read_example_ground_truth(folder: str | os.PathLike) -> dict[str, np.ndarray]:
    """The arrays of ground_truth.npz: depth [N, H, W], extrinsic [N, 3, 4], intrinsic [N, 3, 3], names [N]."""
    return eio.read_frame_npz(Path(folder) / GROUND_TRUTH_NPZ)

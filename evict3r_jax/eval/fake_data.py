"""Tiny fake dataset trees, in each benchmark's on-disk layout, with exactly known ground truth.

Every sequence views the inside of an axis-aligned box room (:data:`ROOM_MIN`, :data:`ROOM_MAX`)
from a short, non-collinear camera path. Depth is ray-cast analytically, images carry a
checkerboard texture of the world position, so a reader's output can be checked against the
geometry (every ground-truth point must lie on a wall). Used by the tests and by the end-to-end
evaluation demo::

    python -c "from evict3r_jax.eval.fake_data import write_fake_datasets; write_fake_datasets('/tmp/fake_eval')"

then ``/tmp/fake_eval/{7scenes,neural_rgbd,sintel,kitti,tum}`` read like the real datasets.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image
from scipy.spatial.transform import Rotation

from evict3r_jax import geometry
from evict3r_jax.eval.datasets import (
    DATASET_DIRS,
    KITTI_SUBDIR,
    NRGBD_INTRINSICS,
    SEVEN_SCENES_INTRINSICS,
    SINTEL_POSE_SEQUENCES,
    SINTEL_TAG,
)

ROOM_MIN = np.array([-2.0, -1.5, -1.0])  # OpenCV world axes: y points down, the cameras look along +z
ROOM_MAX = np.array([2.0, 1.2, 5.0])
RECON_IMAGE_SIZE = (640, 480)  # fixed by the 7-Scenes/NRGBD intrinsics (principal point 320, 240)


@dataclass(frozen=True, eq=False)
class FakeSequence:
    """Ground truth of one generated sequence, before any file quantisation.

    Attributes:
        name: sequence name as the reader reports it.
        cam_to_world: (F, 4, 4) OpenCV camera-to-world poses.
        intrinsics: (3, 3) pinhole intrinsics.
        depth: (F, H, W) float64 rendered depth (z in the camera frame) in metres.
        image_files: (F,) written image paths.
    """

    name: str
    cam_to_world: np.ndarray
    intrinsics: np.ndarray
    depth: np.ndarray
    image_files: tuple[Path, ...]


def camera_path(num_frames: int, phase: float = 0.0) -> np.ndarray:
    """(F, 4, 4) camera-to-world poses inside the room: a small arc with yaw and pitch sweeps."""
    angle = np.linspace(0.0, 1.0, num_frames) * np.pi + phase
    poses = np.tile(np.eye(4), (num_frames, 1, 1))
    poses[:, :3, 3] = np.stack([0.4 * np.sin(angle), 0.1 * np.cos(angle), 0.3 * np.cos(angle) - 0.2], -1)
    yaw_pitch_deg = np.stack([8.0 * np.sin(angle + 0.5), 4.0 * np.cos(angle)], -1)
    poses[:, :3, :3] = Rotation.from_euler("YX", yaw_pitch_deg, degrees=True).as_matrix()
    return poses


def render_room(cam_to_world: np.ndarray, intrinsics: np.ndarray, width: int, height: int):
    """Ray-cast the room from one camera.

    Args:
        cam_to_world: (4, 4) pose; the camera centre must be inside the room.
        intrinsics: (3, 3) intrinsics, pixel centres at integer coordinates.
    Returns:
        (depth (H, W) float64 camera-frame z, world_points (H, W, 3) float64 hit points).
    """
    rays_camera = geometry.image_rays(np.asarray(intrinsics, dtype=np.float64), (height, width))
    rays_world = rays_camera @ cam_to_world[:3, :3].T
    centre = cam_to_world[:3, 3]
    with np.errstate(divide="ignore"):
        bound = np.where(rays_world > 0, ROOM_MAX, ROOM_MIN)
        exit_distance = np.where(rays_world != 0, (bound - centre) / rays_world, np.inf).min(axis=-1)
    # The camera-frame ray has z = 1, so the ray parameter at the exit is the depth.
    return exit_distance, centre + exit_distance[..., None] * rays_world


def room_texture(world_points: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 colours: a 25 cm checkerboard over a smooth position gradient."""
    checker = np.floor(world_points * 4.0).astype(np.int64).sum(axis=-1) % 2
    gradient = (world_points - ROOM_MIN) / (ROOM_MAX - ROOM_MIN)
    colour = 0.35 + 0.4 * gradient + 0.25 * checker[..., None]
    return (np.clip(colour, 0.0, 1.0) * 255).round().astype(np.uint8)


def _intrinsics_for(width: int, height: int, focal_factor: float = 0.9) -> np.ndarray:
    focal = focal_factor * width
    return geometry.intrinsic_matrix(focal, focal, width / 2.0, height / 2.0)


def _render_sequence(poses: np.ndarray, intrinsics: np.ndarray, size: tuple[int, int]):
    renders = [render_room(pose, intrinsics, *size) for pose in poses]
    depth = np.stack([depth for depth, _ in renders])
    colours = [room_texture(points) for _, points in renders]
    return depth, colours


def _write_png(path: Path, array: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(array).save(path, compress_level=1)  # fast; the trees are throwaway


def _millimetres(depth: np.ndarray) -> np.ndarray:
    return np.clip(np.round(depth * 1000.0), 0, 65535).astype(np.uint16)


def write_sintel_depth(path: Path, depth: np.ndarray) -> None:
    """Write a Sintel ``.dpt`` file: float32 tag, int32 width and height, float32 row-major depth."""
    path.parent.mkdir(parents=True, exist_ok=True)
    height, width = depth.shape
    with open(path, "wb") as file:
        np.array([SINTEL_TAG], "<f4").tofile(file)
        np.array([width, height], "<i4").tofile(file)
        depth.astype("<f4").tofile(file)


def write_sintel_camera(path: Path, intrinsics: np.ndarray, world_to_cam: np.ndarray) -> None:
    """Write a Sintel ``.cam`` file: float32 tag, float64 3x3 intrinsics, float64 3x4 world-to-camera."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as file:
        np.array([SINTEL_TAG], "<f4").tofile(file)
        np.asarray(intrinsics, "<f8").tofile(file)
        np.asarray(world_to_cam[:3, :4], "<f8").tofile(file)


def write_fake_7scenes(root: Path, num_frames: int = 5) -> dict[str, FakeSequence]:
    """``<root>/<scene>/{TestSplit.txt,TrainSplit.txt}`` and ``seq-XX/frame-XXXXXX.*`` at 640x480.

    Scenes: chess (test seq-03) and stairs (test seq-01, seq-04). Depth is ``depth.proj.png`` in mm
    with one 65535 pixel per frame (dropped by the reader, as the raw Kinect sentinel).
    """
    root = Path(root)
    splits = {"chess": ([1], [3]), "stairs": ([2], [1, 4])}
    intrinsics = geometry.intrinsic_matrix(*SEVEN_SCENES_INTRINSICS)
    sequences = {}
    for scene_index, (scene, (train, test)) in enumerate(splits.items()):
        (root / scene).mkdir(parents=True, exist_ok=True)
        (root / scene / "TrainSplit.txt").write_text("".join(f"sequence{i}\n" for i in train))
        (root / scene / "TestSplit.txt").write_text("".join(f"sequence{i}\n" for i in test))
        for seq_index, seq in enumerate(test):
            name = f"{scene}/seq-{seq:02d}"
            poses = camera_path(num_frames, phase=0.7 * scene_index + 0.3 * seq_index)
            depth, colours = _render_sequence(poses, intrinsics, RECON_IMAGE_SIZE)
            files = []
            for frame, (pose, frame_depth, colour) in enumerate(zip(poses, depth, colours)):
                stem = root / name / f"frame-{frame:06d}"
                raw = _millimetres(frame_depth)
                raw[0, 0] = 65535
                _write_png(Path(f"{stem}.color.png"), colour)
                _write_png(Path(f"{stem}.depth.proj.png"), raw)
                np.savetxt(f"{stem}.pose.txt", pose, fmt="%.9f")
                files.append(Path(f"{stem}.color.png"))
            sequences[name] = FakeSequence(name, poses, intrinsics, depth, tuple(files))
    return sequences


def write_fake_nrgbd(root: Path, num_frames: int = 6) -> dict[str, FakeSequence]:
    """``<root>/<scene>/{images/img<i>.png,depth/depth<i>.png,poses.txt}`` at 640x480.

    Poses are written in OpenGL axes (4 lines each), as the dataset ships them.
    """
    root = Path(root)
    intrinsics = geometry.intrinsic_matrix(*NRGBD_INTRINSICS)
    sequences = {}
    for scene_index, scene in enumerate(("kitchen", "whiteroom")):
        poses = camera_path(num_frames, phase=1.1 * scene_index)
        depth, colours = _render_sequence(poses, intrinsics, RECON_IMAGE_SIZE)
        files = []
        for frame, (frame_depth, colour) in enumerate(zip(depth, colours)):
            _write_png(root / scene / "images" / f"img{frame}.png", colour)
            _write_png(root / scene / "depth" / f"depth{frame}.png", _millimetres(frame_depth))
            files.append(root / scene / "images" / f"img{frame}.png")
        opengl = poses.copy()
        opengl[:, :, 1:3] *= -1.0
        (root / scene / "poses.txt").write_text(
            "".join(" ".join(f"{value:.9f}" for value in row) + "\n" for pose in opengl for row in pose)
        )
        sequences[scene] = FakeSequence(scene, poses, intrinsics, depth, tuple(files))
    return sequences


def write_fake_sintel(root: Path, num_frames: int = 3, size: tuple[int, int] = (96, 41)) -> dict[str, FakeSequence]:
    """``<root>/training/{final,depth,camdata_left}/<seq>/frame_XXXX.*`` for the 14 pose sequences
    plus one depth-only sequence (bamboo_1), frames numbered from 1 like Sintel."""
    root = Path(root) / "training"
    intrinsics = _intrinsics_for(*size)
    sequences = {}
    for index, name in enumerate((*SINTEL_POSE_SEQUENCES, "bamboo_1")):
        poses = camera_path(num_frames, phase=0.2 * index)
        depth, colours = _render_sequence(poses, intrinsics, size)
        files = []
        for frame, (pose, frame_depth, colour) in enumerate(zip(poses, depth, colours), start=1):
            stem = f"frame_{frame:04d}"
            _write_png(root / "final" / name / f"{stem}.png", colour)
            write_sintel_depth(root / "depth" / name / f"{stem}.dpt", frame_depth)
            write_sintel_camera(root / "camdata_left" / name / f"{stem}.cam", intrinsics, np.linalg.inv(pose))
            files.append(root / "final" / name / f"{stem}.png")
        sequences[name] = FakeSequence(name, poses, intrinsics, depth, tuple(files))
    return sequences


def write_fake_kitti(root: Path, num_frames: int = 4, size: tuple[int, int] = (128, 39)) -> dict[str, FakeSequence]:
    """``<root>/depth_selection/val_selection_cropped/{image_gathered,groundtruth_depth_gathered}/
    <drive>_sync_02/XXXXXXXXXX.png``, frames numbered from 5; sparse GT (about a third of the
    pixels, the rest 0) as uint16 depth * 256. ``FakeSequence.depth`` holds the dense depth."""
    base = Path(root) / KITTI_SUBDIR
    intrinsics = _intrinsics_for(*size, focal_factor=0.6)
    rng = np.random.default_rng(0)
    sequences = {}
    for index, drive in enumerate(("2011_09_26_drive_0002_sync_02", "2011_09_26_drive_0005_sync_02")):
        poses = camera_path(num_frames, phase=0.5 * index)
        depth, colours = _render_sequence(poses, intrinsics, size)
        files = []
        for frame, (frame_depth, colour) in enumerate(zip(depth, colours), start=5):
            raw = np.clip(np.round(frame_depth * 256.0), 0, 65535).astype(np.uint16)
            raw[rng.random(raw.shape) > 0.35] = 0
            _write_png(base / "image_gathered" / drive / f"{frame:010d}.png", colour)
            _write_png(base / "groundtruth_depth_gathered" / drive / f"{frame:010d}.png", raw)
            files.append(base / "image_gathered" / drive / f"{frame:010d}.png")
        sequences[drive] = FakeSequence(drive, poses, intrinsics, depth, tuple(files))
    return sequences


def write_fake_tum(root: Path, num_frames: int = 6, size: tuple[int, int] = (64, 48)) -> dict[str, FakeSequence]:
    """``<root>/<seq>/rgb_90/<timestamp>.png`` and ``groundtruth_90.txt`` ("t tx ty tz qx qy qz qw"),
    image timestamps a few ms off the pose timestamps, as after TUM's association."""
    root = Path(root)
    intrinsics = _intrinsics_for(*size, focal_factor=0.8)
    sequences = {}
    for index, name in enumerate(("rgbd_dataset_freiburg3_sitting_static", "rgbd_dataset_freiburg3_walking_xyz")):
        poses = camera_path(num_frames, phase=0.9 * index)
        depth, colours = _render_sequence(poses, intrinsics, size)
        pose_times = 1341845820.0 + 0.1 * np.arange(num_frames)
        files = []
        for time, colour in zip(pose_times, colours):
            files.append(root / name / "rgb_90" / f"{time + 0.004:.6f}.png")
            _write_png(files[-1], colour)
        quaternions = Rotation.from_matrix(poses[:, :3, :3]).as_quat()  # x, y, z, w
        rows = np.column_stack([pose_times, poses[:, :3, 3], quaternions])
        (root / name / "groundtruth_90.txt").write_text(
            "".join(" ".join(f"{value:.9f}" for value in row) + "\n" for row in rows)
        )
        sequences[name] = FakeSequence(name, poses, intrinsics, depth, tuple(files))
    return sequences


def write_fake_datasets(data_root: Path) -> dict[str, dict[str, FakeSequence]]:
    """All five fake trees under ``data_root/<DATASET_DIRS[name]>``.

    Returns:
        {dataset: {sequence name: FakeSequence}} for "7scenes", "nrgbd", "sintel", "kitti", "tum".
    """
    data_root = Path(data_root)
    writers = {
        "7scenes": write_fake_7scenes,
        "nrgbd": write_fake_nrgbd,
        "sintel": write_fake_sintel,
        "kitti": write_fake_kitti,
        "tum": write_fake_tum,
    }
    return {name: write(data_root / DATASET_DIRS[name]) for name, write in writers.items()}

"""Readers for the evaluation datasets, in the layouts the upstream preprocessing leaves on disk.

Layouts under each dataset's root (folder names in :data:`DATASET_DIRS`), and their readers:

- 7-Scenes (SimpleRecon's ``depth.proj.png``), :func:`load_7scenes_sequence`:
  ``<scene>/TestSplit.txt``, ``<scene>/seq-XX/frame-XXXXXX.{color.png,depth.proj.png,pose.txt}``;
- NRGBD (the raw zip), :func:`load_nrgbd_sequence`:
  ``<scene>/images/img<i>.png``, ``<scene>/depth/depth<i>.png``, ``<scene>/poses.txt``;
- Sintel, :func:`load_sintel_depth_sequence` and :func:`load_sintel_pose_sequence`:
  ``training/final/<seq>/frame_XXXX.png``, ``training/depth/<seq>/*.dpt``, ``training/camdata_left/<seq>/*.cam``;
- KITTI depth selection (MonST3R's ``prepare_kitti``), :func:`load_kitti_depth_sequence`:
  ``depth_selection/val_selection_cropped/{image_gathered,groundtruth_depth_gathered}/<drive>_sync_02/*.png``;
- TUM-dynamics (MonST3R's ``prepare_tum``), :func:`load_tum_pose_sequence`:
  ``<seq>/rgb_90/<timestamp>.png``, ``<seq>/groundtruth_90.txt``.

Sampling and input sizes (StreamVGGT ``eval/*/launch.py``, Evict3R's sweeps, CUT3R's ``relpose``):

- recon: frames ``[::kf_every]`` from frame 0 (NRGBD: ``[::min(kf_every, n // 2)]``), with the
  per-density strides in :data:`RECON_KEYFRAME_STRIDES`; each view is cropped around the principal
  point, rescaled and centre-cropped to 518x392 (:func:`crop_resize_recon_view`).
- video depth: every frame of every sequence (Sintel: all 23 sequences); the long side is resized
  to 518 and both sides are then **resized** down to multiples of 14 (Sintel 518x210, KITTI 518x154).
- pose: every frame; same long-side resize, then a **centre crop** to multiples of 14
  (Sintel 518x210, TUM 518x378); Sintel uses the 14 sequences of :data:`SINTEL_POSE_SEQUENCES`.

Every reader checks the files it needs and raises :class:`DatasetLayoutError` naming what is missing.
Images are returned as float32 RGB in [0, 1] (upstream's ``ImgNorm`` then ``(img + 1) / 2``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image, ImageOps

from evict3r_jax import geometry
from evict3r_jax.io import read_tum

# Folder names under a common data root, as the upstream scripts expect them (``../data/eval/<dir>``).
DATASET_DIRS = {
    "7scenes": "7scenes",
    "nrgbd": "neural_rgbd",
    "sintel": "sintel",
    "kitti": "kitti",
    "tum": "tum",
}

EVAL_LONG_SIDE = 518
RECON_RESOLUTION = (518, 392)  # (width, height), launch.py --size 518

# kf_every per frame density. 1x is StreamVGGT's; 8x (25) and 10x (50) are Evict3R's run.sh; 2x (100)
# is inferred from the paper's frame counts, 2.5x (200) from the project page's "5-10" NRGBD frames.
RECON_KEYFRAME_STRIDES = {
    "7scenes": {"1x": 200, "2x": 100, "8x": 25},
    "nrgbd": {"1x": 500, "2.5x": 200, "10x": 50},
}

SEVEN_SCENES_INTRINSICS = (525.0, 525.0, 320.0, 240.0)  # fx, fy, cx, cy (SimpleRecon's, fixed)
NRGBD_INTRINSICS = (554.2562584220408, 554.2562584220408, 320.0, 240.0)
MAX_RECON_DEPTH_M = 10.0

SINTEL_POSE_SEQUENCES = (
    "alley_2", "ambush_4", "ambush_5", "ambush_6", "cave_2", "cave_4", "market_2",
    "market_5", "market_6", "shaman_3", "sleeping_1", "sleeping_2", "temple_2", "temple_3",
)
SINTEL_TAG = 202021.25  # first float32 of every .dpt and .cam file
KITTI_SUBDIR = Path("depth_selection") / "val_selection_cropped"


class DatasetLayoutError(FileNotFoundError):
    """A dataset folder lacks files or folders its reader needs; the message names them."""


def _require(paths: list[Path], what: str) -> None:
    missing = [path for path in paths if not path.exists()]
    if missing:
        shown = "\n  ".join(str(path) for path in missing[:5])
        more = f"\n  ... and {len(missing) - 5} more" if len(missing) > 5 else ""
        raise DatasetLayoutError(f"{what}: {len(missing)} missing path(s):\n  {shown}{more}")


def _subdirectories(root: Path, what: str) -> list[str]:
    _require([root], what)
    names = sorted(path.name for path in root.iterdir() if path.is_dir())
    if not names:
        raise DatasetLayoutError(f"{what}: no sequence folder in {root}")
    return names


def _files_with_suffix(folder: Path, suffix: str, what: str) -> list[Path]:
    _require([folder], what)
    files = sorted(path for path in folder.iterdir() if path.name.endswith(suffix))
    if not files:
        raise DatasetLayoutError(f"{what}: no *{suffix} file in {folder}")
    return files


def _pair_by_stem(images: list[Path], annotations: list[Path], what: str) -> None:
    # Upstream pairs sorted lists by position; a missing file on either side silently shifts the
    # pairing (or breaks on shapes), so both sides must hold the same frame names.
    image_stems = {path.stem for path in images}
    annotation_stems = {path.stem for path in annotations}
    if image_stems != annotation_stems:
        no_annotation = sorted(image_stems - annotation_stems)
        no_image = sorted(annotation_stems - image_stems)
        raise DatasetLayoutError(
            f"{what}: frames without ground truth {no_annotation[:5]}, "
            f"ground truth without image {no_image[:5]}"
        )


def read_rgb(path: Path) -> Image.Image:
    """An image file as an RGB PIL image (EXIF orientation applied, as upstream's loaders)."""
    return ImageOps.exif_transpose(Image.open(path)).convert("RGB")


def read_uint16_png(path: Path) -> np.ndarray:
    """(H, W) uint16 from a 16-bit PNG (depth maps); raises if the PNG is not 16-bit."""
    with Image.open(path) as image:
        if image.mode not in ("I;16", "I;16B", "I;16L", "I"):
            raise ValueError(f"{path}: expected a 16-bit depth PNG, got PIL mode {image.mode}")
        return np.asarray(image).astype(np.uint16)


def read_sintel_depth(path: Path) -> np.ndarray:
    """(H, W) float32 depth from a Sintel ``.dpt`` file (tag, int32 width, int32 height, data)."""
    with open(path, "rb") as file:
        tag = np.fromfile(file, dtype="<f4", count=1)
        if len(tag) != 1 or tag[0] != SINTEL_TAG:
            raise ValueError(f"{path}: not a Sintel .dpt file (tag {tag})")
        width, height = np.fromfile(file, dtype="<i4", count=2)
        depth = np.fromfile(file, dtype="<f4", count=int(width) * int(height))
    if depth.size != width * height:
        raise ValueError(f"{path}: truncated, {depth.size} of {width}x{height} values")
    return depth.reshape(height, width)


def read_sintel_camera(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Intrinsics (3, 3) and world-to-camera extrinsics (3, 4), float64, from a Sintel ``.cam`` file."""
    with open(path, "rb") as file:
        tag = np.fromfile(file, dtype="<f4", count=1)
        if len(tag) != 1 or tag[0] != SINTEL_TAG:
            raise ValueError(f"{path}: not a Sintel .cam file (tag {tag})")
        values = np.fromfile(file, dtype="<f8", count=21)
    if values.size != 21:
        raise ValueError(f"{path}: truncated .cam file")
    return values[:9].reshape(3, 3), values[9:].reshape(3, 4)


# ---------------------------------------------------------------------------------------------
# Video-depth and pose inputs (dust3r ``load_images_for_eval``, size 518)


def eval_input_size(width: int, height: int, long_side: int = EVAL_LONG_SIDE) -> tuple[int, int]:
    """(width, height) of the model input for video depth and pose, for a (width, height) image.

    The long side goes to ``long_side`` (Python ``round``, half to even), then each side down to a
    multiple of 14 around the centre. Video depth reaches that size by resizing, pose by cropping.
    """
    longest = max(width, height)
    resized_w = int(round(width * long_side / longest))
    resized_h = int(round(height * long_side / longest))
    if resized_w == resized_h:
        # Upstream then uses a 4:3 box with a fractional half-height; no benchmark has square frames.
        raise ValueError("square images are not part of the video-depth or pose protocols")
    return ((2 * (resized_w // 2)) // 14) * 14, ((2 * (resized_h // 2)) // 14) * 14


def load_eval_image(path: Path, crop: bool, long_side: int = EVAL_LONG_SIDE) -> np.ndarray:
    """One video-depth (``crop=False``) or pose (``crop=True``) model input.

    Long side to ``long_side`` (Lanczos when shrinking, bicubic when enlarging), then a centre
    crop or a Lanczos resize to :func:`eval_input_size`.

    Returns:
        (H, W, 3) float32 RGB in [0, 1].
    """
    image = read_rgb(path)
    width, height = image.size
    longest = max(width, height)
    resample = Image.Resampling.LANCZOS if longest > long_side else Image.Resampling.BICUBIC
    image = image.resize(
        (int(round(width * long_side / longest)), int(round(height * long_side / longest))), resample
    )
    target_w, target_h = eval_input_size(width, height, long_side)
    if crop:
        centre_x, centre_y = image.size[0] // 2, image.size[1] // 2
        left, top = centre_x - target_w // 2, centre_y - target_h // 2
        image = image.crop((left, top, left + target_w, top + target_h))
    else:
        image = image.resize((target_w, target_h), Image.Resampling.LANCZOS)
    return np.asarray(image, dtype=np.float32) / 255.0


def load_eval_images(paths: tuple[Path, ...], crop: bool, long_side: int = EVAL_LONG_SIDE) -> np.ndarray:
    """(F, H, W, 3) float32 model inputs of a whole sequence, see :func:`load_eval_image`."""
    return np.stack([load_eval_image(path, crop, long_side) for path in paths])


@dataclass(frozen=True, eq=False)
class DepthSequence:
    """One video-depth sequence.

    Attributes:
        name: sequence folder name (Sintel scene, KITTI drive).
        image_paths: (F,) frames in stream order.
        gt_depth: (F, H, W) float32 ground-truth depth at full resolution; invalid pixels <= 0.
    """

    name: str
    image_paths: tuple[Path, ...]
    gt_depth: np.ndarray

    def images(self, long_side: int = EVAL_LONG_SIDE) -> np.ndarray:
        """(F, h, w, 3) model inputs: resized, not cropped (``launch.py`` forces ``no_crop``)."""
        return load_eval_images(self.image_paths, crop=False, long_side=long_side)


@dataclass(frozen=True, eq=False)
class PoseSequence:
    """One camera-pose sequence.

    Attributes:
        name: sequence folder name.
        image_paths: (F,) frames in stream order.
        gt_cam_to_world: (F, 4, 4) ground-truth camera-to-world poses.
        timestamps: (F,) ground-truth timestamps (Sintel: the frame number).
    """

    name: str
    image_paths: tuple[Path, ...]
    gt_cam_to_world: np.ndarray
    timestamps: np.ndarray

    def images(self, long_side: int = EVAL_LONG_SIDE) -> np.ndarray:
        """(F, h, w, 3) model inputs: centre-cropped (CUT3R's relpose sets ``no_crop=False``)."""
        return load_eval_images(self.image_paths, crop=True, long_side=long_side)


# ---------------------------------------------------------------------------------------------
# Sintel


def list_sintel_sequences(root: Path, task: str) -> list[str]:
    """Sintel sequences of a task: "video_depth" uses all folders of ``training/final`` (23),
    "pose" the 14 of :data:`SINTEL_POSE_SEQUENCES`."""
    root = Path(root)
    if task == "video_depth":
        return _subdirectories(root / "training" / "final", "Sintel images")
    if task == "pose":
        _require([root / "training" / "final" / name for name in SINTEL_POSE_SEQUENCES],
                 "Sintel pose sequences")
        return list(SINTEL_POSE_SEQUENCES)
    raise ValueError(f"unknown Sintel task {task!r}; expected 'video_depth' or 'pose'")


def load_sintel_depth_sequence(root: Path, name: str) -> DepthSequence:
    """Sintel ``final`` pass frames with their ``.dpt`` depth (every frame, stride 1)."""
    training = Path(root) / "training"
    images = _files_with_suffix(training / "final" / name, ".png", "Sintel images")
    depth_files = _files_with_suffix(training / "depth" / name, ".dpt", "Sintel depth")
    _pair_by_stem(images, depth_files, f"Sintel {name}")
    gt_depth = np.stack([read_sintel_depth(path) for path in depth_files])
    return DepthSequence(name, tuple(images), gt_depth)


def load_sintel_pose_sequence(root: Path, name: str) -> PoseSequence:
    """Sintel frames with ``camdata_left`` cameras, inverted from world-to-camera to camera-to-world.

    CUT3R also mean-centres the GT positions; that is a translation, absorbed by Sim(3) alignment.
    """
    training = Path(root) / "training"
    images = _files_with_suffix(training / "final" / name, ".png", "Sintel images")
    cameras = _files_with_suffix(training / "camdata_left" / name, ".cam", "Sintel cameras")
    _pair_by_stem(images, cameras, f"Sintel {name}")
    world_to_cam = np.stack([read_sintel_camera(path)[1] for path in cameras])
    timestamps = np.array([float(path.stem.split("_")[-1]) for path in cameras])
    return PoseSequence(name, tuple(images), geometry.camera_to_world(world_to_cam), timestamps)


# ---------------------------------------------------------------------------------------------
# KITTI depth selection (MonST3R's prepare_kitti: val drives, first 110 GT frames each)


def list_kitti_sequences(root: Path) -> list[str]:
    """Drive folders (``<drive>_sync_02``) under ``image_gathered``, sorted."""
    return _subdirectories(Path(root) / KITTI_SUBDIR / "image_gathered", "KITTI images")


def read_kitti_depth(path: Path) -> np.ndarray:
    """(H, W) float32 depth in metres from a KITTI 16-bit PNG (value / 256; 0 -> -1, invalid)."""
    raw = read_uint16_png(path)
    depth = raw.astype(np.float32) / 256.0
    depth[raw == 0] = -1.0
    return depth


def load_kitti_depth_sequence(root: Path, name: str) -> DepthSequence:
    """A KITTI drive's full-size raw frames (about 1242x375) with sparse LiDAR ground truth."""
    base = Path(root) / KITTI_SUBDIR
    images = _files_with_suffix(base / "image_gathered" / name, ".png", "KITTI images")
    depth_files = _files_with_suffix(
        base / "groundtruth_depth_gathered" / name, ".png", "KITTI ground-truth depth"
    )
    _pair_by_stem(images, depth_files, f"KITTI {name}")
    gt_depth = np.stack([read_kitti_depth(path) for path in depth_files])
    return DepthSequence(name, tuple(images), gt_depth)


# ---------------------------------------------------------------------------------------------
# TUM-dynamics (MonST3R's prepare_tum: every 3rd associated frame, the first 90)


def list_tum_sequences(root: Path) -> list[str]:
    """Every sequence folder under the TUM root (CUT3R's metadata uses them all), sorted."""
    return _subdirectories(Path(root), "TUM sequences")


def load_tum_pose_sequence(root: Path, name: str) -> PoseSequence:
    """``rgb_90`` frames with ``groundtruth_90.txt`` poses, paired by order (they are the same
    90 associated frames; their timestamps differ by up to the 0.02 s association window)."""
    folder = Path(root) / name
    images = _files_with_suffix(folder / "rgb_90", ".png", "TUM images")
    _require([folder / "groundtruth_90.txt"], "TUM ground truth")
    timestamps, cam_to_world = read_tum(folder / "groundtruth_90.txt")
    if len(timestamps) != len(images):
        raise DatasetLayoutError(
            f"TUM {name}: {len(images)} images in rgb_90 but {len(timestamps)} poses in groundtruth_90.txt"
        )
    return PoseSequence(name, tuple(images), cam_to_world, timestamps)


# ---------------------------------------------------------------------------------------------
# 3D reconstruction views (eval/mv_recon/base.py ``_crop_resize_if_necessary``)


@dataclass(frozen=True, eq=False)
class ReconSequence:
    """One reconstruction sequence at model resolution.

    Attributes:
        name: "<scene>/seq-XX" (7-Scenes) or "<scene>" (NRGBD).
        frame_ids: (F,) selected frame ids.
        images: (F, H, W, 3) float32 RGB in [0, 1] (H, W = 392, 518).
        depth: (F, H, W) float32 ground-truth depth in metres, 0 where invalid.
        intrinsics: (F, 3, 3) intrinsics of the cropped, rescaled views.
        cam_to_world: (F, 4, 4) ground-truth poses (OpenCV axes).
        gt_world_points: (F, H, W, 3) ground-truth points in world coordinates.
        gt_valid: (F, H, W) bool, depth > 0 and finite points.
    """

    name: str
    frame_ids: tuple[str, ...]
    images: np.ndarray
    depth: np.ndarray
    intrinsics: np.ndarray
    cam_to_world: np.ndarray
    gt_world_points: np.ndarray
    gt_valid: np.ndarray


def _intrinsics_after_rescale(
    intrinsics: np.ndarray, input_size: np.ndarray, output_size: np.ndarray, scaling: float
) -> np.ndarray:
    # dust3r's camera_matrix_of_crop: scale in pixel-corner (COLMAP) convention, then shift by
    # half the margin between the scaled input and the output.
    offset = 0.5 * (np.asarray(input_size) * scaling - np.asarray(output_size))
    result = intrinsics.copy()
    result[:2, 2] += 0.5
    result[:2, :] *= scaling
    result[:2, 2] -= offset
    result[:2, 2] -= 0.5
    return result


def _crop(image: Image.Image, depth: np.ndarray, intrinsics: np.ndarray, box: tuple[int, int, int, int]):
    left, top, right, bottom = box
    intrinsics = intrinsics.copy()
    intrinsics[0, 2] -= left
    intrinsics[1, 2] -= top
    return image.crop(box), depth[top:bottom, left:right], intrinsics


def _resize_nearest(depth: np.ndarray, size_wh: tuple[int, int]) -> np.ndarray:
    # cv2.resize(INTER_NEAREST): source index floor(dst * (1 / (dst_size / src_size))), clamped.
    height, width = depth.shape
    inverse_x = 1.0 / (size_wh[0] / width)
    inverse_y = 1.0 / (size_wh[1] / height)
    cols = np.minimum(np.floor(np.arange(size_wh[0]) * inverse_x).astype(np.int64), width - 1)
    rows = np.minimum(np.floor(np.arange(size_wh[1]) * inverse_y).astype(np.int64), height - 1)
    return depth[rows[:, None], cols[None, :]]


def crop_resize_recon_view(
    rgb: Image.Image, depth: np.ndarray, intrinsics: np.ndarray, resolution: tuple[int, int] = RECON_RESOLUTION
) -> tuple[Image.Image, np.ndarray, np.ndarray]:
    """Crop around the principal point, rescale to cover ``resolution``, centre-crop to it.

    640x480 with the fixed 7-Scenes/NRGBD intrinsics becomes 522x392 (Lanczos for RGB, nearest for
    depth), then columns 2:520. Intrinsics follow every step.

    Args:
        rgb: (W, H) RGB image, same size as ``depth``.
        depth: (H, W) float32 depth.
        intrinsics: (3, 3) pinhole intrinsics.
        resolution: (width, height) of the output, landscape.
    Returns:
        (rgb, depth, intrinsics) at ``resolution``.
    """
    intrinsics = np.asarray(intrinsics, dtype=np.float32)
    width, height = rgb.size
    centre_x, centre_y = np.round(intrinsics[:2, 2]).astype(int)
    margin_x, margin_y = min(centre_x, width - centre_x), min(centre_y, height - centre_y)
    if not (margin_x > width / 5 and margin_y > height / 5):
        raise ValueError(f"principal point ({centre_x}, {centre_y}) too close to the border of {width}x{height}")
    rgb, depth, intrinsics = _crop(
        rgb, depth, intrinsics,
        (centre_x - margin_x, centre_y - margin_y, centre_x + margin_x, centre_y + margin_y),
    )
    width, height = rgb.size
    if height > 1.1 * width or 0.9 < height / width < 1.1:
        # Upstream transposes the target for portrait views and picks randomly for square ones.
        raise ValueError(f"reconstruction views must be landscape, got {width}x{height} after cropping")
    input_size = np.array([width, height])
    scaling = float(max(np.array(resolution) / input_size)) + 1e-8
    output_size = np.floor(input_size * scaling).astype(int)
    resample = Image.Resampling.LANCZOS if scaling < 1 else Image.Resampling.BICUBIC
    rgb = rgb.resize(tuple(int(side) for side in output_size), resample)
    depth = _resize_nearest(depth, tuple(output_size))
    intrinsics = _intrinsics_after_rescale(intrinsics, input_size, output_size, scaling)
    centred = _intrinsics_after_rescale(intrinsics, output_size, np.array(resolution), 1.0)
    left, top = np.round(intrinsics[:2, 2] - centred[:2, 2]).astype(int)
    return _crop(rgb, depth, intrinsics, (left, top, left + resolution[0], top + resolution[1]))


def _recon_depth_from_millimetres(raw: np.ndarray) -> np.ndarray:
    # Both loaders: mm -> m, then drop depths beyond 10 m (e.g. SimpleRecon's surviving 65535s)
    # and below 1 mm.
    depth = np.nan_to_num(raw.astype(np.float32), nan=0.0) / 1000.0
    depth[(depth > MAX_RECON_DEPTH_M) | (depth < 1e-3)] = 0.0
    return depth


def _recon_view(rgb: Image.Image, depth: np.ndarray, intrinsics: np.ndarray, cam_to_world: np.ndarray,
                resolution: tuple[int, int]):
    if rgb.size != (depth.shape[1], depth.shape[0]):
        # Upstream resizes RGB to the depth size with cv2's bilinear; the datasets ship equal sizes.
        rgb = rgb.resize((depth.shape[1], depth.shape[0]), Image.Resampling.BILINEAR)
    rgb, depth, intrinsics = crop_resize_recon_view(rgb, depth, intrinsics, resolution)
    # dust3r's depthmap_to_absolute_camera_coordinates: integer pixel centres, as geometry.pixel_rays.
    camera_points = geometry.image_rays(intrinsics, depth.shape, np.float64) * depth[..., None]
    points = geometry.transform_points(cam_to_world, camera_points)
    valid = (depth > 0) & np.isfinite(points).all(axis=-1)
    image = np.asarray(rgb, dtype=np.float32) / 255.0
    return image, depth, intrinsics, points, valid


def _stack_recon_sequence(name: str, frame_ids: list[str], views: list[tuple], poses: list[np.ndarray]):
    images, depths, intrinsics, points, valid = (np.stack(column) for column in zip(*views))
    return ReconSequence(name, tuple(frame_ids), images, depths, intrinsics,
                         np.stack(poses).astype(np.float64), points, valid)


def list_7scenes_sequences(root: Path) -> list[str]:
    """Test sequences "<scene>/seq-XX" from each scene's ``TestSplit.txt`` ("sequence3" -> seq-03)."""
    root = Path(root)
    scenes = _subdirectories(root, "7-Scenes")
    _require([root / scene / "TestSplit.txt" for scene in scenes], "7-Scenes test splits")
    sequences = []
    for scene in scenes:
        for line in (root / scene / "TestSplit.txt").read_text().split():
            digits = "".join(character for character in line if character.isdigit())
            sequences.append(f"{scene}/seq-{digits.zfill(2)}")
    _require([root / sequence for sequence in sequences], "7-Scenes test sequences")
    return sequences


def load_7scenes_sequence(
    root: Path, name: str, kf_every: int, resolution: tuple[int, int] = RECON_RESOLUTION
) -> ReconSequence:
    """Frames ``[::kf_every]`` of a 7-Scenes sequence (frame count = files named ``*color*``).

    Depth is SimpleRecon's ``depth.proj.png`` (Kinect depth reprojected into the RGB camera), in mm;
    65535 -> 0, then the 10 m / 1 mm caps. Intrinsics are fixed; ``pose.txt`` is camera-to-world.
    """
    folder = Path(root) / name
    _require([folder], "7-Scenes sequence")
    num_frames = sum(1 for path in folder.iterdir() if "color" in path.name)
    frame_ids = [f"{index:06d}" for index in range(num_frames)][::kf_every]
    if not frame_ids:
        raise DatasetLayoutError(f"7-Scenes {name}: no frame-*.color.png in {folder}")
    suffixes = ("color.png", "depth.proj.png", "pose.txt")
    _require([folder / f"frame-{i}.{suffix}" for i in frame_ids for suffix in suffixes],
             f"7-Scenes {name} frames")
    views, poses = [], []
    for frame_id in frame_ids:
        raw = read_uint16_png(folder / f"frame-{frame_id}.depth.proj.png")
        raw = np.where(raw == 65535, 0, raw)
        pose = np.loadtxt(folder / f"frame-{frame_id}.pose.txt").reshape(4, 4)
        views.append(_recon_view(read_rgb(folder / f"frame-{frame_id}.color.png"),
                                 _recon_depth_from_millimetres(raw),
                                 geometry.intrinsic_matrix(*SEVEN_SCENES_INTRINSICS), pose, resolution))
        poses.append(pose)
    return _stack_recon_sequence(name, frame_ids, views, poses)


def list_nrgbd_scenes(root: Path) -> list[str]:
    """Every scene folder of the NRGBD root (upstream uses them all), sorted."""
    return _subdirectories(Path(root), "NRGBD")


def read_nrgbd_poses(path: Path) -> np.ndarray:
    """(N, 4, 4) camera-to-world poses from ``poses.txt``, converted from OpenGL to OpenCV axes.

    Four lines per matrix; a matrix whose first line contains "nan" becomes the identity, as
    upstream (which records a validity flag and never uses it).
    """
    lines = [line for line in Path(path).read_text().splitlines() if line.strip()]
    if len(lines) % 4:
        raise ValueError(f"{path}: {len(lines)} lines, not a multiple of 4")
    poses = []
    for start in range(0, len(lines), 4):
        if "nan" in lines[start]:
            poses.append(np.eye(4))
        else:
            poses.append(np.array([[float(x) for x in line.split()] for line in lines[start : start + 4]]))
    poses = np.stack(poses)
    poses[:, :, 1:3] *= -1.0  # flip the y and z camera axes
    return poses


def nrgbd_frame_indices(num_frames: int, kf_every: int) -> list[int]:
    """``range(n)[::min(kf_every, n // 2)]``: at least 2-3 frames per scene, whatever the stride."""
    return list(range(num_frames))[:: max(1, min(kf_every, num_frames // 2))]


def load_nrgbd_sequence(
    root: Path, name: str, kf_every: int, resolution: tuple[int, int] = RECON_RESOLUTION
) -> ReconSequence:
    """Sampled frames of an NRGBD scene (frame count = entries of ``images/``).

    Depth is ``depth/depth<i>.png`` (not the noisy variants), mm with the 10 m / 1 mm caps.
    """
    folder = Path(root) / name
    _require([folder / "images", folder / "depth", folder / "poses.txt"], f"NRGBD {name}")
    indices = nrgbd_frame_indices(len(list((folder / "images").iterdir())), kf_every)
    if not indices:
        raise DatasetLayoutError(f"NRGBD {name}: no image in {folder / 'images'}")
    _require([folder / "images" / f"img{i}.png" for i in indices]
             + [folder / "depth" / f"depth{i}.png" for i in indices], f"NRGBD {name} frames")
    all_poses = read_nrgbd_poses(folder / "poses.txt")
    if indices[-1] >= len(all_poses):
        raise DatasetLayoutError(
            f"NRGBD {name}: poses.txt has {len(all_poses)} poses, frame {indices[-1]} needs more"
        )
    views = [
        _recon_view(read_rgb(folder / "images" / f"img{i}.png"),
                    _recon_depth_from_millimetres(read_uint16_png(folder / "depth" / f"depth{i}.png")),
                    geometry.intrinsic_matrix(*NRGBD_INTRINSICS), all_poses[i], resolution)
        for i in indices
    ]
    return _stack_recon_sequence(name, [str(i) for i in indices], views, [all_poses[i] for i in indices])


def list_recon_sequences(dataset: str, root: Path) -> list[str]:
    """Sequences of "7scenes" or "nrgbd" under that dataset's root."""
    if dataset == "7scenes":
        return list_7scenes_sequences(root)
    if dataset == "nrgbd":
        return list_nrgbd_scenes(root)
    raise ValueError(f"unknown reconstruction dataset {dataset!r}")


def load_recon_sequence(dataset: str, root: Path, name: str, density: str) -> ReconSequence:
    """A reconstruction sequence at a named density ("1x", "2x", "8x" / "1x", "2.5x", "10x")."""
    strides = RECON_KEYFRAME_STRIDES.get(dataset)
    if strides is None:
        raise ValueError(f"unknown reconstruction dataset {dataset!r}")
    if density not in strides:
        raise ValueError(f"{dataset} densities are {sorted(strides)}, not {density!r}")
    loader = load_7scenes_sequence if dataset == "7scenes" else load_nrgbd_sequence
    return loader(root, name, strides[density])

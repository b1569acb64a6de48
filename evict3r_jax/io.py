"""Input and output for the evict3r-jax tool.

Input side: find the frames of a folder, a glob pattern or a video file, and iterate over them lazily,
one preprocessed frame at a time, exactly as upstream ``load_and_preprocess_images`` would prepare them
(spec B.9). Output side: per-frame npz files and depth previews, a merged coloured PLY point cloud, a TUM
trajectory, intrinsics JSON and an optional GLB, each with a reader so tests can check what was written.

Conventions (spec B.12): an extrinsic is camera-from-world ``[R | t]`` (3x4) in OpenCV axes (x right,
y down, z forward); a pixel in row ``v`` and column ``u`` has image coordinates ``(u, v)`` (integer pixel
centres, as upstream ``depth_to_cam_coords_points`` uses ``np.arange``).

Every writer writes atomically: the bytes go to a hidden temporary file in the destination folder, which
is then renamed over the destination, so an interrupted run never leaves a half-written file behind.
"""

from __future__ import annotations

import contextlib
import glob as globlib
import json
import logging
import os
import re
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO, Callable, Iterable, Iterator, Sequence

import numpy as np
from PIL import Image

logger = logging.getLogger(__name__)

PATCH_SIZE = 14
DEFAULT_TARGET_SIZE = 518
PREPROCESS_MODES = ("crop", "pad")

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".ppm", ".pgm")
VIDEO_EXTENSIONS = (
    ".mp4", ".mov", ".avi", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg", ".wmv", ".flv", ".gif",
    ".mts", ".m2ts", ".ts", ".3gp", ".ogv",
)

FRAME_NPZ_KEYS = (
    "depth",
    "depth_conf",
    "world_points",
    "world_points_conf",
    "pose_enc",
    "extrinsic",
    "intrinsic",
)


class InputError(ValueError):
    """A problem with the user's input (path, file contents or option); the message names the culprit."""


# ----------------------------------------------------------------------------------------------------
# Input discovery
# ----------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class FrameSource:
    """Where frames come from.

    kind: "images" (``paths`` are image files in stream order) or "video" (``paths`` is the one video file).
    description: the user's input as given, for messages.
    """

    kind: str
    paths: tuple[Path, ...]
    description: str

    @property
    def video_path(self) -> Path:
        if self.kind != "video":
            raise AttributeError("not a video source")
        return self.paths[0]


@dataclass(frozen=True)
class Frame:
    """One preprocessed frame of a stream.

    index: position in the stream after stride and max_frames (0, 1, 2, ...).
    source_index: position in the source (index in the image list, or decoded video frame number).
    name: a short label (image file stem, or ``<video stem>_<source_index:06d>``).
    source: the file it came from.
    image: float32 [H, W, 3] in [0, 1], H and W multiples of 14.
    original_size: (width, height) of the frame before preprocessing.
    """

    index: int
    source_index: int
    name: str
    source: Path
    image: np.ndarray
    original_size: tuple[int, int]


def natural_sort_key(text: str) -> tuple:
    """Key that orders "frame2" before "frame10" (digit runs compare as numbers, the rest case-folded).

    re.split with a capture group alternates text and digit runs, so equal positions always hold the same
    type and the comparison never mixes str with int. The raw text breaks ties deterministically.
    """
    parts = re.split(r"(\d+)", text)
    key = tuple(int(part) if index % 2 else part.casefold() for index, part in enumerate(parts))
    return key, text


def natural_sorted(paths: Iterable[Path | str]) -> list[Path]:
    """Paths in natural order of their full path string."""
    return sorted((Path(p) for p in paths), key=lambda p: natural_sort_key(str(p)))


def is_image_file(path: Path) -> bool:
    return path.suffix.lower() in IMAGE_EXTENSIONS and not path.name.startswith(".")


def _has_glob_magic(text: str) -> bool:
    return any(char in text for char in "*?[")


def list_frames(input: str | os.PathLike) -> FrameSource:
    """Resolve the user's INPUT into a frame source without decoding any pixels.

    input: a folder of images (non-recursive, natural sort order, hidden files skipped), a glob pattern
        (``"frames/*.jpg"``, ``"**"`` allowed), a single image file, or a video file.
    Raises InputError for a missing path, a folder or glob with no images, or an unreadable video.
    """
    text = os.path.expanduser(os.fspath(input))
    path = Path(text)
    if path.is_dir():
        images = [p for p in path.iterdir() if p.is_file() and is_image_file(p)]
        if not images:
            raise InputError(
                f"input folder {path} has no images (looked for {', '.join(IMAGE_EXTENSIONS)})"
            )
        logger.info("found %d images in folder %s", len(images), path)
        return FrameSource("images", tuple(natural_sorted(images)), text)
    if path.exists():
        suffix = path.suffix.lower()
        if suffix in IMAGE_EXTENSIONS:
            return FrameSource("images", (path,), text)
        if suffix in VIDEO_EXTENSIONS:
            probe_video(path)
            return FrameSource("video", (path,), text)
        # Only known extensions are tried as video: FFmpeg would happily "decode" a text file as ANSI art.
        raise InputError(
            f"input {path} is neither an image ({', '.join(IMAGE_EXTENSIONS)}) nor a video "
            f"({', '.join(VIDEO_EXTENSIONS)}) nor a folder"
        )
    if _has_glob_magic(text):
        matches = [Path(p) for p in globlib.glob(text, recursive=True)]
        images = [p for p in matches if p.is_file() and is_image_file(p)]
        if not images:
            raise InputError(f"glob pattern {text!r} matches no image files ({len(matches)} matches in all)")
        logger.info("found %d images matching %s", len(images), text)
        return FrameSource("images", tuple(natural_sorted(images)), text)
    raise InputError(f"input {text} does not exist")


def _check_stride_and_max(stride: int, max_frames: int | None) -> None:
    if int(stride) != stride or stride < 1:
        raise InputError(f"option stride must be an integer >= 1 (got {stride!r})")
    if max_frames is not None and (int(max_frames) != max_frames or max_frames < 1):
        raise InputError(f"option max_frames must be an integer >= 1 or None (got {max_frames!r})")


def count_frames(source: FrameSource, stride: int = 1, max_frames: int | None = None) -> int | None:
    """How many frames ``iter_frames`` will yield, or None when a video does not say how many it has."""
    _check_stride_and_max(stride, max_frames)
    if source.kind == "images":
        total: int | None = len(source.paths)
    else:
        total = probe_video(source.video_path)["frames"] or None
    if total is None:
        return max_frames
    strided = -(-total // stride)  # ceil: frames 0, stride, 2*stride, ... below total
    return strided if max_frames is None else min(strided, max_frames)


# ----------------------------------------------------------------------------------------------------
# Reading images and videos
# ----------------------------------------------------------------------------------------------------


def load_image(path: Path) -> Image.Image:
    """Decode an image file fully (PIL is lazy, so force it here to catch truncated files now)."""
    try:
        image = Image.open(path)
        image.load()
    except FileNotFoundError as error:
        raise InputError(f"image {path} does not exist") from error
    except (OSError, ValueError, Image.DecompressionBombError, SyntaxError) as error:
        # UnidentifiedImageError is an OSError; truncated data raises OSError or SyntaxError.
        raise InputError(f"image {path} is corrupt or unreadable: {error}") from error
    return image


def read_image_size(path: Path) -> tuple[int, int]:
    """(width, height) from the header only."""
    try:
        with Image.open(path) as image:
            return image.size
    except FileNotFoundError as error:
        raise InputError(f"image {path} does not exist") from error
    except (OSError, ValueError, SyntaxError) as error:
        raise InputError(f"image {path} is corrupt or unreadable: {error}") from error


def _import_av():
    try:
        import av  # PyAV bundles its own FFmpeg libraries, so no system ffmpeg is needed.
    except ImportError as error:  # pragma: no cover - depends on the environment
        raise InputError("reading video needs the 'av' package (pip install av)") from error
    return av


def probe_video(path: Path) -> dict[str, Any]:
    """Open a video's container header. Returns {"frames": int (0 if unknown), "width", "height", "fps"}.

    Raises InputError naming the file when it cannot be opened or has no video stream.
    """
    av = _import_av()
    try:
        with av.open(str(path)) as container:
            if not container.streams.video:
                raise InputError(f"video {path} has no video stream")
            stream = container.streams.video[0]
            rate = stream.average_rate
            return {
                "frames": int(stream.frames or 0),
                "width": int(stream.codec_context.width),
                "height": int(stream.codec_context.height),
                "fps": float(rate) if rate else None,
            }
    except InputError:
        raise
    except (av.FFmpegError, OSError, ValueError) as error:
        raise InputError(f"video {path} is unreadable: {error}") from error


def iter_video_images(
    path: Path, stride: int = 1, max_frames: int | None = None
) -> Iterator[tuple[int, Image.Image]]:
    """Decode a video lazily. Yields (decoded frame number, RGB PIL image) for every ``stride``-th frame.

    Frames between the kept ones are still decoded (inter-coded video needs them) but not converted.
    The container is closed when the generator finishes or is closed early.
    """
    _check_stride_and_max(stride, max_frames)
    av = _import_av()
    try:
        container = av.open(str(path))
    except (av.FFmpegError, OSError, ValueError) as error:
        raise InputError(f"video {path} is unreadable: {error}") from error
    with container:
        if not container.streams.video:
            raise InputError(f"video {path} has no video stream")
        stream = container.streams.video[0]
        stream.thread_type = "AUTO"
        kept = 0
        frame_number = -1
        try:
            for frame_number, video_frame in enumerate(container.decode(stream)):
                if frame_number % stride:
                    continue
                yield frame_number, video_frame.to_image()
                kept += 1
                if max_frames is not None and kept >= max_frames:
                    return
        except av.FFmpegError as error:
            raise InputError(
                f"video {path} is unreadable at frame {frame_number + 1}: {error}"
            ) from error
        if frame_number < 0:
            raise InputError(f"video {path} has no decodable frames")


# ----------------------------------------------------------------------------------------------------
# Preprocessing (spec B.9)
# ----------------------------------------------------------------------------------------------------


def round_to_patch_multiple(length: float, patch: int = PATCH_SIZE) -> int:
    """Nearest multiple of ``patch``, with Python's round (half to even) exactly as upstream."""
    return round(length / patch) * patch


def preprocessed_size(width: int, height: int, mode: str = "crop", target: int = DEFAULT_TARGET_SIZE) -> tuple[int, int]:
    """(width, height) after resizing, before crop or pad: upstream's arithmetic with 518 -> target.

    The scale is computed as ``side * (target / other_side)`` like upstream, so that the float rounding,
    and hence round()'s result at exact halves, is the same.
    """
    if mode == "pad" and height > width:
        return round_to_patch_multiple(width * (target / height)), target
    return target, round_to_patch_multiple(height * (target / width))


def output_size(width: int, height: int, mode: str = "crop", target: int = DEFAULT_TARGET_SIZE) -> tuple[int, int]:
    """(width, height) of the preprocessed frame: what the model sees."""
    if mode == "pad":
        return target, target
    resized_width, resized_height = preprocessed_size(width, height, mode, target)
    return resized_width, min(resized_height, target)


def _check_mode_and_target(mode: str, target: int) -> None:
    if mode not in PREPROCESS_MODES:
        raise InputError(f"option mode must be one of {PREPROCESS_MODES} (got {mode!r})")
    if int(target) != target or target < PATCH_SIZE or target % PATCH_SIZE:
        raise InputError(f"option target size must be a positive multiple of {PATCH_SIZE} (got {target!r})")


def to_rgb(image: Image.Image) -> Image.Image:
    """RGB image; RGBA is alpha-composited on white first (as upstream: only mode "RGBA" is composited)."""
    if image.mode == "RGBA":
        background = Image.new("RGBA", image.size, (255, 255, 255, 255))
        image = Image.alpha_composite(background, image)
    return image.convert("RGB")


def preprocess_image(image: Image.Image, mode: str = "crop", target: int = DEFAULT_TARGET_SIZE) -> np.ndarray:
    """Prepare one image as upstream ``load_and_preprocess_images`` does for a single image.

    crop: width -> target, height -> round(H * target / W / 14) * 14 (PIL BICUBIC); rows beyond ``target``
        are centre-cropped, starting at (new_h - target) // 2.
    pad: longest side -> target, the other -> round(. / 14) * 14, then padded with white (1.0) to
        target x target, top/left getting pad // 2 and bottom/right the rest.
    Returns float32 [H, W, 3] in [0, 1] (uint8 / 255, as torchvision ToTensor).
    Raises InputError for a bad mode or target, or an image too thin to keep one patch row.
    """
    _check_mode_and_target(mode, target)
    rgb = to_rgb(image)
    width, height = rgb.size
    new_width, new_height = preprocessed_size(width, height, mode, target)
    if new_width < PATCH_SIZE or new_height < PATCH_SIZE:
        raise InputError(
            f"image of {width}x{height} is too thin: it would be resized to {new_width}x{new_height}"
        )
    resized = rgb.resize((new_width, new_height), Image.Resampling.BICUBIC)
    pixels = np.asarray(resized, dtype=np.uint8).astype(np.float32) / np.float32(255.0)
    if mode == "crop":
        if new_height > target:
            start = (new_height - target) // 2
            pixels = pixels[start : start + target]
        return np.ascontiguousarray(pixels)
    return pad_to_square(pixels, target)


def pad_to_square(pixels: np.ndarray, target: int) -> np.ndarray:
    """Pad float [h, w, 3] with 1.0 to [target, target, 3], centred (extra row/column at bottom/right)."""
    pad_h = target - pixels.shape[0]
    pad_w = target - pixels.shape[1]
    top, left = pad_h // 2, pad_w // 2
    return np.pad(
        pixels,
        ((top, pad_h - top), (left, pad_w - left), (0, 0)),
        mode="constant",
        constant_values=1.0,
    ).astype(np.float32)


def _check_same_size(
    size: tuple[int, int], first_size: tuple[int, int], where: str, first_where: str
) -> None:
    if size != first_size:
        raise InputError(
            f"frame {where} is {size[0]}x{size[1]} but the first frame {first_where} is "
            f"{first_size[0]}x{first_size[1]}; all frames of a stream must have the same size"
        )


def check_frame_sizes(source: FrameSource) -> tuple[int, int]:
    """Read every image header (no pixels) and check all sizes match; returns (width, height).

    Cheap up-front validation so that a foreign or corrupt image fails before a long run starts.
    For a video this only opens the container.
    """
    if source.kind == "video":
        info = probe_video(source.video_path)
        return info["width"], info["height"]
    first_size = read_image_size(source.paths[0])
    for path in source.paths[1:]:
        _check_same_size(read_image_size(path), first_size, str(path), str(source.paths[0]))
    return first_size


def _iter_source_images(
    source: FrameSource, stride: int, max_frames: int | None
) -> Iterator[tuple[int, str, Path, Callable[[], Image.Image]]]:
    """Yields (source index, name, file, loader) so that images are decoded only when needed."""
    if source.kind == "images":
        selected = list(enumerate(source.paths))[::stride]
        if max_frames is not None:
            selected = selected[:max_frames]
        for source_index, path in selected:
            yield source_index, path.stem, path, (lambda p=path: load_image(p))
    else:
        path = source.video_path
        for frame_number, image in iter_video_images(path, stride, max_frames):
            yield frame_number, f"{path.stem}_{frame_number:06d}", path, (lambda im=image: im)


def iter_frames(
    input: FrameSource | str | os.PathLike,
    *,
    mode: str = "crop",
    target: int = DEFAULT_TARGET_SIZE,
    stride: int = 1,
    max_frames: int | None = None,
) -> Iterator[Frame]:
    """Lazily yield preprocessed frames, one at a time (the sequence is never held in memory).

    input: a FrameSource or anything ``list_frames`` accepts.
    stride: keep every stride-th source frame; max_frames: stop after this many kept frames.
    Raises InputError (naming the file) for an unreadable frame or one whose size differs from the first.
    """
    _check_mode_and_target(mode, target)
    _check_stride_and_max(stride, max_frames)
    source = input if isinstance(input, FrameSource) else list_frames(input)
    first: tuple[tuple[int, int], str] | None = None
    for index, (source_index, name, path, load) in enumerate(_iter_source_images(source, stride, max_frames)):
        image = load()
        where = str(path) if source.kind == "images" else f"{source_index} of video {path}"
        if first is None:
            first = (image.size, where)
        else:
            _check_same_size(image.size, first[0], where, first[1])
        try:
            pixels = preprocess_image(image, mode=mode, target=target)
        except InputError as error:
            raise InputError(f"frame {where}: {error}") from error
        yield Frame(index, source_index, name, path, pixels, image.size)


# ----------------------------------------------------------------------------------------------------
# Atomic writing
# ----------------------------------------------------------------------------------------------------


@contextlib.contextmanager
def atomic_output(path: str | os.PathLike) -> Iterator[BinaryIO]:
    """Binary file object whose contents replace ``path`` only once the block finishes without error.

    The temporary file lives in the destination folder (same filesystem, so os.replace is atomic) and is
    fsynced before the rename so a crash cannot leave a renamed but empty file.
    """
    destination = Path(path)
    destination.parent.mkdir(parents=True, exist_ok=True)
    handle = tempfile.NamedTemporaryFile(
        dir=destination.parent, prefix=f".{destination.name}.", suffix=".tmp", delete=False
    )
    try:
        with handle:
            yield handle
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(handle.name, destination)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(handle.name)
        raise


def _to_jsonable(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"cannot write {type(value).__name__} to JSON")


def write_json(path: str | os.PathLike, data: Any) -> Path:
    """Atomically write JSON (numpy arrays and scalars and Paths converted)."""
    text = json.dumps(data, indent=2, default=_to_jsonable, allow_nan=True)
    with atomic_output(path) as handle:
        handle.write(text.encode("utf-8") + b"\n")
    return Path(path)


def read_json(path: str | os.PathLike) -> Any:
    return json.loads(Path(path).read_text(encoding="utf-8"))


# ----------------------------------------------------------------------------------------------------
# Per-frame npz
# ----------------------------------------------------------------------------------------------------


def _squeeze_channel(array: np.ndarray) -> np.ndarray:
    """[H, W, 1] -> [H, W] (upstream heads keep a trailing channel of 1); [H, W] unchanged."""
    return array[..., 0] if array.ndim == 3 and array.shape[-1] == 1 else array


def write_frame_npz(
    path: str | os.PathLike,
    *,
    depth: np.ndarray,
    depth_conf: np.ndarray,
    world_points: np.ndarray,
    world_points_conf: np.ndarray,
    pose_enc: np.ndarray,
    extrinsic: np.ndarray,
    intrinsic: np.ndarray,
    image: np.ndarray | None = None,
    compress: bool = False,
) -> Path:
    """Atomically write one frame's results.

    depth, depth_conf, world_points_conf: [H, W] (or [H, W, 1], stored as [H, W]);
    world_points: [H, W, 3]; pose_enc: [9]; extrinsic: [3, 4] camera-from-world; intrinsic: [3, 3];
    image (optional, for colouring the merged point cloud): [H, W, 3] float in [0, 1] or uint8,
    stored as uint8.
    Raises ValueError when shapes disagree, so a model-side mistake is caught at the first frame.
    """
    arrays = {
        "depth": _squeeze_channel(np.asarray(depth)),
        "depth_conf": _squeeze_channel(np.asarray(depth_conf)),
        "world_points": np.asarray(world_points),
        "world_points_conf": _squeeze_channel(np.asarray(world_points_conf)),
        "pose_enc": np.asarray(pose_enc).reshape(-1),
        "extrinsic": np.asarray(extrinsic),
        "intrinsic": np.asarray(intrinsic),
    }
    height_width = arrays["depth"].shape
    expected = {
        "depth": height_width,
        "depth_conf": height_width,
        "world_points": (*height_width, 3),
        "world_points_conf": height_width,
        "pose_enc": (9,),
        "extrinsic": (3, 4),
        "intrinsic": (3, 3),
    }
    if image is not None:
        arrays["image"] = image_to_uint8(np.asarray(image))
        expected["image"] = (*height_width, 3)
    for key, shape in expected.items():
        if arrays[key].shape != tuple(shape):
            raise ValueError(f"{key} has shape {arrays[key].shape}, expected {tuple(shape)} (writing {path})")
    save = np.savez_compressed if compress else np.savez
    with atomic_output(path) as handle:
        save(handle, **arrays)
    return Path(path)


def read_frame_npz(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """All arrays of a frame npz, loaded into memory."""
    with np.load(path) as data:
        return {key: data[key] for key in data.files}


def image_to_uint8(image: np.ndarray) -> np.ndarray:
    """[..., 3] float in [0, 1] (or already uint8) -> uint8, rounding to nearest."""
    if image.dtype == np.uint8:
        return image
    return np.clip(np.rint(np.asarray(image, dtype=np.float64) * 255.0), 0, 255).astype(np.uint8)


# ----------------------------------------------------------------------------------------------------
# Depth preview
# ----------------------------------------------------------------------------------------------------

# A 9-stop perceptually ordered ramp (dark violet -> blue -> green -> yellow), linearly interpolated.
_COLORMAP_STOPS = np.array(
    [
        [68, 1, 84],
        [71, 44, 122],
        [59, 81, 139],
        [44, 113, 142],
        [33, 144, 141],
        [39, 173, 129],
        [92, 200, 99],
        [170, 220, 50],
        [253, 231, 37],
    ],
    dtype=np.float64,
)


def apply_colormap(values: np.ndarray) -> np.ndarray:
    """float [...] in [0, 1] -> uint8 [..., 3] on the built-in ramp (values clipped, NaN -> black)."""
    finite = np.isfinite(values)
    scaled = np.clip(np.where(finite, values, 0.0), 0.0, 1.0) * (len(_COLORMAP_STOPS) - 1)
    lower = np.minimum(np.floor(scaled).astype(np.int64), len(_COLORMAP_STOPS) - 2)
    fraction = (scaled - lower)[..., None]
    colors = _COLORMAP_STOPS[lower] * (1.0 - fraction) + _COLORMAP_STOPS[lower + 1] * fraction
    colors[~finite] = 0.0
    return np.rint(colors).astype(np.uint8)


def depth_to_color(
    depth: np.ndarray,
    valid: np.ndarray | None = None,
    percentiles: tuple[float, float] = (2.0, 98.0),
) -> np.ndarray:
    """Depth [H, W] (or [H, W, 1]) -> uint8 [H, W, 3]: near is bright, far is dark, invalid is black.

    The range is set by robust percentiles of the valid depths so that a few outliers do not wash out
    the preview. valid: optional bool [H, W]; non-finite and non-positive depths are always invalid.
    """
    depth = _squeeze_channel(np.asarray(depth, dtype=np.float64))
    mask = np.isfinite(depth) & (depth > 0)
    if valid is not None:
        mask &= _squeeze_channel(np.asarray(valid, dtype=bool))
    if not mask.any():
        return np.zeros((*depth.shape, 3), dtype=np.uint8)
    near, far = np.percentile(depth[mask], percentiles)
    span = max(far - near, 1e-12)
    normalised = np.where(mask, 1.0 - (depth - near) / span, np.nan)
    return apply_colormap(normalised)


def write_png(path: str | os.PathLike, image: np.ndarray, compress_level: int = 1) -> Path:
    """Atomically write uint8 [H, W, 3] (or float in [0, 1]) as PNG.

    compress_level 1 (of 0-9) encodes several times faster than PIL's default 6 for files only somewhat
    larger, which matters when a preview is written for every frame of a stream.
    """
    pil_image = Image.fromarray(image_to_uint8(np.asarray(image)))
    with atomic_output(path) as handle:
        pil_image.save(handle, format="PNG", compress_level=compress_level)
    return Path(path)


def write_depth_preview(
    path: str | os.PathLike, depth: np.ndarray, valid: np.ndarray | None = None
) -> Path:
    """Colour-mapped depth PNG (see depth_to_color)."""
    return write_png(path, depth_to_color(depth, valid))


# ----------------------------------------------------------------------------------------------------
# Point cloud (PLY)
# ----------------------------------------------------------------------------------------------------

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


def depth_to_world_points(depth: np.ndarray, extrinsic: np.ndarray, intrinsic: np.ndarray) -> np.ndarray:
    """Back-project a z-depth map to world points.

    depth: [H, W] (or [H, W, 1]); extrinsic: [3, 4] camera-from-world; intrinsic: [3, 3].
    Returns float64 [H, W, 3]. Pixel (row v, column u) is at image coordinates (u, v).
    """
    depth = _squeeze_channel(np.asarray(depth, dtype=np.float64))
    intrinsic = np.asarray(intrinsic, dtype=np.float64)
    height, width = depth.shape
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    camera_points = np.stack(
        [
            (u - intrinsic[0, 2]) / intrinsic[0, 0] * depth,
            (v - intrinsic[1, 2]) / intrinsic[1, 1] * depth,
            depth,
        ],
        axis=-1,
    )
    cam_to_world = invert_extrinsic(extrinsic)
    return camera_points @ cam_to_world[:3, :3].T + cam_to_world[:3, 3]


# ----------------------------------------------------------------------------------------------------
# Poses: quaternions, TUM trajectory
# ----------------------------------------------------------------------------------------------------


def invert_extrinsic(extrinsic: np.ndarray) -> np.ndarray:
    """[..., 3, 4] camera-from-world -> [..., 3, 4] world-from-camera (closed form R^T, -R^T t)."""
    extrinsic = np.asarray(extrinsic, dtype=np.float64)
    rotation_t = np.swapaxes(extrinsic[..., :3, :3], -1, -2)
    translation = -(rotation_t @ extrinsic[..., :3, 3:4])
    return np.concatenate([rotation_t, translation], axis=-1)


def quaternion_from_matrix(rotation: np.ndarray) -> np.ndarray:
    """[..., 3, 3] rotation -> [..., 4] unit quaternion (x, y, z, w) with w >= 0.

    Chooses, per matrix, the largest of the four quaternion components to divide by (Shepperd's method),
    so no branch divides by a near-zero number.
    """
    rotation = np.asarray(rotation, dtype=np.float64)
    m = rotation.reshape(-1, 3, 3)
    trace = m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]
    # 4 * component^2 for w, x, y, z respectively.
    squares = np.stack(
        [
            1.0 + trace,
            1.0 + m[:, 0, 0] - m[:, 1, 1] - m[:, 2, 2],
            1.0 - m[:, 0, 0] + m[:, 1, 1] - m[:, 2, 2],
            1.0 - m[:, 0, 0] - m[:, 1, 1] + m[:, 2, 2],
        ],
        axis=-1,
    )
    best = np.argmax(squares, axis=-1)
    quaternions = np.empty((len(m), 4))
    for row, (matrix, which) in enumerate(zip(m, best)):
        s = 2.0 * np.sqrt(max(squares[row, which], 1e-300))
        if which == 0:
            w = s / 4
            x = (matrix[2, 1] - matrix[1, 2]) / s
            y = (matrix[0, 2] - matrix[2, 0]) / s
            z = (matrix[1, 0] - matrix[0, 1]) / s
        elif which == 1:
            x = s / 4
            w = (matrix[2, 1] - matrix[1, 2]) / s
            y = (matrix[0, 1] + matrix[1, 0]) / s
            z = (matrix[0, 2] + matrix[2, 0]) / s
        elif which == 2:
            y = s / 4
            w = (matrix[0, 2] - matrix[2, 0]) / s
            x = (matrix[0, 1] + matrix[1, 0]) / s
            z = (matrix[1, 2] + matrix[2, 1]) / s
        else:
            z = s / 4
            w = (matrix[1, 0] - matrix[0, 1]) / s
            x = (matrix[0, 2] + matrix[2, 0]) / s
            y = (matrix[1, 2] + matrix[2, 1]) / s
        quaternions[row] = (x, y, z, w)
    quaternions /= np.linalg.norm(quaternions, axis=-1, keepdims=True)
    quaternions[quaternions[:, 3] < 0] *= -1.0
    return quaternions.reshape(*rotation.shape[:-2], 4)


def matrix_from_quaternion(quaternion: np.ndarray) -> np.ndarray:
    """[..., 4] quaternion (x, y, z, w), any non-zero norm -> [..., 3, 3] rotation."""
    q = np.asarray(quaternion, dtype=np.float64)
    x, y, z, w = np.moveaxis(q, -1, 0)
    s = 2.0 / np.sum(q * q, axis=-1)
    return np.stack(
        [
            np.stack([1 - s * (y * y + z * z), s * (x * y - z * w), s * (x * z + y * w)], axis=-1),
            np.stack([s * (x * y + z * w), 1 - s * (x * x + z * z), s * (y * z - x * w)], axis=-1),
            np.stack([s * (x * z - y * w), s * (y * z + x * w), 1 - s * (x * x + y * y)], axis=-1),
        ],
        axis=-2,
    )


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
    cam_to_world = invert_extrinsic(extrinsics)
    quaternions = quaternion_from_matrix(cam_to_world[:, :, :3])
    lines = ["# timestamp tx ty tz qx qy qz qw (camera-to-world, OpenCV camera axes)"]
    for stamp, pose, quaternion in zip(timestamps, cam_to_world, quaternions):
        values = [stamp, *pose[:, 3], *quaternion]
        lines.append(" ".join(f"{value:.9g}" for value in values))
    with atomic_output(path) as handle:
        handle.write(("\n".join(lines) + "\n").encode("ascii"))
    return Path(path)


def read_tum(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM trajectory. Returns (timestamps float64 [N], camera-to-world float64 [N, 4, 4])."""
    rows = []
    for line_number, line in enumerate(Path(path).read_text().splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        values = line.split()
        if len(values) != 8:
            raise ValueError(f"{path}:{line_number}: expected 8 numbers, got {len(values)}")
        rows.append([float(value) for value in values])
    data = np.array(rows, dtype=np.float64).reshape(-1, 8)
    poses = np.tile(np.eye(4), (len(data), 1, 1))
    poses[:, :3, :3] = matrix_from_quaternion(data[:, 4:8])
    poses[:, :3, 3] = data[:, 1:4]
    return data[:, 0], poses


# ----------------------------------------------------------------------------------------------------
# Intrinsics JSON
# ----------------------------------------------------------------------------------------------------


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


# ----------------------------------------------------------------------------------------------------
# GLB (optional, needs trimesh)
# ----------------------------------------------------------------------------------------------------

# glTF viewers treat +y as up and look down -z; OpenCV has y down and z forward. Rotating 180 degrees
# about x shows the scene upright without mirroring it.
OPENCV_TO_GLTF = np.diag([1.0, -1.0, -1.0])


def camera_frustum_segments(
    extrinsic: np.ndarray, intrinsic: np.ndarray, image_size: tuple[int, int], scale: float
) -> np.ndarray:
    """Line segments of a camera's viewing pyramid in world coordinates: float64 [8, 2, 3].

    Four edges from the centre to the image corners at depth ``scale`` and the four sides of that
    image rectangle.
    """
    width, height = image_size
    corners_uv = np.array([[0, 0], [width - 1, 0], [width - 1, height - 1], [0, height - 1]], dtype=np.float64)
    k_inv = np.linalg.inv(np.asarray(intrinsic, dtype=np.float64))
    rays = np.concatenate([corners_uv, np.ones((4, 1))], axis=1) @ k_inv.T
    cam_to_world = invert_extrinsic(extrinsic)
    corners = (rays * scale) @ cam_to_world[:3, :3].T + cam_to_world[:3, 3]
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

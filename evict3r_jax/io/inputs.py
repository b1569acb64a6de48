"""Where frames come from: discovery of a folder, a glob pattern, an image or a video, and decoding.

Nothing here decodes pixels before they are needed: ``list_frames`` reads no image data, and
``iter_source_images`` hands out one loader per frame. ``InputError`` is the error for every problem with
the user's input; its message names the offending file or option.
"""

from __future__ import annotations

import glob as globlib
import logging
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

from PIL import Image, ImageOps

logger = logging.getLogger(__name__)


IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".ppm", ".pgm")
VIDEO_EXTENSIONS = (
    ".mp4", ".mov", ".avi", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg", ".wmv", ".flv", ".gif",
    ".mts", ".m2ts", ".ts", ".3gp", ".ogv",
)


class InputError(ValueError):
    """A problem with the user's input (path, file contents or option); the message names the culprit."""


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


def _bomb_message(path: Path, error: Exception) -> str:
    return (f"image {path} declares more pixels than an image file of a camera holds (a decompression bomb?): "
            f"{error}")


def load_image(path: Path) -> Image.Image:
    """Decode an image file fully (PIL is lazy, so force it here to catch truncated files now). An animated GIF
    or a multi-page TIFF gives its first frame."""
    try:
        image = Image.open(path)
        image.load()
        # A camera's EXIF orientation says how to show the pixels; a user expects the frame the way a viewer
        # shows it (upstream feeds the stored pixels, sideways for a phone held upright).
        return ImageOps.exif_transpose(image) if _exif_orientation(image) not in (None, 1) else image
    except FileNotFoundError as error:
        raise InputError(f"image {path} does not exist") from error
    except Image.DecompressionBombError as error:
        raise InputError(_bomb_message(path, error)) from None
    except (OSError, ValueError, SyntaxError) as error:
        # UnidentifiedImageError is an OSError; truncated data raises OSError or SyntaxError.
        raise InputError(f"image {path} is corrupt or unreadable: {error}") from error


EXIF_ORIENTATION = 0x0112
EXIF_TRANSPOSED = (5, 6, 7, 8)   # orientations that swap width and height


def _exif_orientation(image: Image.Image) -> int | None:
    try:
        return image.getexif().get(EXIF_ORIENTATION)
    except Exception:  # noqa: BLE001 - a damaged EXIF block: show the stored pixels
        return None


def read_image_size(path: Path) -> tuple[int, int]:
    """(width, height) from the header only, as shown: after the EXIF orientation."""
    try:
        with Image.open(path) as image:
            width, height = image.size
            return (height, width) if _exif_orientation(image) in EXIF_TRANSPOSED else (width, height)
    except FileNotFoundError as error:
        raise InputError(f"image {path} does not exist") from error
    except Image.DecompressionBombError as error:  # raised by the header alone: nothing was decoded
        raise InputError(_bomb_message(path, error)) from None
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
    path: Path, stride: int = 1, max_frames: int | None = None, start: int = 0
) -> Iterator[tuple[int, Image.Image]]:
    """Decode a video lazily. Yields (decoded frame number, RGB PIL image) for every ``stride``-th frame, from
    the ``start``-th kept one on (``max_frames`` counts from the first kept frame, as without ``start``).

    Frames between the kept ones, and the kept ones before ``start``, are still decoded (inter-coded video needs
    them; seeking lands on keyframes, not on exact frames) but not converted.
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
                kept += 1
                if kept > start:
                    yield frame_number, video_frame.to_image()
                if max_frames is not None and kept >= max_frames:
                    return
        except av.FFmpegError as error:
            raise InputError(
                f"video {path} is unreadable at frame {frame_number + 1}: {error}"
            ) from error
        if frame_number < 0:
            raise InputError(f"video {path} has no decodable frames")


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


def iter_source_images(
    source: FrameSource, stride: int, max_frames: int | None, start: int = 0
) -> Iterator[tuple[int, str, Path, Callable[[], Image.Image]]]:
    """Yields (source index, name, file, loader) for every stride-th frame, at most max_frames of them, skipping
    the first ``start``, so that images are decoded only when needed (a video is decoded as it is iterated)."""
    if source.kind == "images":
        selected = list(enumerate(source.paths))[::stride]
        if max_frames is not None:
            selected = selected[:max_frames]
        for source_index, path in selected[start:]:
            yield source_index, path.stem, path, (lambda p=path: load_image(p))
    else:
        path = source.video_path
        for frame_number, image in iter_video_images(path, stride, max_frames, start):
            yield frame_number, f"{path.stem}_{frame_number:06d}", path, (lambda im=image: im)

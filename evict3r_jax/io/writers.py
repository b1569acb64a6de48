"""Atomic file writing and the per-frame outputs: JSON, frame npz, PNG and colour-mapped depth previews.

Every writer writes atomically: the bytes go to a hidden temporary file in the destination folder, which
is then renamed over the destination, so an interrupted run never leaves a half-written file behind.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from pathlib import Path
from typing import Any, BinaryIO, Iterator

import numpy as np
from PIL import Image


FRAME_NPZ_KEYS = (
    "depth",
    "depth_conf",
    "world_points",
    "world_points_conf",
    "pose_enc",
    "extrinsic",
    "intrinsic",
)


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
    except BaseException as error:
        with contextlib.suppress(OSError):
            os.unlink(handle.name)
        if isinstance(error, OSError) and error.filename is None and error.errno is not None:
            # A write into the open file (a full disk) does not say which file: name the destination.
            raise OSError(error.errno, error.strerror, str(destination)) from error
        raise


def to_jsonable(value: Any) -> Any:
    """json's ``default=``: numpy scalars and arrays as Python numbers and lists, paths as strings."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"cannot write {type(value).__name__} to JSON")


def write_json(path: str | os.PathLike, data: Any) -> Path:
    """Atomically write JSON (numpy arrays and scalars and Paths converted)."""
    text = json.dumps(data, indent=2, default=to_jsonable, allow_nan=True)
    with atomic_output(path) as handle:
        handle.write(text.encode("utf-8") + b"\n")
    return Path(path)


def read_json(path: str | os.PathLike) -> Any:
    return json.loads(Path(path).read_text(encoding="utf-8"))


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

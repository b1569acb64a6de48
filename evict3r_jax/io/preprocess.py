"""Frame preprocessing exactly as upstream ``load_and_preprocess_images`` prepares one image (spec B.9)."""

from __future__ import annotations

import numpy as np
from PIL import Image

from evict3r_jax.io.inputs import InputError


PATCH_SIZE = 14
DEFAULT_TARGET_SIZE = 518
PREPROCESS_MODES = ("crop", "pad")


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


SIXTEEN_BIT_MODES = ("I;16", "I;16L", "I;16B", "I;16N", "I")   # how PIL opens 16-bit grayscale PNGs and TIFFs
ALPHA_MODES = ("RGBA", "LA", "PA", "La", "RGBa")


def _to_8_bit(image: Image.Image) -> Image.Image:
    """16-bit grayscale scaled to 8 bits (v * 255 / 65535, rounded). Upstream's convert("RGB") clips such
    values at 255 instead, which turns a 16-bit frame almost white; scaling keeps the picture."""
    pixels = np.asarray(image, dtype=np.float64)
    return Image.fromarray(np.clip(np.rint(pixels * (255.0 / 65535.0)), 0, 255).astype(np.uint8), mode="L")


def to_rgb(image: Image.Image) -> Image.Image:
    """RGB image. Transparent pixels are composited on white first, as upstream does for mode "RGBA"; here also
    for the other ways an image carries alpha (grayscale + alpha, a palette with a transparent colour), which
    upstream's convert("RGB") would show as their hidden colour. 16-bit grayscale is scaled to 8 bits."""
    if image.mode in SIXTEEN_BIT_MODES:
        image = _to_8_bit(image)
    if image.mode in ALPHA_MODES or (image.mode == "P" and "transparency" in image.info):
        background = Image.new("RGBA", image.size, (255, 255, 255, 255))
        image = Image.alpha_composite(background, image.convert("RGBA"))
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

"""The lazy stream of preprocessed frames: sources (inputs.py) through preprocessing (preprocess.py)."""

from __future__ import annotations

import os
import queue
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, TypeVar

import numpy as np

from evict3r_jax.io.inputs import (
    FrameSource,
    InputError,
    _check_same_size,
    _check_stride_and_max,
    iter_source_images,
    list_frames,
)
from evict3r_jax.io.preprocess import DEFAULT_TARGET_SIZE, _check_mode_and_target, preprocess_image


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


def iter_frames(
    input: FrameSource | str | os.PathLike,
    *,
    mode: str = "crop",
    target: int = DEFAULT_TARGET_SIZE,
    stride: int = 1,
    max_frames: int | None = None,
    start: int = 0,
) -> Iterator[Frame]:
    """Lazily yield preprocessed frames, one at a time (the sequence is never held in memory).

    input: a FrameSource or anything ``list_frames`` accepts.
    stride: keep every stride-th source frame; max_frames: stop after this many kept frames.
    start: skip the first ``start`` kept frames without preprocessing them (a resumed stream); indices still
        count from the source's first kept frame.
    Raises InputError (naming the file) for an unreadable frame or one whose size differs from the first.
    """
    _check_mode_and_target(mode, target)
    _check_stride_and_max(stride, max_frames)
    source = input if isinstance(input, FrameSource) else list_frames(input)
    first: tuple[tuple[int, int], str] | None = None
    if int(start) != start or start < 0:
        raise InputError(f"option start must be an integer >= 0 (got {start!r})")
    images = iter_source_images(source, stride, max_frames, start)
    for index, (source_index, name, path, load) in enumerate(images, start):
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


T = TypeVar("T")
_END = object()


def read_ahead(items: Iterator[T], depth: int = 2) -> Iterator[T]:
    """``items`` pulled on a background thread, at most ``depth`` ahead, so decoding and preprocessing the next
    frame overlap the step instead of preceding it. The items come in order; an exception of the source is
    raised here, where its item would have come (bad input keeps its message). Closing this iterator (or
    leaving the loop) stops the thread after the item it is reading and closes the source."""
    ready: queue.Queue = queue.Queue(maxsize=depth)
    stop = threading.Event()

    def put(entry) -> bool:
        while not stop.is_set():
            try:
                ready.put(entry, timeout=0.05)
                return True
            except queue.Full:
                continue
        return False

    def work():
        try:
            for item in items:
                if not put((item, None)):
                    return
            put((_END, None))
        except BaseException as error:  # noqa: BLE001 - handed to the consumer
            put((_END, error))
        finally:
            close = getattr(items, "close", None)
            if close is not None:
                close()

    reader = threading.Thread(target=work, name="evict3r-reader", daemon=True)
    reader.start()
    try:
        while True:
            item, error = ready.get()
            if error is not None:
                raise error
            if item is _END:
                return
            yield item
    finally:
        stop.set()

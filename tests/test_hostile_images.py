"""Hostile and odd image files in an input folder: each is read as a user has it or refused with the file named
(InputError, which the tool turns into exit 2), never a traceback."""

from __future__ import annotations

import os
import struct
import zlib

import numpy as np
import pytest
from PIL import Image

from evict3r_jax import io as eio
from evict3r_jax.io import InputError


def frames_of(folder, target=56):
    return list(eio.iter_frames(folder, target=target))


def png_declaring(path, width, height):
    """A PNG whose header declares width x height pixels, with a few bytes of data (a decompression bomb)."""
    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)
    header = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(b"\0" * 64))
                     + chunk(b"IEND", b""))
    return path


def rgb(width=64, height=48, seed=0):
    return Image.fromarray(np.random.default_rng(seed).integers(0, 255, (height, width, 3), dtype=np.uint8))


def test_a_decompression_bomb_is_refused_by_name_from_its_header(tmp_path):
    bomb = png_declaring(tmp_path / "bomb.png", 40000, 40000)
    with pytest.raises(InputError, match="bomb.png declares more pixels"):
        eio.check_frame_sizes(eio.list_frames(tmp_path))
    with pytest.raises(InputError, match="decompression bomb"):
        eio.load_image(bomb)


def test_a_truncated_png_and_jpeg_are_refused_by_name(tmp_path):
    for suffix in ("png", "jpg"):
        folder = tmp_path / suffix
        folder.mkdir()
        path = folder / f"cut.{suffix}"
        rgb(640, 480).save(path)
        path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])   # the header intact, the data cut
        assert eio.check_frame_sizes(eio.list_frames(folder)) == (640, 480)
        with pytest.raises(InputError, match=f"cut.{suffix} is corrupt or unreadable"):
            frames_of(folder)


def test_a_1x1_image_is_read(tmp_path):
    Image.new("RGB", (1, 1), (200, 10, 10)).save(tmp_path / "dot.png")
    (frame,) = frames_of(tmp_path)
    assert np.isfinite(frame.image).all() and frame.image.shape[-1] == 3


def test_an_image_far_larger_than_the_input_is_downscaled(tmp_path):
    rgb(4000, 3000).save(tmp_path / "big.jpg")
    (frame,) = frames_of(tmp_path, target=56)
    assert max(frame.image.shape[:2]) == 56


@pytest.mark.parametrize("mode", ["CMYK", "P", "LA", "I;16"])
def test_cmyk_palette_and_other_modes_are_read_as_rgb(tmp_path, mode):
    image = rgb().convert("RGB")
    image = image.convert("L").convert(mode) if mode == "I;16" else image.convert(mode)
    image.save(tmp_path / ("x.jpg" if mode == "CMYK" else "x.png"))
    (frame,) = frames_of(tmp_path)
    assert frame.image.shape[-1] == 3 and np.isfinite(frame.image).all()


def test_an_animated_gif_and_a_multipage_tiff_give_their_first_frame(tmp_path):
    pages = [rgb(seed=s) for s in range(3)]
    pages[0].save(tmp_path / "anim.gif", save_all=True, append_images=pages[1:])
    pages[0].save(tmp_path / "pages.tiff", save_all=True, append_images=pages[1:])
    for name in ("anim.gif", "pages.tiff"):
        first = np.asarray(eio.load_image(tmp_path / name).convert("RGB"))
        reference = np.asarray(Image.open(tmp_path / name).convert("RGB"))   # PIL's frame 0
        np.testing.assert_array_equal(first, reference)


def test_a_symlink_loop_in_the_folder_is_passed_over(tmp_path):
    rgb().save(tmp_path / "a.png")
    os.symlink(tmp_path / "loop1.png", tmp_path / "loop2.png")
    os.symlink(tmp_path / "loop2.png", tmp_path / "loop1.png")
    source = eio.list_frames(tmp_path)
    assert [p.name for p in source.paths] == ["a.png"]
    assert len(frames_of(tmp_path)) == 1

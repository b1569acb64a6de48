"""Tests of the built-in synthetic example: determinism, conventions, and that its depth, intrinsics and
extrinsics agree with each other (back-project one frame, re-project into the next)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from evict3r_jax import example, geometry
from evict3r_jax import io as eio

SMALL = (112, 84)  # multiples of 14, 4:3 like the default 518x392


@pytest.fixture(scope="module")
def sequence() -> example.ExampleSequence:
    return example.make_example(6, SMALL)


def test_deterministic():
    first = example.make_example(3, (56, 42))
    second = example.make_example(3, (56, 42))
    for name in ("images", "depths", "intrinsics", "extrinsics"):
        assert np.array_equal(getattr(first, name), getattr(second, name)), name
    # A longer sequence starts with the same frames: frames depend only on their index.
    longer = example.make_example(5, (56, 42))
    assert np.array_equal(longer.images[:3], first.images)


def test_shapes_dtypes_and_conventions(sequence):
    width, height = SMALL
    assert sequence.images.shape == (6, height, width, 3) and sequence.images.dtype == np.float32
    assert sequence.depths.shape == (6, height, width) and sequence.depths.dtype == np.float32
    assert sequence.intrinsics.shape == (6, 3, 3) and sequence.extrinsics.shape == (6, 3, 4)
    assert 0.0 <= sequence.images.min() and sequence.images.max() <= 1.0
    np.testing.assert_array_equal(np.rint(sequence.images * 255) / 255, sequence.images.astype(np.float64))
    assert np.all(sequence.depths > 0) and np.all(np.isfinite(sequence.depths))
    # world = first camera; cx = W/2, cy = H/2
    np.testing.assert_allclose(sequence.extrinsics[0], np.eye(4)[:3], atol=1e-6)
    np.testing.assert_allclose(sequence.intrinsics[:, 0, 2], width / 2)
    np.testing.assert_allclose(sequence.intrinsics[:, 1, 2], height / 2)
    rotations = sequence.extrinsics[:, :, :3].astype(np.float64)
    np.testing.assert_allclose(rotations @ np.swapaxes(rotations, 1, 2), np.tile(np.eye(3), (6, 1, 1)), atol=1e-5)
    np.testing.assert_allclose(np.linalg.det(rotations), 1.0, atol=1e-5)
    # The camera moves, smoothly: every step is of similar length, and images are textured.
    centres = -np.einsum("nji,nj->ni", rotations, sequence.extrinsics[:, :, 3])
    steps = np.linalg.norm(np.diff(centres, axis=0), axis=-1)
    assert steps.min() > 0.05 and steps.max() < 2.0 * steps.min()
    assert sequence.images.std(axis=(1, 2)).min() > 0.05


def bilinear(image: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    u0, v0 = np.floor(u).astype(int), np.floor(v).astype(int)
    fu, fv = u - u0, v - v0
    if image.ndim == 3:  # broadcast the weights over colour channels
        fu, fv = fu[:, None], fv[:, None]
    top = image[v0, u0] * (1 - fu) + image[v0, u0 + 1] * fu
    bottom = image[v0 + 1, u0] * (1 - fu) + image[v0 + 1, u0 + 1] * fu
    return top * (1 - fv) + bottom * fv


def test_depth_and_cameras_agree_across_frames(sequence):
    """Back-project frame 0's depth to the world and re-project into frame 1: the points land where
    frame 1's depth says (the room is convex, so nothing is occluded)."""
    height, width = sequence.depths.shape[1:]
    k = sequence.intrinsics[0].astype(np.float64)
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    depth0 = sequence.depths[0].astype(np.float64)
    camera0 = np.stack([(u - k[0, 2]) / k[0, 0] * depth0, (v - k[1, 2]) / k[1, 1] * depth0, depth0], axis=-1)
    r0, t0 = sequence.extrinsics[0, :, :3].astype(np.float64), sequence.extrinsics[0, :, 3].astype(np.float64)
    world = (camera0 - t0) @ r0  # x_world = R^T (x_cam - t)
    unprojected = geometry.unproject_depth(depth0, sequence.extrinsics[0].astype(np.float64), k)
    np.testing.assert_allclose(world, unprojected, atol=1e-5)

    r1, t1 = sequence.extrinsics[1, :, :3].astype(np.float64), sequence.extrinsics[1, :, 3].astype(np.float64)
    camera1 = world @ r1.T + t1
    z1 = camera1[..., 2]
    u1 = k[0, 0] * camera1[..., 0] / z1 + k[0, 2]
    v1 = k[1, 1] * camera1[..., 1] / z1 + k[1, 2]
    inside = (z1 > 0) & (u1 >= 0) & (u1 < width - 1) & (v1 >= 0) & (v1 < height - 1)
    assert inside.mean() > 0.5  # consecutive frames overlap a lot
    sampled = bilinear(sequence.depths[1].astype(np.float64), u1[inside], v1[inside])
    relative_error = np.abs(sampled - z1[inside]) / z1[inside]
    # Bilinear sampling is exact on a plane's 1/z but not on z, and wrong across a room corner's crease;
    # both errors are small and rare. A wrong convention fails clearly: a transposed R or a c2w/w2c mix-up
    # gives a median error of 7-8 %, cx off by one pixel 0.7 %.
    assert np.median(relative_error) < 1e-3
    assert np.percentile(relative_error, 99) < 1e-2
    # And the colour seen there matches too (same surface point, no lighting changes).
    colour0 = sequence.images[0][inside]
    colour1 = bilinear(sequence.images[1].astype(np.float64), u1[inside], v1[inside])
    assert np.median(np.abs(colour0 - colour1)) < 0.03


def test_write_example_reads_back_like_a_user_folder(tmp_path):
    files = example.write_example(tmp_path / "example", n_frames=4, size=(56, 42))
    sequence = example.make_example(4, (56, 42))
    source = eio.list_frames(files.folder)
    assert source.paths == files.frames
    assert [p.name for p in source.paths] == [f"frame_{i:04d}.png" for i in range(4)]
    # Crop-mode preprocessing at the frames' own width is the identity: ground truth aligns with the
    # model's input pixels.
    frames = list(eio.iter_frames(source, mode="crop", target=56))
    np.testing.assert_array_equal(np.stack([f.image for f in frames]), sequence.images)

    truth = example.read_example_ground_truth(files.folder)
    np.testing.assert_array_equal(truth["depth"], sequence.depths)
    np.testing.assert_array_equal(truth["extrinsic"], sequence.extrinsics)
    np.testing.assert_array_equal(truth["intrinsic"], sequence.intrinsics)
    assert list(truth["names"]) == list(sequence.names)

    _, cam_to_world = eio.read_tum(files.trajectory_tum)
    np.testing.assert_allclose(np.linalg.inv(cam_to_world)[:, :3], sequence.extrinsics, atol=1e-6)

    record = json.loads(files.ground_truth_json.read_text())
    assert record["image_width"] == 56 and record["image_height"] == 42 and len(record["frames"]) == 4
    np.testing.assert_allclose(record["frames"][2]["extrinsic"], sequence.extrinsics[2], atol=1e-7)


def test_bad_frame_count():
    with pytest.raises(ValueError, match="n_frames"):
        example.make_example(0)

"""The procedural scene generator: determinism, exact and consistent ground truth, occlusion, paths, sizes."""

import numpy as np
import pytest

from evict3r_jax import geometry, scenes


def test_same_seed_same_sequence_and_other_seed_another():
    a = scenes.random_sequence(5, 3, (56, 42))
    b = scenes.random_sequence(5, 3, (56, 42))
    c = scenes.random_sequence(6, 3, (56, 42))
    for key in ("images", "depths", "world_points", "extrinsics", "intrinsics"):
        np.testing.assert_array_equal(getattr(a, key), getattr(b, key))
    assert not np.array_equal(a.images, c.images)


@pytest.mark.parametrize("path", scenes.PATHS)
def test_ground_truth_is_consistent(path):
    seq = scenes.render_sequence(scenes.random_scene(11), 4, (70, 42), path=path, shake=0.01, span=0.3)
    assert seq.images.shape == (4, 42, 70, 3) and seq.depths.shape == (4, 42, 70)
    assert seq.valid.all() and np.isfinite(seq.world_points).all() and (seq.depths > 0).all()
    np.testing.assert_allclose(seq.extrinsics[0], np.eye(4)[:3], atol=1e-6)  # world = first camera
    for i in range(4):
        points = geometry.unproject_depth(seq.depths[i].astype(np.float64), seq.extrinsics[i].astype(np.float64),
                                          seq.intrinsics[i].astype(np.float64))
        np.testing.assert_allclose(points, seq.world_points[i], atol=1e-4)
    # Frame 0's points seen from frame 1 land on frame 1's depth wherever they are visible there.
    ext, K = seq.extrinsics[1].astype(np.float64), seq.intrinsics[1].astype(np.float64)
    cam = seq.world_points[0].reshape(-1, 3) @ ext[:3, :3].T + ext[:3, 3]
    u = np.rint(cam[:, 0] / cam[:, 2] * K[0, 0] + K[0, 2]).astype(int)
    v = np.rint(cam[:, 1] / cam[:, 2] * K[1, 1] + K[1, 2]).astype(int)
    inside = (cam[:, 2] > 0) & (u >= 0) & (u < 70) & (v >= 0) & (v < 42)
    if inside.sum() > 50:
        rel = np.abs(seq.depths[1][v[inside], u[inside]] - cam[inside, 2]) / cam[inside, 2]
        assert np.mean(rel < 0.03) > 0.7


def test_obstacles_occlude_the_room():
    scene = next(s for s in map(scenes.random_scene, range(50)) if len(s.boxes) and len(s.pillars))
    seq = scenes.render_sequence(scene, 2, (56, 42), path="orbit")
    origin = seq.room_from_camera[0, :3, 3]
    box_centre = scene.boxes[0, :3]
    ray = (box_centre - origin)[None]
    t, _, _, _, surface = scenes.cast_rays(scene, origin, ray)
    room_t = scenes._room_hits(scene.half_extent, origin, ray)[0]
    assert surface[0] >= 6 and t[0] < room_t[0]  # the box is hit before the wall behind it
    for pose in seq.room_from_camera:
        assert scenes._free(scene, pose[:3, 3])


def test_scenes_vary():
    drawn = [scenes.random_scene(s) for s in range(20)]
    assert len({tuple(np.round(s.half_extent, 3)) for s in drawn}) == 20
    assert {len(s.boxes) for s in drawn} >= {0, 1, 2}
    assert len({scenes.random_sequence(s, 2, (28, 28)).path for s in range(20)}) == len(scenes.PATHS)


def test_bad_path_and_span_are_errors():
    scene = scenes.random_scene(0)
    with pytest.raises(ValueError, match="unknown camera path"):
        scenes.camera_path(scene, 3, "spiral")
    with pytest.raises(ValueError, match="span"):
        scenes.camera_path(scene, 3, "walk", span=0.0)

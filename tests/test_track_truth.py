"""Ground-truth tracks (evict3r_jax.track_truth): frame 0 is the queries, projection agrees with the scenes'
own ground truth (world points, depth, cameras), and visibility follows occlusion and the image bounds."""

from types import SimpleNamespace

import numpy as np
import pytest

from evict3r_jax import geometry, scenes, track_truth

SIZE = (112, 84)


@pytest.fixture(scope="module")
def sequence():
    return scenes.random_sequence(5, 12, SIZE)


def test_frame_0_is_the_queries_all_visible(sequence):
    queries = np.concatenate([track_truth.grid_queries((84, 112), 6),
                              track_truth.random_queries(np.random.default_rng(0), (84, 112), 20),
                              [[0.0, 0.0], [111.0, 83.0]]]).astype(np.float32)
    truth = track_truth.ground_truth_tracks(sequence, queries)
    assert truth.tracks.shape == (12, len(queries), 2) and truth.visible.shape == (12, len(queries))
    np.testing.assert_array_equal(truth.tracks[0], queries)
    assert truth.visible[0].all() and truth.inside[0].all()
    # The round trip through the world point lands on the query too (not only by the frame-0 assignment).
    xy, z = track_truth.project(truth.world_points, sequence.extrinsics[0], sequence.intrinsics[0])
    np.testing.assert_allclose(xy, queries, atol=1e-3)
    np.testing.assert_allclose(z, truth.depth[0], rtol=1e-6)


def test_world_points_of_integer_queries_are_the_scenes_world_points(sequence):
    pixels = np.array([[3, 5], [56, 42], [110, 80], [20, 70]])
    truth = track_truth.ground_truth_tracks(sequence, pixels.astype(np.float32))
    np.testing.assert_allclose(truth.world_points, sequence.world_points[0][pixels[:, 1], pixels[:, 0]],
                               rtol=0, atol=1e-4)


def test_projection_matches_the_scenes_cameras(sequence):
    """A pixel of frame t with its world point from the scene's ground truth projects back onto itself at the
    ground-truth depth (extrinsic = camera-from-world [3, 4], OpenCV intrinsics, integer pixel centres)."""
    rng = np.random.default_rng(1)
    for t in (0, 4, 11):
        v, u = rng.integers(0, 84, 30), rng.integers(0, 112, 30)
        xy, z = track_truth.project(sequence.world_points[t][v, u].astype(np.float64), sequence.extrinsics[t],
                                    sequence.intrinsics[t])
        np.testing.assert_allclose(xy, np.stack([u, v], -1), atol=2e-3)
        np.testing.assert_allclose(z, sequence.depths[t][v, u], rtol=1e-5)
        # and the scene's extrinsics are what geometry.unproject_depth inverts
        np.testing.assert_allclose(geometry.unproject_depth(sequence.depths[t].astype(np.float64),
                                                            sequence.extrinsics[t].astype(np.float64),
                                                            sequence.intrinsics[t].astype(np.float64))[v, u],
                                   sequence.world_points[t][v, u], atol=1e-4)


def test_visible_tracks_land_on_their_own_surface(sequence):
    """Where the truth says a point is visible, frame t's ground-truth world point at the tracked pixel is that
    point (within the pixel's footprint); where it says occluded, frame t sees something nearer."""
    truth = track_truth.ground_truth_tracks(sequence, track_truth.grid_queries((84, 112), 10))
    assert 0.2 < truth.visible[1:].mean() < 1.0  # the camera moves: some points leave or hide
    t, q = np.nonzero(truth.visible)
    x, y = np.rint(truth.tracks[t, q]).astype(int).T
    gap = np.linalg.norm(sequence.world_points[t, y, x] - truth.world_points[q], axis=-1) / sequence.depths[t, y, x]
    assert np.median(gap) < 0.01 and gap.max() < 0.05
    t, q = np.nonzero(truth.inside & ~truth.visible)
    x, y = np.rint(truth.tracks[t, q]).astype(int).T
    assert np.all(sequence.depths[t, y, x] < truth.depth[t, q])


def test_occlusion_and_leaving_the_image_on_a_made_up_sequence():
    """A wall at depth 2 seen by a camera that moves right; frame 2 puts an occluder in front of the left half."""
    h, w = 40, 60
    k = geometry.intrinsic_matrix(50.0, 50.0, w / 2, h / 2)
    wall = np.full((h, w), 2.0)
    extrinsics = np.tile(np.eye(4)[:3], (3, 1, 1))
    extrinsics[1, 0, 3] = -0.4   # camera-from-world: the camera moves +0.4 in x, the image content moves left
    occluded = wall.copy()
    occluded[:, : w // 2] = 1.0
    seq = SimpleNamespace(depths=np.stack([wall, wall, occluded]), extrinsics=extrinsics,
                          intrinsics=np.tile(k, (3, 1, 1)))
    queries = np.array([[5.0, 20.0], [30.0, 20.0], [55.0, 10.0], [15.0, 30.0]], np.float32)
    truth = track_truth.ground_truth_tracks(seq, queries)
    np.testing.assert_allclose(truth.tracks[1], queries - [10.0, 0.0], atol=1e-5)  # 50 px * 0.4 m / 2 m
    assert truth.visible[1].tolist() == [False, True, True, True]                   # x = -5 left the image
    assert truth.inside[1].tolist() == [False, True, True, True]
    assert truth.visible[2].tolist() == [False, True, True, False]                 # behind the occluder
    assert truth.inside[2].all()


def test_queries_outside_frame_0_are_an_error(sequence):
    with pytest.raises(ValueError, match="inside frame 0"):
        track_truth.ground_truth_tracks(sequence, np.array([[112.5, 3.0]]))

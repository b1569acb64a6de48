"""Each reader against a tiny fake tree in its upstream layout, including broken trees."""

import shutil

import numpy as np
import pytest
from PIL import Image

from evict3r_jax.eval import datasets
from evict3r_jax.eval.datasets import DATASET_DIRS, DatasetLayoutError
from evict3r_jax.eval.fake_data import ROOM_MAX, ROOM_MIN, write_fake_datasets


@pytest.fixture(scope="module")
def fake(tmp_path_factory):
    root = tmp_path_factory.mktemp("fake_eval")
    return root, write_fake_datasets(root)


@pytest.fixture
def fake_copy(fake, tmp_path):
    """A private copy of the fake tree that a test may break."""
    root, truth = fake
    shutil.copytree(root, tmp_path / "data")
    return tmp_path / "data", truth


def dataset_root(root, name):
    return root / DATASET_DIRS[name]


def distance_to_room_walls(points):
    return np.minimum(np.abs(points - ROOM_MIN), np.abs(points - ROOM_MAX)).min(axis=-1)


# --- input sizes --------------------------------------------------------------------------------


@pytest.mark.parametrize("size, expected", [
    ((1024, 436), (518, 210)),  # Sintel
    ((1242, 375), (518, 154)),  # KITTI
    ((640, 480), (518, 378)),  # TUM: 388.5 rounds half to even, to 388
    ((96, 41), (518, 210)),  # the fake Sintel frames
])
def test_eval_input_size(size, expected):
    assert datasets.eval_input_size(*size) == expected


def test_square_inputs_are_rejected():
    with pytest.raises(ValueError, match="square"):
        datasets.eval_input_size(300, 300)


def test_video_depth_resizes_and_pose_crops(tmp_path):
    pixels = np.random.default_rng(0).integers(0, 256, size=(436, 1024, 3), dtype=np.uint8)
    Image.fromarray(pixels).save(tmp_path / "frame.png")
    resized = datasets.load_eval_image(tmp_path / "frame.png", crop=False)
    cropped = datasets.load_eval_image(tmp_path / "frame.png", crop=True)
    assert resized.shape == cropped.shape == (210, 518, 3)
    assert resized.dtype == np.float32 and 0.0 <= resized.min() and resized.max() <= 1.0
    long_side = np.asarray(Image.fromarray(pixels).resize((518, 221), Image.Resampling.LANCZOS)) / 255.0
    np.testing.assert_allclose(cropped, long_side[5:215], atol=1e-6)  # rows 110-105 .. 110+105
    assert not np.allclose(resized, cropped)


# --- 7-Scenes ------------------------------------------------------------------------------------


def test_7scenes_sequences_from_test_splits(fake):
    root, _ = fake
    assert datasets.list_7scenes_sequences(dataset_root(root, "7scenes")) == [
        "chess/seq-03", "stairs/seq-01", "stairs/seq-04"]


def test_7scenes_view_geometry(fake):
    root, truth = fake
    sequence = datasets.load_7scenes_sequence(dataset_root(root, "7scenes"), "stairs/seq-04", kf_every=2)
    fake_sequence = truth["7scenes"]["stairs/seq-04"]
    assert sequence.frame_ids == ("000000", "000002", "000004")
    assert sequence.images.shape == (3, 392, 518, 3) and sequence.images.dtype == np.float32
    assert sequence.gt_world_points.shape == (3, 392, 518, 3)
    np.testing.assert_allclose(sequence.cam_to_world, fake_sequence.cam_to_world[::2], atol=1e-8)
    # 640x480 -> 522x392 (scale 392/480), then columns 2:520; principal point in pixel-centre terms.
    scale = 392 / 480
    expected_cx = (320 + 0.5) * scale - 0.5 * (640 * scale - 522) - 0.5 - 2
    expected_cy = (240 + 0.5) * scale - 0.5
    np.testing.assert_allclose(sequence.intrinsics[0], [[525 * scale, 0, expected_cx],
                                                        [0, 525 * scale, expected_cy], [0, 0, 1]], rtol=1e-6)
    # RGB: Lanczos to 522x392, then the same window.
    source = Image.open(fake_sequence.image_files[0])
    expected = np.asarray(source.resize((522, 392), Image.Resampling.LANCZOS).crop((2, 0, 520, 392))) / 255.0
    np.testing.assert_allclose(sequence.images[0], expected, atol=1e-6)
    # Unprojected with the updated intrinsics and c2w poses, GT points land on the room's walls
    # (up to mm depth quantisation and the nearest-neighbour depth resampling).
    # Depth: cv2-style nearest resampling (source index floor(dst * 640 / 522)) then the window,
    # in millimetres as written.
    rows = np.floor(np.arange(392) * (480 / 392)).astype(int)
    cols = np.floor((np.arange(518) + 2) * (640 / 522)).astype(int)
    expected_depth = np.round(fake_sequence.depth[0][rows[:, None], cols[None, :]] * 1000) / 1000
    np.testing.assert_allclose(sequence.depth[0], expected_depth, atol=1e-6)
    # Unprojected with the updated intrinsics and c2w poses, GT points land on the room's walls, up to
    # mm quantisation and the sub-pixel offset that nearest resampling leaves against the intrinsics.
    wall_distance = distance_to_room_walls(sequence.gt_world_points[sequence.gt_valid])
    assert np.median(wall_distance) < 3e-3 and np.mean(wall_distance < 0.02) > 0.99


def test_7scenes_depth_sentinels_and_caps(fake_copy):
    root, _ = fake_copy
    path = dataset_root(root, "7scenes") / "chess" / "seq-03" / "frame-000000.depth.proj.png"
    raw = np.asarray(Image.open(path)).astype(np.uint16)
    raw[100:110, 100:110] = 65535  # raw Kinect sentinel
    raw[200:210, 200:210] = 12000  # 12 m: beyond the 10 m cap
    raw[300:310, 300:310] = 0
    Image.fromarray(raw).save(path)
    sequence = datasets.load_7scenes_sequence(dataset_root(root, "7scenes"), "chess/seq-03", kf_every=10)
    valid = sequence.gt_valid[0]
    # source rows/cols r map to about r * 392/480 (rows) and c * 522/640 - 2 (cols)
    for row, col in ((104, 104), (204, 204), (304, 304)):
        out_row, out_col = int(row * 392 / 480), int(col * 522 / 640) - 2
        assert not valid[out_row, out_col] and sequence.depth[0, out_row, out_col] == 0.0
    assert valid.mean() > 0.99


def test_7scenes_missing_file_is_named(fake_copy):
    root, _ = fake_copy
    (dataset_root(root, "7scenes") / "stairs" / "seq-01" / "frame-000002.depth.proj.png").unlink()
    with pytest.raises(DatasetLayoutError, match=r"frame-000002\.depth\.proj\.png"):
        datasets.load_7scenes_sequence(dataset_root(root, "7scenes"), "stairs/seq-01", kf_every=2)
    # a stride that skips the missing frame still loads
    datasets.load_7scenes_sequence(dataset_root(root, "7scenes"), "stairs/seq-01", kf_every=3)


def test_7scenes_missing_split_or_sequence_is_named(fake_copy):
    root, _ = fake_copy
    seven_scenes = dataset_root(root, "7scenes")
    shutil.rmtree(seven_scenes / "stairs" / "seq-04")
    with pytest.raises(DatasetLayoutError, match=r"stairs/seq-04"):
        datasets.list_7scenes_sequences(seven_scenes)
    (seven_scenes / "chess" / "TestSplit.txt").unlink()
    with pytest.raises(DatasetLayoutError, match=r"chess/TestSplit\.txt"):
        datasets.list_7scenes_sequences(seven_scenes)


def test_recon_densities_map_to_strides(fake):
    root, _ = fake
    assert datasets.RECON_KEYFRAME_STRIDES["7scenes"] == {"1x": 200, "2x": 100, "8x": 25}
    assert datasets.RECON_KEYFRAME_STRIDES["nrgbd"] == {"1x": 500, "2.5x": 200, "10x": 50}
    sequence = datasets.load_recon_sequence("7scenes", dataset_root(root, "7scenes"), "chess/seq-03", "8x")
    assert sequence.frame_ids == ("000000",)
    with pytest.raises(ValueError, match="densities"):
        datasets.load_recon_sequence("7scenes", dataset_root(root, "7scenes"), "chess/seq-03", "10x")
    assert datasets.list_recon_sequences("nrgbd", dataset_root(root, "nrgbd")) == ["kitchen", "whiteroom"]


# --- NRGBD ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("num_frames, kf_every, expected", [
    (6, 500, [0, 3]), (6, 2, [0, 2, 4]), (1000, 500, [0, 500]), (1000, 200, [0, 200, 400, 600, 800]),
    (1, 500, [0]),
])
def test_nrgbd_frame_indices(num_frames, kf_every, expected):
    assert datasets.nrgbd_frame_indices(num_frames, kf_every) == expected


def test_nrgbd_reader(fake):
    root, truth = fake
    sequence = datasets.load_nrgbd_sequence(dataset_root(root, "nrgbd"), "kitchen", kf_every=500)
    assert sequence.frame_ids == ("0", "3")
    # poses.txt is OpenGL; the reader returns OpenCV camera-to-world
    np.testing.assert_allclose(sequence.cam_to_world, truth["nrgbd"]["kitchen"].cam_to_world[[0, 3]], atol=1e-8)
    assert sequence.intrinsics[0, 0, 0] == pytest.approx(554.2562584220408 * 392 / 480, rel=1e-6)
    wall_distance = distance_to_room_walls(sequence.gt_world_points[sequence.gt_valid])
    assert np.median(wall_distance) < 3e-3 and np.mean(wall_distance < 0.02) > 0.99


def test_nrgbd_nan_pose_becomes_identity(fake_copy):
    root, _ = fake_copy
    poses_path = dataset_root(root, "nrgbd") / "kitchen" / "poses.txt"
    lines = poses_path.read_text().splitlines()
    lines[4:8] = ["nan nan nan nan"] * 4
    poses_path.write_text("\n".join(lines) + "\n")
    poses = datasets.read_nrgbd_poses(poses_path)
    # identity, then the same OpenGL -> OpenCV axis flip as every pose (upstream's order)
    np.testing.assert_array_equal(poses[1], np.diag([1.0, -1.0, -1.0, 1.0]))


def test_nrgbd_missing_files_are_named(fake_copy):
    root, _ = fake_copy
    scene = dataset_root(root, "nrgbd") / "whiteroom"
    (scene / "depth" / "depth3.png").unlink()
    with pytest.raises(DatasetLayoutError, match=r"depth3\.png"):
        datasets.load_nrgbd_sequence(dataset_root(root, "nrgbd"), "whiteroom", kf_every=500)
    scene = dataset_root(root, "nrgbd") / "kitchen"
    lines = (scene / "poses.txt").read_text().splitlines()
    (scene / "poses.txt").write_text("\n".join(lines[:8]) + "\n")  # 2 poses for 6 frames
    with pytest.raises(DatasetLayoutError, match="poses.txt has 2 poses"):
        datasets.load_nrgbd_sequence(dataset_root(root, "nrgbd"), "kitchen", kf_every=1)
    (scene / "poses.txt").unlink()
    with pytest.raises(DatasetLayoutError, match=r"kitchen/poses\.txt"):
        datasets.load_nrgbd_sequence(dataset_root(root, "nrgbd"), "kitchen", kf_every=1)


# --- Sintel ----------------------------------------------------------------------------------------


def test_sintel_sequence_lists(fake):
    root, _ = fake
    sintel = dataset_root(root, "sintel")
    assert len(datasets.list_sintel_sequences(sintel, "video_depth")) == 15  # every folder
    assert datasets.list_sintel_sequences(sintel, "pose") == list(datasets.SINTEL_POSE_SEQUENCES)
    assert len(datasets.SINTEL_POSE_SEQUENCES) == 14
    with pytest.raises(ValueError, match="unknown Sintel task"):
        datasets.list_sintel_sequences(sintel, "recon")


def test_sintel_depth_reader(fake):
    root, truth = fake
    sequence = datasets.load_sintel_depth_sequence(dataset_root(root, "sintel"), "bamboo_1")
    np.testing.assert_array_equal(sequence.gt_depth, truth["sintel"]["bamboo_1"].depth.astype(np.float32))
    assert [path.name for path in sequence.image_paths] == ["frame_0001.png", "frame_0002.png", "frame_0003.png"]
    assert sequence.images().shape == (3, 210, 518, 3)


def test_sintel_pose_reader(fake):
    root, truth = fake
    sequence = datasets.load_sintel_pose_sequence(dataset_root(root, "sintel"), "alley_2")
    np.testing.assert_allclose(sequence.gt_cam_to_world, truth["sintel"]["alley_2"].cam_to_world, atol=1e-12)
    np.testing.assert_array_equal(sequence.timestamps, [1.0, 2.0, 3.0])
    assert sequence.images().shape == (3, 210, 518, 3)


def test_sintel_missing_files_are_named(fake_copy):
    root, _ = fake_copy
    sintel = dataset_root(root, "sintel")
    (sintel / "training" / "depth" / "cave_2" / "frame_0002.dpt").unlink()
    with pytest.raises(DatasetLayoutError, match="frame_0002"):
        datasets.load_sintel_depth_sequence(sintel, "cave_2")
    shutil.rmtree(sintel / "training" / "camdata_left" / "cave_4")
    with pytest.raises(DatasetLayoutError, match=r"camdata_left/cave_4"):
        datasets.load_sintel_pose_sequence(sintel, "cave_4")
    shutil.rmtree(sintel / "training" / "final" / "temple_3")
    with pytest.raises(DatasetLayoutError, match="temple_3"):
        datasets.list_sintel_sequences(sintel, "pose")


def test_sintel_bad_tag(tmp_path):
    (tmp_path / "bad.dpt").write_bytes(np.array([1.0, 2.0, 3.0], "<f4").tobytes())
    with pytest.raises(ValueError, match="not a Sintel"):
        datasets.read_sintel_depth(tmp_path / "bad.dpt")


# --- KITTI ----------------------------------------------------------------------------------------


def test_kitti_reader(fake):
    root, truth = fake
    kitti = dataset_root(root, "kitti")
    drives = datasets.list_kitti_sequences(kitti)
    assert drives == ["2011_09_26_drive_0002_sync_02", "2011_09_26_drive_0005_sync_02"]
    sequence = datasets.load_kitti_depth_sequence(kitti, drives[0])
    assert [path.name for path in sequence.image_paths][0] == "0000000005.png"
    dense = truth["kitti"][drives[0]].depth
    valid = sequence.gt_depth > 0
    assert 0.2 < valid.mean() < 0.5 and np.all(sequence.gt_depth[~valid] == -1.0)
    np.testing.assert_allclose(sequence.gt_depth[valid], dense[valid], atol=1 / 512 + 1e-9)
    assert sequence.images().shape == (4, 154, 518, 3)


def test_kitti_missing_image_and_8bit_depth(fake_copy):
    root, _ = fake_copy
    kitti = dataset_root(root, "kitti")
    drive = "2011_09_26_drive_0005_sync_02"
    gt_path = kitti / datasets.KITTI_SUBDIR / "groundtruth_depth_gathered" / drive / "0000000006.png"
    Image.fromarray(np.full((39, 128), 7, np.uint8)).save(gt_path)
    with pytest.raises(ValueError, match="16-bit"):
        datasets.load_kitti_depth_sequence(kitti, drive)
    (kitti / datasets.KITTI_SUBDIR / "image_gathered" / drive / "0000000007.png").unlink()
    with pytest.raises(DatasetLayoutError, match="0000000007"):
        datasets.load_kitti_depth_sequence(kitti, drive)


# --- TUM-dynamics -----------------------------------------------------------------------------------


def test_tum_reader(fake):
    root, truth = fake
    tum = dataset_root(root, "tum")
    names = datasets.list_tum_sequences(tum)
    assert names == ["rgbd_dataset_freiburg3_sitting_static", "rgbd_dataset_freiburg3_walking_xyz"]
    sequence = datasets.load_tum_pose_sequence(tum, names[1])
    np.testing.assert_allclose(sequence.gt_cam_to_world, truth["tum"][names[1]].cam_to_world, atol=1e-8)
    np.testing.assert_allclose(np.diff(sequence.timestamps), 0.1, atol=1e-6)
    assert sequence.images().shape == (6, 378, 518, 3)


def test_tum_layout_errors(fake_copy):
    root, _ = fake_copy
    folder = dataset_root(root, "tum") / "rgbd_dataset_freiburg3_sitting_static"
    sorted((folder / "rgb_90").iterdir())[-1].unlink()
    with pytest.raises(DatasetLayoutError, match="5 images in rgb_90 but 6 poses"):
        datasets.load_tum_pose_sequence(dataset_root(root, "tum"), folder.name)
    (folder / "groundtruth_90.txt").unlink()
    with pytest.raises(DatasetLayoutError, match=r"groundtruth_90\.txt"):
        datasets.load_tum_pose_sequence(dataset_root(root, "tum"), folder.name)


def test_missing_dataset_root_is_named(tmp_path):
    with pytest.raises(DatasetLayoutError, match="image_gathered"):
        datasets.list_kitti_sequences(tmp_path / "kitti")


@pytest.mark.optional_xcheck
def test_depth_resampling_matches_opencv_nearest():
    cv2 = pytest.importorskip("cv2")
    depth = np.random.default_rng(1).uniform(0.1, 9.0, size=(480, 640)).astype(np.float32)
    for size in ((522, 392), (300, 200), (1000, 700)):
        expected = cv2.resize(depth, size, interpolation=cv2.INTER_NEAREST)
        np.testing.assert_array_equal(datasets._resize_nearest(depth, size), expected)

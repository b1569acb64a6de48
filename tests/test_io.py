"""Tests of evict3r_jax.io: input discovery, preprocessing (incl. parity with upstream), bad inputs and
every output format written and read back."""

from __future__ import annotations

import importlib.util
import os
import sys
import types
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from scipy.spatial.transform import Rotation

from evict3r_jax import io as eio


# ----------------------------------------------------------------------------------------------------
# helpers
# ----------------------------------------------------------------------------------------------------


def random_rgb(width: int, height: int, seed: int = 0) -> Image.Image:
    rng = np.random.default_rng(seed)
    return Image.fromarray(rng.integers(0, 256, (height, width, 3), dtype=np.uint8), "RGB")


def save_frames(folder: Path, names: list[str], size=(64, 48)) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for index, name in enumerate(names):
        path = folder / name
        random_rgb(*size, seed=index).save(path)
        paths.append(path)
    return paths


def write_video(path: Path, n_frames: int, size=(64, 48)) -> None:
    av = pytest.importorskip("av")
    width, height = size
    with av.open(str(path), "w") as container:
        stream = container.add_stream("mpeg4", rate=10)
        stream.width, stream.height, stream.pix_fmt = width, height, "yuv420p"
        for index in range(n_frames):
            pixels = np.full((height, width, 3), 20 * index, dtype=np.uint8)
            for packet in stream.encode(av.VideoFrame.from_ndarray(pixels, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def reference_preprocess(image: Image.Image, mode: str, target: int = 518) -> np.ndarray:
    """Independent re-statement of spec B.9 with PIL and numpy only (no code shared with eio)."""
    if image.mode == "RGBA":
        white = Image.new("RGBA", image.size, (255, 255, 255, 255))
        image = Image.alpha_composite(white, image)
    image = image.convert("RGB")
    width, height = image.size
    if mode == "pad" and height > width:
        size = (round(width * (target / height) / 14) * 14, target)
    else:
        size = (target, round(height * (target / width) / 14) * 14)
    array = np.asarray(image.resize(size, Image.Resampling.BICUBIC)).astype(np.float32) / 255
    if mode == "crop":
        if size[1] > target:
            top = (size[1] - target) // 2
            array = array[top : top + target]
        return array
    out = np.ones((target, target, 3), np.float32)
    top, left = (target - size[1]) // 2, (target - size[0]) // 2
    out[top : top + size[1], left : left + size[0]] = array
    return out


PREPROCESS_CASES = [
    ("RGB", (640, 480), "crop"),
    ("RGB", (480, 640), "crop"),  # taller than 518 after resize: centre crop
    ("RGB", (517, 389), "crop"),
    ("RGBA", (300, 200), "crop"),
    ("RGB", (640, 480), "pad"),
    ("RGB", (480, 640), "pad"),
    ("RGBA", (200, 333), "pad"),
    ("L", (123, 77), "crop"),
    ("RGB", (518, 35), "crop"),  # 35 / 14 = 2.5 exactly: Python's round gives 2 (half to even), so 28 rows
]


def make_case_image(mode: str, size, seed: int) -> Image.Image:
    rgb = random_rgb(*size, seed=seed)
    if mode == "RGBA":
        alpha = Image.fromarray(np.random.default_rng(seed + 1).integers(0, 256, size[::-1], dtype=np.uint8))
        rgba = rgb.convert("RGBA")
        rgba.putalpha(alpha)
        return rgba
    return rgb.convert(mode)


# ----------------------------------------------------------------------------------------------------
# discovery
# ----------------------------------------------------------------------------------------------------


def test_natural_sort_orders_numbers_as_numbers():
    names = ["frame10.png", "frame2.png", "Frame1.png", "frame1b.png", "frame100.png", "frame02.png"]
    ordered = [p.name for p in eio.natural_sorted(names)]
    assert ordered == ["Frame1.png", "frame1b.png", "frame02.png", "frame2.png", "frame10.png", "frame100.png"]


def test_list_frames_folder_natural_order_and_filters(tmp_path):
    save_frames(tmp_path, ["img10.png", "img9.jpg", "img1.PNG", ".hidden.png"])
    (tmp_path / "notes.txt").write_text("not an image")
    (tmp_path / "sub").mkdir()
    source = eio.list_frames(tmp_path)
    assert source.kind == "images"
    assert [p.name for p in source.paths] == ["img1.PNG", "img9.jpg", "img10.png"]
    assert eio.count_frames(source) == 3
    assert eio.count_frames(source, stride=2) == 2
    assert eio.count_frames(source, stride=2, max_frames=1) == 1


def test_list_frames_glob_and_single_file(tmp_path):
    save_frames(tmp_path / "a", ["x3.png", "x20.png", "y1.png"])
    source = eio.list_frames(str(tmp_path / "a" / "x*.png"))
    assert [p.name for p in source.paths] == ["x3.png", "x20.png"]
    single = eio.list_frames(tmp_path / "a" / "y1.png")
    assert single.kind == "images" and len(single.paths) == 1


def test_iter_frames_is_lazy_with_stride_and_max(tmp_path, monkeypatch):
    save_frames(tmp_path, [f"f{i}.png" for i in range(6)])
    loaded = []
    real_load = eio.load_image
    # Patched where the frame sources look it up.
    monkeypatch.setattr(eio.inputs, "load_image", lambda p: (loaded.append(p.name), real_load(p))[1])
    frames = eio.iter_frames(tmp_path, target=56, stride=2, max_frames=2)
    assert loaded == []  # nothing decoded before the first next()
    first = next(frames)
    assert loaded == ["f0.png"]
    rest = list(frames)
    assert [f.source_index for f in [first, *rest]] == [0, 2]
    assert [f.index for f in [first, *rest]] == [0, 1]
    assert first.image.shape == (42, 56, 3) and first.image.dtype == np.float32
    assert first.original_size == (64, 48) and first.name == "f0"


def test_video_frames_with_stride_and_max(tmp_path):
    video = tmp_path / "clip.mp4"
    write_video(video, 7)
    source = eio.list_frames(video)
    assert source.kind == "video"
    assert eio.count_frames(source) == 7
    assert eio.count_frames(source, stride=3) == 3
    frames = list(eio.iter_frames(source, target=56, stride=3))
    assert [f.source_index for f in frames] == [0, 3, 6]
    assert frames[1].name == "clip_000003"
    assert frames[0].image.shape == (42, 56, 3)
    # grey levels 0, 60, 120 survive lossy coding roughly
    assert np.allclose([f.image.mean() for f in frames], [0, 60 / 255, 120 / 255], atol=0.05)
    assert len(list(eio.iter_frames(source, target=56, max_frames=2))) == 2


# ----------------------------------------------------------------------------------------------------
# bad input
# ----------------------------------------------------------------------------------------------------


def test_missing_path_names_it(tmp_path):
    missing = tmp_path / "nope"
    with pytest.raises(eio.InputError, match="nope.*does not exist"):
        eio.list_frames(missing)
    with pytest.raises(eio.InputError, match="matches no image"):
        eio.list_frames(str(tmp_path / "*.png"))


def test_empty_folder_names_it(tmp_path):
    folder = tmp_path / "empty_dir"
    folder.mkdir()
    (folder / "readme.txt").write_text("x")
    with pytest.raises(eio.InputError, match="empty_dir.*has no images"):
        eio.list_frames(folder)


@pytest.mark.parametrize("damage", ["garbage", "truncated"])
def test_corrupt_image_names_the_file(tmp_path, damage):
    save_frames(tmp_path, ["a1.png", "a2.png"])
    good_bytes = (tmp_path / "a1.png").read_bytes()
    bad = tmp_path / "a3.png"
    bad.write_bytes(b"this is not a png" if damage == "garbage" else good_bytes[: len(good_bytes) // 2])
    frames = eio.iter_frames(tmp_path, target=56)
    assert next(frames).name == "a1"  # frames before the bad one still come out
    next(frames)
    with pytest.raises(eio.InputError, match="a3.png.*corrupt or unreadable"):
        next(frames)
    if damage == "garbage":  # the cheap header check catches it up front; a truncated body needs decoding
        with pytest.raises(eio.InputError, match="a3.png"):
            eio.check_frame_sizes(eio.list_frames(tmp_path))


def test_frame_of_another_size_names_file_and_sizes(tmp_path):
    save_frames(tmp_path, ["b1.png", "b2.png"], size=(64, 48))
    save_frames(tmp_path / "x", ["b3.png"], size=(80, 48))
    os.replace(tmp_path / "x" / "b3.png", tmp_path / "b3.png")
    with pytest.raises(eio.InputError, match=r"b3.png is 80x48 .*b1.png is 64x48"):
        list(eio.iter_frames(tmp_path, target=56))
    with pytest.raises(eio.InputError, match=r"b3.png is 80x48"):
        eio.check_frame_sizes(eio.list_frames(tmp_path))


def test_unreadable_video_names_it(tmp_path):
    pytest.importorskip("av")
    bad = tmp_path / "broken.mp4"
    bad.write_bytes(os.urandom(2000))
    with pytest.raises(eio.InputError, match="broken.mp4.*unreadable"):
        eio.list_frames(bad)
    with pytest.raises(eio.InputError, match="broken.mp4"):
        list(eio.iter_video_images(bad))


def test_unknown_file_type_and_bad_options(tmp_path):
    other = tmp_path / "data.csv"
    other.write_text("1,2,3")
    with pytest.raises(eio.InputError, match="data.csv.*neither an image"):
        eio.list_frames(other)
    save_frames(tmp_path / "f", ["a.png"])
    with pytest.raises(eio.InputError, match="stride"):
        list(eio.iter_frames(tmp_path / "f", stride=0))
    with pytest.raises(eio.InputError, match="max_frames"):
        list(eio.iter_frames(tmp_path / "f", max_frames=0))
    with pytest.raises(eio.InputError, match="mode"):
        list(eio.iter_frames(tmp_path / "f", mode="stretch"))
    with pytest.raises(eio.InputError, match="multiple of 14"):
        list(eio.iter_frames(tmp_path / "f", target=500))


# ----------------------------------------------------------------------------------------------------
# preprocessing
# ----------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "size, mode, expected_hw",
    [
        ((640, 480), "crop", (392, 518)),
        ((480, 640), "crop", (518, 518)),  # resized to 518x686, centre-cropped
        ((1920, 1080), "crop", (294, 518)),
        ((640, 480), "pad", (518, 518)),
        ((480, 640), "pad", (518, 518)),
    ],
)
def test_preprocess_shapes(size, mode, expected_hw):
    out = eio.preprocess_image(random_rgb(*size), mode=mode)
    assert out.shape == (*expected_hw, 3) and out.dtype == np.float32
    assert 0.0 <= out.min() and out.max() <= 1.0
    assert eio.output_size(*size, mode=mode) == expected_hw[::-1]


def test_multiple_of_14_rule_for_many_sizes():
    rng = np.random.default_rng(3)
    for width, height in rng.integers(40, 900, size=(40, 2)):
        for mode in eio.PREPROCESS_MODES:
            new_w, new_h = eio.preprocessed_size(int(width), int(height), mode)
            assert new_w % 14 == 0 and new_h % 14 == 0
            out_w, out_h = eio.output_size(int(width), int(height), mode)
            assert out_w % 14 == 0 and out_h % 14 == 0 and max(out_w, out_h) <= 518


def test_rounding_is_half_to_even_like_upstream():
    assert eio.preprocessed_size(518, 35) == (518, 28)  # 2.5 -> 2
    assert eio.preprocessed_size(518, 49) == (518, 56)  # 3.5 -> 4


def test_pad_mode_pads_with_white_centred():
    out = eio.preprocess_image(Image.new("RGB", (480, 640), (0, 0, 0)), mode="pad")
    # width 480 -> round(480 * 518 / 640 / 14) * 14 = 392; padding 126 = 63 left + 63 right
    assert np.all(out[:, :63] == 1.0) and np.all(out[:, -63:] == 1.0)
    assert np.all(out[:, 63:-63] == 0.0)


def test_rgba_is_composited_on_white():
    rgba = Image.new("RGBA", (56, 42), (255, 0, 0, 0))  # fully transparent red
    out = eio.preprocess_image(rgba, target=56)
    assert np.all(out == 1.0)


@pytest.mark.parametrize("index", range(len(PREPROCESS_CASES)))
def test_preprocess_matches_independent_pil_computation(index):
    mode, size, preprocess_mode = PREPROCESS_CASES[index]
    image = make_case_image(mode, size, seed=index)
    expected = reference_preprocess(image, preprocess_mode)
    np.testing.assert_array_equal(eio.preprocess_image(image, mode=preprocess_mode), expected)


def _load_upstream_load_fn(source_root: str, monkeypatch):
    """Import upstream utils/load_fn.py from the upstream src folder ($STREAMVGGT_SRC).

    Upstream imports torchvision only for transforms.ToTensor. When torchvision cannot be imported
    (its PyPI wheels need the CUDA build of torch), a stand-in ToTensor with torchvision's documented
    semantics (HWC uint8 -> CHW float32 / 255) is placed in sys.modules for this import only, so the
    resize, crop and pad code under test is still upstream's own.
    """
    torch = pytest.importorskip("torch")
    try:
        import torchvision.transforms  # noqa: F401
    except Exception:  # broken or missing torchvision: use the stand-in
        class ToTensor:
            def __call__(self, picture):
                array = np.array(picture, dtype=np.uint8)
                return torch.from_numpy(array).permute(2, 0, 1).contiguous().float().div(255)

        transforms = types.ModuleType("torchvision.transforms")
        transforms.ToTensor = ToTensor
        torchvision = types.ModuleType("torchvision")
        torchvision.transforms = transforms
        monkeypatch.setitem(sys.modules, "torchvision", torchvision)
        monkeypatch.setitem(sys.modules, "torchvision.transforms", transforms)
    path = Path(source_root) / "streamvggt" / "utils" / "load_fn.py"
    spec = importlib.util.spec_from_file_location("_upstream_load_fn", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.upstream
def test_preprocess_matches_upstream(upstream_src, tmp_path, monkeypatch):
    """Run with: STREAMVGGT_SRC=/path/to/upstream/src pytest -m upstream tests/test_io.py"""
    load_fn = _load_upstream_load_fn(upstream_src, monkeypatch)
    for index, (mode, size, preprocess_mode) in enumerate(PREPROCESS_CASES):
        image = make_case_image(mode, size, seed=index)
        path = tmp_path / f"case{index}.png"
        image.save(path)
        upstream = load_fn.load_and_preprocess_images([str(path)], mode=preprocess_mode)
        assert upstream.shape[0] == 1
        upstream_hwc = upstream[0].permute(1, 2, 0).numpy()
        ours = eio.preprocess_image(eio.load_image(path), mode=preprocess_mode)
        np.testing.assert_array_equal(ours, upstream_hwc, err_msg=f"case {index}: {mode} {size} {preprocess_mode}")


# ----------------------------------------------------------------------------------------------------
# writers and readers
# ----------------------------------------------------------------------------------------------------


def frame_outputs(height=14, width=28, seed=0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {
        "depth": rng.uniform(1, 5, (height, width, 1)).astype(np.float32),
        "depth_conf": rng.uniform(1, 10, (height, width)).astype(np.float32),
        "world_points": rng.normal(size=(height, width, 3)).astype(np.float32),
        "world_points_conf": rng.uniform(1, 10, (height, width)).astype(np.float32),
        "pose_enc": rng.normal(size=(1, 9)).astype(np.float32),
        "extrinsic": rng.normal(size=(3, 4)).astype(np.float32),
        "intrinsic": rng.normal(size=(3, 3)).astype(np.float32),
    }


def test_frame_npz_round_trip(tmp_path):
    outputs = frame_outputs()
    image = np.random.default_rng(1).uniform(size=(14, 28, 3)).astype(np.float32)
    path = eio.write_frame_npz(tmp_path / "frame_000000.npz", **outputs, image=image)
    data = eio.read_frame_npz(path)
    assert set(data) == set(eio.FRAME_NPZ_KEYS) | {"image"}
    expected_shapes = {
        "depth": (14, 28), "depth_conf": (14, 28), "world_points": (14, 28, 3), "world_points_conf": (14, 28),
        "pose_enc": (9,), "extrinsic": (3, 4), "intrinsic": (3, 3), "image": (14, 28, 3),
    }
    assert {key: value.shape for key, value in data.items()} == expected_shapes
    np.testing.assert_array_equal(data["depth"], outputs["depth"][..., 0])
    np.testing.assert_array_equal(data["world_points"], outputs["world_points"])
    np.testing.assert_array_equal(data["image"], eio.image_to_uint8(image))
    assert data["image"].dtype == np.uint8
    assert list(tmp_path.iterdir()) == [path]  # no temporary file left behind


def test_frame_npz_rejects_bad_shapes(tmp_path):
    outputs = frame_outputs()
    outputs["world_points"] = outputs["world_points"][:, :, :2]
    with pytest.raises(ValueError, match="world_points has shape"):
        eio.write_frame_npz(tmp_path / "f.npz", **outputs)
    assert not any(tmp_path.iterdir())


def test_atomic_write_leaves_no_half_file(tmp_path, monkeypatch):
    target = tmp_path / "frame_000001.npz"
    eio.write_frame_npz(target, **frame_outputs(seed=0))
    before = target.read_bytes()

    def interrupted_savez(handle, **arrays):
        handle.write(b"PK\x03\x04 partial")
        raise KeyboardInterrupt

    monkeypatch.setattr(np, "savez", interrupted_savez)
    with pytest.raises(KeyboardInterrupt):
        eio.write_frame_npz(target, **frame_outputs(seed=1))
    assert target.read_bytes() == before  # the old complete file is untouched
    assert sorted(p.name for p in tmp_path.iterdir()) == [target.name]  # temp file removed
    with pytest.raises(KeyboardInterrupt):
        eio.write_frame_npz(tmp_path / "new.npz", **frame_outputs(seed=1))
    assert not (tmp_path / "new.npz").exists()


def test_depth_preview_png(tmp_path):
    depth = np.tile(np.linspace(1.0, 9.0, 40, dtype=np.float32), (20, 1))
    depth[0, 0] = np.nan
    depth[0, 1] = -1.0
    path = eio.write_depth_preview(tmp_path / "depth.png", depth)
    picture = np.asarray(Image.open(path))
    assert picture.shape == (20, 40, 3) and picture.dtype == np.uint8
    assert np.all(picture[0, :2] == 0)  # invalid -> black
    brightness = picture[5].astype(int).sum(axis=-1)
    assert brightness[2] > brightness[20] > brightness[-1]  # near is bright, far is dark
    assert np.all(eio.apply_colormap(np.array([0.0, 1.0])) == [[68, 1, 84], [253, 231, 37]])


def test_ply_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    points = rng.normal(size=(500, 3)).astype(np.float32)
    colors = rng.integers(0, 256, (500, 3), dtype=np.uint8)
    path = eio.write_ply(tmp_path / "cloud.ply", points, colors)
    header = path.read_bytes().split(b"end_header\n")[0].decode()
    assert "format binary_little_endian 1.0" in header and "element vertex 500" in header
    for name in ("float x", "float y", "float z", "uchar red", "uchar green", "uchar blue"):
        assert f"property {name}" in header
    assert path.stat().st_size == len(header) + len("end_header\n") + 500 * 15
    read_points, read_colors = eio.read_ply(path)
    np.testing.assert_array_equal(read_points, points)
    np.testing.assert_array_equal(read_colors, colors)
    # float colours in [0, 1] are rounded to uint8
    eio.write_ply(tmp_path / "f.ply", points[:2], np.array([[1.0, 0.5, 0.0], [0.0, 0.0, 1.0]]))
    assert eio.read_ply(tmp_path / "f.ply")[1].tolist() == [[255, 128, 0], [0, 0, 255]]


def test_confidence_filters():
    conf = np.arange(1, 101, dtype=np.float32)
    assert eio.confidence_mask(conf, threshold=91).sum() == 10
    assert eio.confidence_mask(conf, percentile=50).sum() == 50
    assert eio.confidence_mask(conf, threshold=91, percentile=50).sum() == 10
    points = np.zeros((100, 3))
    points[0] = np.nan
    kept, colors = eio.filter_points(points, np.zeros((100, 3), np.uint8), conf, threshold=0)
    assert len(kept) == 99 and colors.shape == (99, 3)


def test_merge_point_cloud_from_npz(tmp_path):
    paths = []
    for index in range(3):
        outputs = frame_outputs(seed=index)
        outputs["world_points_conf"] = np.full((14, 28), index + 1.0, np.float32)  # 1, 2, 3 per frame
        image = np.full((14, 28, 3), index * 100, np.uint8)
        paths.append(eio.write_frame_npz(tmp_path / f"f{index}.npz", **outputs, image=image))
    points, colors = eio.merge_point_cloud(paths, conf_threshold=2.0)
    assert len(points) == 2 * 14 * 28
    assert set(np.unique(colors)) == {100, 200}
    np.testing.assert_array_equal(points[: 14 * 28], frame_outputs(seed=1)["world_points"].reshape(-1, 3))
    points, _ = eio.merge_point_cloud(paths, conf_percentile=50.0)
    assert len(points) == 2 * 14 * 28  # the median confidence is 2: frames with 2 and 3 survive
    points, _ = eio.merge_point_cloud(paths, max_points=100)
    assert len(points) == 100
    ply = eio.write_ply(tmp_path / "merged.ply", *eio.merge_point_cloud(paths, conf_threshold=3.0))
    assert len(eio.read_ply(ply)[0]) == 14 * 28


def test_tum_round_trip_to_extrinsics(tmp_path):
    rng = np.random.default_rng(1)
    # Random rotations plus the half turns, where the quaternion's w is 0 (the conversion's hard cases).
    rotations = np.concatenate([
        Rotation.random(6, random_state=1).as_matrix(),
        [np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]), np.diag([-1.0, -1.0, 1.0]), np.eye(3)],
    ])
    extrinsics = np.concatenate([rotations, rng.normal(size=(10, 3, 1))], axis=2).astype(np.float32)
    path = eio.write_tum(tmp_path / "trajectory.txt", extrinsics, timestamps=np.arange(10) * 0.1)
    lines = [line for line in path.read_text().splitlines() if not line.startswith("#")]
    assert len(lines) == 10 and all(len(line.split()) == 8 for line in lines)
    quaternions = np.array([line.split()[4:] for line in lines], dtype=np.float64)
    np.testing.assert_allclose(np.linalg.norm(quaternions, axis=-1), 1.0, atol=1e-8)  # unit, despite float32
    assert np.all(quaternions[:, 3] >= 0)
    timestamps, cam_to_world = eio.read_tum(path)
    np.testing.assert_allclose(timestamps, np.arange(10) * 0.1)
    # TUM holds camera-to-world: its translation is the camera centre -R^T t.
    centres = -np.einsum("nji,nj->ni", extrinsics[:, :, :3], extrinsics[:, :, 3])
    np.testing.assert_allclose(cam_to_world[:, :3, 3], centres, atol=1e-6)
    back = np.linalg.inv(cam_to_world)[:, :3, :4]
    np.testing.assert_allclose(back, extrinsics, atol=1e-6)


def test_tum_reader_comments_separators_and_columns(tmp_path):
    path = tmp_path / "traj.txt"
    # A non-unit quaternion (0, 0, 3, 0) is a half turn about z, as the model's unnormalised output would be.
    path.write_text("# timestamp tx ty tz qx qy qz qw\n1.0 1 2 3 0 0 0 1\n\n2.0,1,2,3,0,0,3,0\n")
    timestamps, cam_to_world = eio.read_tum(path)
    np.testing.assert_array_equal(timestamps, [1.0, 2.0])
    np.testing.assert_allclose(cam_to_world[1, :3, :3], np.diag([-1.0, -1.0, 1.0]), atol=1e-12)
    np.testing.assert_array_equal(cam_to_world[:, :3, 3], [[1, 2, 3], [1, 2, 3]])
    path.write_text("1.0 1 2 3\n")
    with pytest.raises(ValueError, match="traj.txt:1: expected 8 columns"):
        eio.read_tum(path)


def test_intrinsics_json_round_trip(tmp_path):
    intrinsics = np.array([[[300.0 + i, 0, 259], [0, 301.0 + i, 196], [0, 0, 1]] for i in range(3)])
    path = eio.write_intrinsics_json(tmp_path / "intrinsics.json", intrinsics, (518, 392), names=["a", "b", "c"])
    record = eio.read_intrinsics_json(path)
    np.testing.assert_array_equal(record["intrinsics"], intrinsics)
    assert record["names"] == ["a", "b", "c"] and record["image_size"] == (518, 392)
    raw = eio.read_json(path)
    assert raw["frames"][1]["fx"] == 301.0 and raw["frames"][1]["cy"] == 196.0


def test_glb_with_points_and_frusta(tmp_path):
    pytest.importorskip("trimesh")
    rng = np.random.default_rng(0)
    points = rng.normal(size=(200, 3)).astype(np.float32)
    colors = rng.integers(0, 256, (200, 3), dtype=np.uint8)
    extrinsics = np.tile(np.eye(4)[:3], (3, 1, 1))
    extrinsics[:, 0, 3] = [0.0, -0.5, -1.0]
    intrinsics = np.tile(np.array([[50.0, 0, 28], [0, 50.0, 21], [0, 0, 1]]), (3, 1, 1))
    path = eio.write_glb(tmp_path / "scene.glb", points, colors, extrinsics, intrinsics, (56, 42))
    assert path.read_bytes()[:4] == b"glTF"
    read_points, cameras = eio.read_glb_points(path)
    assert cameras == 3
    np.testing.assert_allclose(read_points, points, atol=1e-6)
    segments = eio.camera_frustum_segments(extrinsics[1], intrinsics[1], (56, 42), 1.0)
    assert segments.shape == (8, 2, 3)
    np.testing.assert_allclose(segments[0, 0], [0.5, 0, 0])  # the centre of camera 1 (t = -0.5)
    np.testing.assert_allclose(segments[:4, 1, 2], 1.0)  # corners at depth 1


# ----------------------------------------------------------------------------------------------------
# Inputs users have: 16-bit and grayscale PNGs, EXIF-rotated JPEGs, alpha, a video that changes size
# ----------------------------------------------------------------------------------------------------


def test_16_bit_grayscale_png_is_scaled_not_clipped(tmp_path):
    ramp = np.linspace(0, 65535, 56 * 42).reshape(42, 56).astype(np.uint16)
    Image.fromarray(ramp).save(tmp_path / "depthcam.png")
    image = eio.load_image(tmp_path / "depthcam.png")
    assert image.mode.startswith("I")
    out = eio.preprocess_image(image, target=56)   # 56x42 stays 56x42: no resampling
    expected = np.rint(ramp / 65535 * 255) / 255
    np.testing.assert_allclose(out[..., 0], expected, atol=1e-6)
    assert np.array_equal(out[..., 0], out[..., 2])
    assert 0.2 < out.mean() < 0.8                 # convert("RGB") alone would clip nearly all of it to white


def test_8_bit_grayscale_png_is_replicated_into_rgb(tmp_path):
    gray = np.random.default_rng(0).integers(0, 256, (42, 56), dtype=np.uint8)
    Image.fromarray(gray, mode="L").save(tmp_path / "gray.png")
    out = eio.preprocess_image(eio.load_image(tmp_path / "gray.png"), target=56)
    for channel in range(3):
        np.testing.assert_array_equal(out[..., channel], gray.astype(np.float32) / np.float32(255))


def test_exif_rotated_jpeg_is_shown_upright(tmp_path):
    stored = np.zeros((42, 56, 3), np.uint8)
    stored[:, :28] = 255                          # left half white as stored
    exif = Image.Exif()
    exif[0x0112] = 6                              # "rotate 90 CW to display": a phone held upright
    Image.fromarray(stored).save(tmp_path / "phone.jpg", exif=exif, quality=100)
    assert eio.read_image_size(tmp_path / "phone.jpg") == (42, 56)   # as displayed, checked without decoding
    image = eio.load_image(tmp_path / "phone.jpg")
    assert image.size == (42, 56)
    pixels = np.asarray(image.convert("L"), np.float32)
    assert pixels[:20].mean() > 200 and pixels[-20:].mean() < 50   # the stored left half is now on top
    frames = list(eio.iter_frames(tmp_path / "phone.jpg", target=42))
    assert frames[0].original_size == (42, 56) and frames[0].image.shape == (42, 42, 3)   # portrait: crop to 42


@pytest.mark.parametrize("mode", ["RGBA", "LA", "P"])
def test_transparent_pixels_become_white_whatever_carries_the_alpha(tmp_path, mode):
    path = tmp_path / f"{mode}.png"
    if mode == "P":
        palette = Image.new("P", (56, 42), 0)
        palette.putpalette([255, 0, 0] + [0, 0, 0] * 255)
        palette.save(path, transparency=0)      # a fully transparent red
    else:
        Image.new(mode, (56, 42), (255, 0, 0, 0) if mode == "RGBA" else (10, 0)).save(path)
    out = eio.preprocess_image(eio.load_image(path), target=56)
    assert np.all(out == 1.0), mode


def write_ts(path: Path, size, n_frames: int) -> bytes:
    av = pytest.importorskip("av")
    width, height = size
    with av.open(str(path), "w", format="mpegts") as container:
        stream = container.add_stream("mpeg2video", rate=10)
        stream.width, stream.height, stream.pix_fmt = width, height, "yuv420p"
        for index in range(n_frames):
            pixels = np.full((height, width, 3), 30 * index, np.uint8)
            for packet in stream.encode(av.VideoFrame.from_ndarray(pixels, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return path.read_bytes()


def test_a_video_whose_frames_change_size_is_refused_at_the_change(tmp_path):
    # MPEG-TS concatenates: the decoder meets a new resolution mid-stream, as in a screen recording or a
    # stream that switched quality.
    video = tmp_path / "switch.ts"
    video.write_bytes(write_ts(tmp_path / "a.ts", (64, 48), 3) + write_ts(tmp_path / "b.ts", (96, 48), 3))
    frames = eio.iter_frames(video, target=56)
    first = next(frames)
    assert first.original_size == (64, 48)
    with pytest.raises(eio.InputError, match=r"video .*switch\.ts is 96x48 but the first frame .* is 64x48"):
        list(frames)


def test_read_ahead_keeps_order_raises_in_place_and_stops_when_closed():
    import threading
    import time

    from evict3r_jax.io import read_ahead

    assert list(read_ahead(iter(range(7)), depth=2)) == list(range(7))

    def failing():
        yield 1
        yield 2
        raise eio.InputError("frame 3 is corrupt")

    got = []
    with pytest.raises(eio.InputError, match="frame 3 is corrupt"):
        for item in read_ahead(failing()):
            got.append(item)
    assert got == [1, 2]  # the items before the bad one all arrive first

    pulled, closed = [], threading.Event()

    def endless():
        try:
            for i in range(10**6):
                pulled.append(i)
                yield i
        finally:
            closed.set()

    stream = read_ahead(endless(), depth=2)
    assert next(stream) == 0
    stream.close()
    assert closed.wait(5)  # the source is closed once the consumer is
    time.sleep(0.1)
    assert len(pulled) <= 4  # it read at most depth (+ the one in hand) ahead

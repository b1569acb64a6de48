"""The Rerun view (evict3r_jax.viewer, `run --rerun`, `view`): what a user would see, read back from the .rrd
with rerun's own reader and compared with the frames' npz files."""

from __future__ import annotations

import shutil
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from evict3r_jax import cli
from evict3r_jax import io as eio

rerun = pytest.importorskip("rerun", reason="the viewer extra (rerun-sdk) is not installed")
from rerun.chunk import RrdReader  # noqa: E402

from evict3r_jax import viewer  # noqa: E402

N = 3                      # frames
SIZE = 56                  # 56x42 frames (17 tokens per frame in the tiny preset), as test_documented_commands
FAST = ["--size", str(SIZE), "--no-compilation-cache", "--quiet"]


def read_rrd(path: Path) -> dict[str, dict[str, list]]:
    """entity path -> {"frame": [...], "<Archetype:component>": [one value per row, ...]}, rows by frame."""
    entities: dict[str, dict[str, list]] = defaultdict(lambda: defaultdict(list))
    for chunk in RrdReader(path).stream().collect().stream():
        if chunk.entity_path.startswith("/__"):              # the recording's properties
            continue
        batch = chunk.to_record_batch()
        for name in batch.schema.names:
            if name not in ("rerun.controls.RowId", "log_time"):
                entities[chunk.entity_path][name].extend(batch.column(name).to_pylist())
    for columns in entities.values():  # chunks need not come in frame order
        if "frame" in columns:
            order = np.argsort(columns["frame"], kind="stable")
            for name in list(columns):
                columns[name] = [columns[name][i] for i in order]
    return entities


def frame_npz(out: Path) -> list[dict]:
    return [eio.read_frame_npz(path) for path in viewer.output_frames(out)]


@pytest.fixture(scope="module")
def live_run(tmp_path_factory):
    """One `run --example --rerun` (the only model run of this file)."""
    root = tmp_path_factory.mktemp("viewer")
    out, rrd = root / "out", root / "live.rrd"
    code = cli.main(["run", "--example", "--example-frames", str(N), "--out", str(out), "--rerun", str(rrd), *FAST])
    assert code == 0
    return out, rrd


def check_scene(entities: dict, frames: list[dict], image_size=(SIZE, 42)):
    """Every frame's points, camera, frustum, image, depth and trajectory as the npz files say."""
    width, height = image_size
    assert entities["/world"]["ViewCoordinates:xyz"] == [[[3, 2, 5]]]       # right, down, forward: OpenCV axes
    centres = []
    for k, data in enumerate(frames):
        for path in ("/world/points", "/world/camera", "/world/camera/image", "/world/camera/image/rgb",
                     "/world/camera/image/depth", "/world/trajectory"):
            assert entities[path]["frame"] == list(range(len(frames))), path
        image = data["image"]
        points, colors = viewer.confident_points(data["world_points"], data["world_points_conf"], image,
                                                 seed=k)
        logged = np.asarray(entities["/world/points"]["Points3D:positions"][k], np.float32)
        assert 0 < len(logged) < height * width                     # the confident part, not every pixel
        np.testing.assert_array_equal(logged, points)
        rgba = np.asarray(entities["/world/points"]["Points3D:colors"][k], np.uint32)
        np.testing.assert_array_equal(np.stack([rgba >> 24, rgba >> 16 & 255, rgba >> 8 & 255], -1), colors)

        rotation, centre = viewer.camera_to_world(data["extrinsic"])
        extrinsic = data["extrinsic"]
        np.testing.assert_allclose(rotation @ extrinsic[:, :3], np.eye(3), atol=1e-5)   # the inverse, really
        np.testing.assert_allclose(entities["/world/camera"]["Transform3D:translation"][k][0], centre, atol=1e-5)
        mat = np.asarray(entities["/world/camera"]["Transform3D:mat3x3"][k][0]).reshape(3, 3).T  # column-major
        np.testing.assert_allclose(mat, rotation, atol=1e-5)
        pinhole = np.asarray(entities["/world/camera/image"]["Pinhole:image_from_camera"][k][0]).reshape(3, 3).T
        np.testing.assert_allclose(pinhole, data["intrinsic"], rtol=1e-5)
        assert entities["/world/camera/image"]["Pinhole:resolution"][k][0] == [width, height]
        buffer = np.asarray(entities["/world/camera/image/rgb"]["Image:buffer"][k][0], np.uint8)
        np.testing.assert_array_equal(buffer.reshape(height, width, 3), image)
        depth = np.frombuffer(bytes(entities["/world/camera/image/depth"]["DepthImage:buffer"][k][0]), np.float32)
        np.testing.assert_allclose(depth.reshape(height, width), data["depth"], rtol=1e-6)

        centres.append(centre)
        strip = np.asarray(entities["/world/trajectory"]["LineStrips3D:strips"][k][0])
        np.testing.assert_allclose(strip, np.asarray(centres), atol=1e-5)       # the trajectory so far


def test_live_recording_holds_every_frame_of_the_run(live_run):
    out, rrd = live_run
    frames = frame_npz(out)
    assert len(frames) == N
    entities = read_rrd(rrd)
    check_scene(entities, frames)
    assert RrdReader(rrd).blueprints(), "the scene layout (blueprint) is in the file"

    summary = eio.read_json(out / "summary.json")
    layers = [path for path in entities if path.startswith("/cache/valid_tokens/layer_")]
    assert len(layers) == len(summary["valid_tokens_per_layer"]) == summary["model"]["config"]["depth"]
    per_frame = summary["cache"]["tokens_per_frame"]
    for layer, path in enumerate(sorted(layers)):
        assert entities[path]["frame"] == list(range(N))
        valid = [row[0] for row in entities[path]["Scalars:scalars"]]
        assert valid == [per_frame * (k + 1) for k in range(N)]                # no eviction: every frame kept
        assert valid[-1] == summary["valid_tokens_per_layer"][layer]
    assert [row[0] for row in entities["/cache/camera_valid_tokens"]["Scalars:scalars"]][-1] > 0
    latency = [row[0] for row in entities["/timing/latency_ms"]["Scalars:scalars"]]
    np.testing.assert_allclose(latency, summary["timing"]["latency_ms"], atol=1e-3)


def test_view_replays_a_finished_folder(live_run, tmp_path, capsys):
    out, live = live_run
    rrd = tmp_path / "replay.rrd"
    assert cli.main(["view", str(out), "--rrd", str(rrd)]) == 0
    assert f"logged {N} frames" in capsys.readouterr().out
    entities = read_rrd(rrd)
    check_scene(entities, frame_npz(out))
    assert not any(path.startswith("/cache/") for path in entities)   # the npz files hold no cache stats
    live_points = read_rrd(live)["/world/points"]["Points3D:positions"]
    assert entities["/world/points"]["Points3D:positions"] == live_points


def test_view_without_saved_images_uses_the_depth_previews(live_run, tmp_path):
    out, _ = live_run
    copy = tmp_path / "out"
    for folder in ("frames", "depth"):
        shutil.copytree(out / folder, copy / folder)
    for path in (copy / "frames").glob("*.npz"):            # an older folder: no image in its npz files
        data = eio.read_frame_npz(path)
        del data["image"]
        np.savez(path, **data)
    assert viewer.view_output_dir(copy) == N                # default: OUT/scene.rrd
    entities = read_rrd(copy / "scene.rrd")
    names = [path.stem for path in viewer.output_frames(copy)]
    assert len(names) == N
    for k, name in enumerate(names):
        preview = np.asarray(Image.open(copy / "depth" / f"{name}.png").convert("RGB"))
        buffer = np.asarray(entities["/world/camera/image/rgb"]["Image:buffer"][k][0], np.uint8)
        np.testing.assert_array_equal(buffer.reshape(preview.shape), preview)


def test_view_of_a_folder_that_is_no_output_folder(tmp_path, capsys):
    assert cli.main(["view", str(tmp_path)]) == 2
    assert "no frames/" in capsys.readouterr().err


def test_missing_extra_gives_the_install_hint(monkeypatch, tmp_path, capsys, live_run):
    monkeypatch.setitem(sys.modules, "rerun", None)         # `import rerun` raises ImportError
    assert cli.main(["view", str(live_run[0]), "--rrd", str(tmp_path / "x.rrd")]) == 2
    assert "evict3r-jax[viewer]" in capsys.readouterr().err
    out = tmp_path / "run"
    assert cli.main(["run", "--example", "--example-frames", "1", "--out", str(out), "--rerun",
                     str(tmp_path / "y.rrd"), *FAST]) == 2
    assert "evict3r-jax[viewer]" in capsys.readouterr().err
    assert not out.exists()                                  # refused before anything ran or was written


def test_the_core_never_imports_rerun():
    code = ("import sys; import evict3r_jax.runner, evict3r_jax.cli; "
            "evict3r_jax.cli.build_parser(); assert 'rerun' not in sys.modules, 'rerun imported'")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


def test_a_frame_that_cannot_be_logged_switches_the_live_view_off(tmp_path, caplog):
    live = viewer.LiveView(tmp_path / "x.rrd")
    frame = type("Frame", (), {"image": np.zeros((42, SIZE, 3), np.float32)})()
    live(0, frame, {"depth": np.ones((42, SIZE))}, {})              # no world_points: the log fails
    live(1, frame, {"depth": np.ones((42, SIZE))}, {})
    live.close()                                                     # no exception reaches the stream
    assert live.frames == 0 and isinstance(live.failed, KeyError)
    assert sum("the live view stopped at frame 0" in r.getMessage() for r in caplog.records) == 1

"""The evict3r-jax command line: every output of a run read back and checked, each bad input refused with exit 2
and a message naming the culprit, an interrupted run keeping what it finished, and the convert round trip.

Runs are in-process (``cli.main(argv)``) with the shipped weights (preset small, what a run without --checkpoint
loads) at 112x84 with 6 frames: the runner memoises the jitted step, so only the first run compiles; the
random-weights runs use the same preset and size, so they reuse it.
"""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest
from PIL import Image

import goldens
from evict3r_jax import cli, example, runner
from evict3r_jax import io as eio

SIZE = 112                 # --size: the example is then 112x84 (4:3, multiples of 14), the shipped weights' size
N = 6                      # example frames
FAST = ["--size", str(SIZE), "--no-compilation-cache"]
HAVE_TRIMESH = importlib.util.find_spec("trimesh") is not None


def run_cli(capsys, *argv) -> tuple[int, str, str]:
    try:
        code = cli.main([str(a) for a in argv])
    except SystemExit as exit_info:  # argparse refuses a value while parsing
        code = exit_info.code
    captured = capsys.readouterr()
    return code, captured.out, captured.err


NOT_RELEASED = "trained on generated scenes only (not the released checkpoint)"


@pytest.fixture(scope="module")
def example_run(tmp_path_factory):
    """One example run shared by the read-back tests: README's main command (no --size: the shipped weights
    render the example at their 112x84)."""
    out = tmp_path_factory.mktemp("example_run")
    glb = ["--glb"] if HAVE_TRIMESH else []   # trimesh is optional
    code = cli.main(["run", "--example", "--example-frames", str(N), "--out", str(out), *glb, "--quiet",
                     "--no-compilation-cache"])
    assert code == 0
    return out


@pytest.fixture(scope="module")
def example_input(tmp_path_factory):
    """The example's frames (and ground truth) in a folder of their own, to break copies of."""
    folder = tmp_path_factory.mktemp("example_input")
    example.write_example(folder, N, runner.example_size(SIZE))
    return folder


def copy_frames(src: Path, dst: Path) -> Path:
    dst.mkdir(parents=True, exist_ok=True)
    for path in sorted(src.glob("frame_*.png")):
        (dst / path.name).write_bytes(path.read_bytes())
    return dst


# ----------------------------------------------------------------------------------------------------
# The example run: every file read back
# ----------------------------------------------------------------------------------------------------


def test_example_writes_every_frame_file(example_run):
    names = [f"frame_{i:04d}" for i in range(N)]
    assert sorted(p.stem for p in (example_run / "frames").glob("*.npz")) == names
    assert sorted(p.stem for p in (example_run / "depth").glob("*.png")) == names
    for name in names:
        data = eio.read_frame_npz(example_run / "frames" / f"{name}.npz")
        shapes = {k: v.shape for k, v in data.items()}
        assert shapes == {"depth": (84, 112), "depth_conf": (84, 112), "world_points": (84, 112, 3),
                          "world_points_conf": (84, 112), "pose_enc": (9,), "extrinsic": (3, 4),
                          "intrinsic": (3, 3), "image": (84, 112, 3)}, name
        assert data["image"].dtype == np.uint8
        # Not the intrinsics: a model can predict a field of view of 0 (upstream's relu), so focal = inf.
        assert all(np.isfinite(v).all() for k, v in data.items() if k not in ("image", "intrinsic")), name
        with Image.open(example_run / "depth" / f"{name}.png") as preview:
            assert preview.size == (112, 84) and preview.mode == "RGB"
    # The npz image is the model's input: the example's PNG, untouched by crop preprocessing at this size.
    first = eio.read_frame_npz(example_run / "frames" / "frame_0000.npz")["image"]
    assert np.array_equal(first, np.asarray(Image.open(example_run / "input" / "frame_0000.png").convert("RGB")))
    # No temporary files left behind by the atomic writers.
    assert not [p for p in example_run.rglob(".*") if p.is_file()]


def test_example_ground_truth_is_beside_the_outputs(example_run):
    truth = example.read_example_ground_truth(example_run / "input")
    assert truth["depth"].shape == (N, 84, 112) and truth["extrinsic"].shape == (N, 3, 4)
    stamps, poses = eio.read_tum(example_run / "input" / example.GROUND_TRUTH_TUM)
    assert len(stamps) == N


def test_example_point_cloud_trajectory_intrinsics(example_run):
    points, colors = eio.read_ply(example_run / "points.ply")
    assert len(points) > 0 and points.shape[1] == 3 and colors.dtype == np.uint8
    assert np.isfinite(points).all()
    # Default filter: the more confident half of all points (conf >= the median: a few more where values tie).
    assert len(points) <= N * 84 * 112 // 2 * 1.01

    stamps, cam_to_world = eio.read_tum(example_run / "trajectory_tum.txt")
    assert len(stamps) == N and np.array_equal(stamps, np.arange(N))
    for i in range(N):  # the TUM file holds the inverse of each frame's camera-from-world extrinsic
        extrinsic = eio.read_frame_npz(example_run / "frames" / f"frame_{i:04d}.npz")["extrinsic"]
        world_to_cam = np.linalg.inv(cam_to_world[i])
        np.testing.assert_allclose(world_to_cam[:3], extrinsic, atol=1e-5)

    intrinsics = eio.read_intrinsics_json(example_run / "intrinsics.json")
    assert intrinsics["intrinsics"].shape == (N, 3, 3)
    assert intrinsics["image_size"] == (112, 84)
    assert intrinsics["names"] == [f"frame_{i:04d}" for i in range(N)]
    last = eio.read_frame_npz(example_run / "frames" / f"frame_{N - 1:04d}.npz")["intrinsic"]
    np.testing.assert_allclose(intrinsics["intrinsics"][-1], last, rtol=1e-6)


@pytest.mark.skipif(not HAVE_TRIMESH, reason="--glb needs the optional package trimesh")
def test_example_glb(example_run):
    points, _ = eio.read_ply(example_run / "points.ply")
    glb_points, cameras = eio.read_glb_points(example_run / "scene.glb")
    assert cameras == N and len(glb_points) == len(points)
    assert eio.read_json(example_run / "summary.json")["outputs"]["glb"] == "scene.glb"


def test_example_summary(example_run):
    summary = eio.read_json(example_run / "summary.json")
    assert summary["completed"] is True and summary["stopped_at"] is None and summary["error"] is None
    assert summary["frames"] == N and summary["frames_expected"] == N
    # The shipped weights, said plainly (a note, not the random-weights warning).
    assert summary["random_weights"] is False and summary["model"]["random_weights"] is False
    assert summary["pretrained"] == summary["model"]["pretrained"] == "small_scenes"
    assert summary["warnings"] == [] and len(summary["notes"]) == 1 and NOT_RELEASED in summary["notes"][0]
    assert summary["model"]["config_name"] == "small" and summary["model"]["config"]["embed_dim"] == 64
    assert summary["model"]["seed"] is None
    assert summary["input"]["image_width"] == 112 and summary["input"]["image_height"] == 84
    assert summary["input"]["size"] == 112 and summary["input"]["example"]["size"] == [112, 84]
    assert summary["input"]["example"]["n_frames"] == N
    timing = summary["timing"]
    assert len(timing["latency_ms"]) == N and all(x > 0 for x in timing["latency_ms"])
    assert timing["compile_s"] is not None and timing["first_step_ms"] == timing["latency_ms"][0]
    parts = summary["cache"]["bytes"]
    assert parts["kv_keys_values"] > 0 and parts["kv_metadata"] > 0 and parts["camera_cache"] > 0
    assert parts["total"] >= parts["kv_keys_values"] + parts["kv_metadata"] + parts["camera_cache"]
    cfg = runner.config_lib.small()
    tokens = cfg.tokens_per_frame(84, 112)
    assert summary["cache"]["tokens_per_frame"] == tokens
    assert parts["kv_keys_values"] == 2 * 4 * cfg.depth * cfg.num_heads * cfg.head_dim * \
        summary["cache"]["capacity_tokens_per_layer"]
    assert summary["valid_tokens_per_layer"] == [N * tokens] * cfg.depth
    assert summary["overflow_frames_per_layer"] == [0] * cfg.depth
    assert summary["camera"]["drops"] == 0
    assert summary["memory"]["peak_rss_bytes"] > 0
    assert summary["outputs"]["points"] == len(eio.read_ply(example_run / "points.ply")[0])
    assert summary["frame_names"] == [f"frame_{i:04d}" for i in range(N)]


def test_example_is_scored_against_its_ground_truth(example_run):
    """The shipped weights on the example they were trained for (6 frames at 112x84; measured: Abs Rel 0.11,
    delta<1.25 0.92, where random weights of the same preset give 0.34 / 0.41 and random tiny 0.23 / 0.56)."""
    summary = eio.read_json(example_run / "summary.json")
    metrics = summary["example_metrics"]
    assert metrics["frames"] == N and "Sim(3)" in metrics["protocol"]
    assert metrics["abs_rel"] < 0.18 and metrics["delta_1.25"] > 0.8
    assert 0 < metrics["ate"] < metrics["path_length"] and metrics["path_length"] > 0.5
    assert metrics["ate_pct_path"] == pytest.approx(100 * metrics["ate"] / metrics["path_length"])
    # The same numbers as the training's own evaluation computes from the streamed outputs and the ground truth.
    from evict3r_jax.train.evaluate import sequence_metrics

    truth = example.read_example_ground_truth(example_run / "input")
    frames = [eio.read_frame_npz(example_run / "frames" / f"frame_{i:04d}.npz") for i in range(N)]
    expected = sequence_metrics(np.stack([f["depth"] for f in frames]), np.stack([f["extrinsic"] for f in frames]),
                                truth["depth"], truth["extrinsic"])
    for key, value in expected.items():
        assert metrics[key] == pytest.approx(value, rel=1e-9), key


def test_example_with_random_weights_warns_loudly_and_scores_worse(capsys, tmp_path, example_run):
    code, out, err = run_cli(capsys, "run", "--example", "--example-frames", N, "--out", tmp_path / "out",
                             "--random-weights", "--preset", "small", *FAST)
    assert code == 0, err
    assert "RANDOM WEIGHTS" in err and "RANDOM WEIGHTS" in out   # loud in the log and in the final report
    assert NOT_RELEASED not in out + err
    summary = eio.read_json(tmp_path / "out" / "summary.json")
    assert summary["random_weights"] is True and summary["pretrained"] is None and summary["notes"] == []
    assert any("RANDOM WEIGHTS" in w and "--random-weights" in w for w in summary["warnings"])
    assert summary["model"]["seed"] == 0 and summary["model"]["config_name"] == "small"
    random, trained = summary["example_metrics"], eio.read_json(example_run / "summary.json")["example_metrics"]
    assert random["abs_rel"] > 0.25 and random["delta_1.25"] < 0.6       # measured 0.34 / 0.41
    assert random["abs_rel"] > trained["abs_rel"] + 0.1 and random["delta_1.25"] < trained["delta_1.25"] - 0.2
    assert "example vs ground truth (6 frames): depth Abs Rel" in out


def test_weights_without_a_checkpoint():
    """The shipped weights of the preset (small_scenes by default, small_scenes_track with --track or for
    small_track); random ones only for --random-weights (default tiny, tiny_track with --track); a preset without
    shipped weights and no --random-weights is refused; the example's default size follows."""
    from evict3r_jax import pretrained

    shipped = runner.load_model()
    assert shipped.pretrained == "small_scenes" and not shipped.random_weights and shipped.warning is None
    assert shipped.cfg == runner.config_lib.small() and shipped.config_name == "small"
    assert NOT_RELEASED in shipped.note and "--checkpoint hf:lch01/StreamVGGT" in shipped.note
    assert runner.load_model(preset="small").pretrained == "small_scenes"
    assert runner.resolve_config(None, None) == (runner.config_lib.small(), "small")
    assert runner.resolve_config(None, None, track=True) == (runner.config_lib.small_track(), "small_track")
    assert runner.resolve_config(None, "small_track") == (runner.config_lib.small_track(), "small_track")
    assert runner.resolve_config(None, None, random_weights=True) == (runner.config_lib.tiny(), "tiny")
    assert runner.resolve_config(None, None, random_weights=True, track=True) == (runner.config_lib.tiny_track(),
                                                                                  "tiny_track")
    tracked = runner.load_model(track=True)
    assert tracked.pretrained == "small_scenes_track" and tracked.cfg.with_track_head and not tracked.random_weights
    assert "small_scenes with a track head trained on top of it" in tracked.note
    random = runner.load_model(preset="tiny", random_weights=True)
    assert random.random_weights and random.pretrained is None and random.note is None
    assert "RANDOM WEIGHTS" in random.warning and "--random-weights" in random.warning
    for preset in ("tiny", "streamvggt_1b"):
        with pytest.raises(runner.RunError, match=f"--preset {preset}: there are no shipped weights .*"
                                                  "--checkpoint .*--random-weights"):
            runner.resolve_config(None, preset)
    with pytest.raises(runner.RunError, match="unknown preset 'nope'"):
        runner.resolve_config(None, "nope")
    assert pretrained.image_size() == (112, 84) and runner.example_size(112) == (112, 84)
    assert runner.default_run_size() == runner.default_run_size(preset="small") == 112
    assert runner.default_run_size(track=True) == runner.default_run_size(preset="small_track") == 112
    assert runner.default_run_size(random_weights=True) == runner.default_run_size(preset="tiny") == 518
    assert runner.default_run_size(checkpoint="ckpt") == 518
    assert runner.default_run_size(model=shipped) == 112 and runner.default_run_size(model=random) == 518
    with pytest.raises(runner.RunError, match="--random-weights"):
        runner.load_model("ckpt", random_weights=True)


def test_a_preset_without_shipped_weights_needs_random_weights(capsys, tmp_path):
    code, out, err = run_cli(capsys, "run", "--example", "--example-frames", 2, "--out", tmp_path / "out",
                             "--preset", "tiny", *FAST)
    assert code == 2 and "Traceback" not in err
    for text in ("--preset tiny", "no shipped weights", "small_scenes for small", "--checkpoint hf:lch01/StreamVGGT",
                 "--random-weights"):
        assert text in err, (text, err)
    assert not (tmp_path / "out").exists()   # refused before the example is written


def test_random_weights_with_a_checkpoint_is_refused(capsys, tmp_path, example_input):
    for source in (["--example"], [example_input]):
        assert_refused(capsys, ["run", *source, "--out", tmp_path / "out", "--random-weights", "--checkpoint",
                                example_input, *FAST], "--random-weights", "--checkpoint")
        assert not (tmp_path / "out").exists()


def test_run_on_a_folder_prints_a_short_report_with_the_shipped_weights_note(capsys, tmp_path, example_input):
    code, out, err = run_cli(capsys, "run", example_input, "--out", tmp_path / "out", "--max-frames", 3,
                             "--capacity-frames", N, *FAST)
    assert code == 0, err
    assert NOT_RELEASED in err and NOT_RELEASED in out   # in the log and in the final report
    assert "RANDOM WEIGHTS" not in out + err and "WARNING" not in out + err
    assert "3 frames" in out and len(out.splitlines()) <= 5
    summary = eio.read_json(tmp_path / "out" / "summary.json")
    assert summary["frames"] == 3 and summary["completed"]
    assert summary["pretrained"] == "small_scenes" and summary["warnings"] == []
    assert "example_metrics" not in summary   # only the example has a ground truth to score against
    assert len(eio.read_tum(tmp_path / "out" / "trajectory_tum.txt")[0]) == 3


def test_without_size_the_shipped_weights_get_frames_of_their_training_width(capsys, tmp_path):
    folder = tmp_path / "frames"
    folder.mkdir()
    for i in range(2):
        Image.fromarray(np.full((168, 224, 3), 40 * (i + 1), np.uint8)).save(folder / f"{i}.png")
    code, out, err = run_cli(capsys, "run", folder, "--out", tmp_path / "out", "--no-compilation-cache")
    assert code == 0, err
    assert "no --size: frames are resized to 112 wide, the width the shipped weights were trained at" in err
    summary = eio.read_json(tmp_path / "out" / "summary.json")
    assert (summary["input"]["image_width"], summary["input"]["image_height"]) == (112, 84)


def write_video(path: Path, frames_folder: Path) -> Path:
    av = pytest.importorskip("av")
    with av.open(str(path), "w") as container:
        stream = container.add_stream("mpeg4", rate=5)
        stream.width, stream.height, stream.pix_fmt = 112, 84, "yuv420p"
        for frame_path in sorted(frames_folder.glob("frame_*.png")):
            frame = av.VideoFrame.from_image(Image.open(frame_path).convert("RGB"))
            container.mux(stream.encode(frame))
        container.mux(stream.encode(None))
    return path


def test_stride_and_video_input(capsys, tmp_path, example_input):
    video = write_video(tmp_path / "clip.mp4", example_input)
    code, out, err = run_cli(capsys, "run", video, "--out", tmp_path / "out", "--stride", 2, "--capacity-frames", N,
                             "--quiet", *FAST)
    assert code == 0, err
    summary = eio.read_json(tmp_path / "out" / "summary.json")
    assert summary["input"]["kind"] == "video"
    assert summary["source_indices"] == [0, 2, 4]
    assert summary["frame_names"] == ["clip_000000", "clip_000002", "clip_000004"]
    stamps, _ = eio.read_tum(tmp_path / "out" / "trajectory_tum.txt")
    assert list(stamps) == [0, 2, 4]   # timestamps are source frame numbers


# ----------------------------------------------------------------------------------------------------
# Bad input: exit 2 and a message naming the culprit
# ----------------------------------------------------------------------------------------------------


def assert_refused(capsys, argv, *needles, traceback=False):
    code, out, err = run_cli(capsys, *argv)
    assert code == 2, (code, err)
    for needle in needles:
        assert str(needle) in err, (needle, err)
    assert ("Traceback" in err) == traceback, err
    return err


def test_missing_input(capsys, tmp_path):
    missing = tmp_path / "no_such_folder"
    assert_refused(capsys, ["run", missing, "--out", tmp_path / "out", *FAST], missing, "does not exist")
    assert not (tmp_path / "out").exists()


def test_missing_input_with_debug_shows_the_traceback(capsys, tmp_path):
    missing = tmp_path / "no_such_folder"
    assert_refused(capsys, ["run", missing, "--out", tmp_path / "out", "--log-level", "debug", *FAST], missing,
                   traceback=True)


def test_empty_folder(capsys, tmp_path):
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "notes.txt").write_text("not an image")
    assert_refused(capsys, ["run", tmp_path / "empty", "--out", tmp_path / "out", *FAST], tmp_path / "empty",
                   "no images")


def test_corrupt_image(capsys, tmp_path, example_input):
    folder = copy_frames(example_input, tmp_path / "frames")
    (folder / "frame_0003.png").write_bytes(b"this is not a png")
    assert_refused(capsys, ["run", folder, "--out", tmp_path / "out", *FAST], folder / "frame_0003.png", "corrupt")


def test_frame_of_another_size(capsys, tmp_path, example_input):
    folder = copy_frames(example_input, tmp_path / "frames")
    Image.new("RGB", (140, 84), (9, 9, 9)).save(folder / "frame_0004.png")
    assert_refused(capsys, ["run", folder, "--out", tmp_path / "out", *FAST], folder / "frame_0004.png", "140x84")


def test_unreadable_video(capsys, tmp_path):
    video = tmp_path / "broken.mp4"
    video.write_bytes(b"\x00\x01 definitely not a video " * 50)
    assert_refused(capsys, ["run", video, "--out", tmp_path / "out", *FAST], video, "unreadable")


@pytest.mark.parametrize("capacity, needle", [("3", "the stream has 6 frames"), ("0", "must be >= 1"),
                                              ("100000000", "more than the")])
def test_impossible_capacity(capsys, tmp_path, example_input, capacity, needle):
    assert_refused(capsys, ["run", example_input, "--out", tmp_path / "out", "--capacity-frames", capacity, *FAST],
                   "--capacity-frames", needle)


@pytest.mark.parametrize("option, value, needle", [
    ("--stride", "0", "must be >= 1"),
    ("--size", "100", "multiple of 14"),
    ("--preset", "huge", "unknown preset"),
    ("--conf-percentile", "150", "must be <= 100"),
])
def test_bad_options(capsys, tmp_path, example_input, option, value, needle):
    assert_refused(capsys, ["run", example_input, "--out", tmp_path / "out", *FAST, option, value], option, needle)


def test_input_and_example_are_exclusive(capsys, tmp_path, example_input):
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["run", str(example_input), "--example", "--out", str(tmp_path / "out")])
    assert exit_info.value.code == 2
    assert "--example" in capsys.readouterr().err


def test_missing_checkpoint(capsys, tmp_path, example_input):
    missing = tmp_path / "nothing.pth"
    assert_refused(capsys, ["run", example_input, "--out", tmp_path / "out", "--checkpoint", missing, *FAST],
                   "--checkpoint", missing)


def test_video_of_unknown_length_needs_a_capacity(capsys, tmp_path, example_input):
    video = write_video(tmp_path / "clip.mkv", example_input)   # Matroska does not store a frame count
    assert eio.count_frames(eio.list_frames(video)) is None
    assert_refused(capsys, ["run", video, "--out", tmp_path / "out", *FAST], video, "--max-frames",
                   "--capacity-frames")


def test_video_longer_than_the_capacity_stops_at_the_capacity(capsys, tmp_path, example_input):
    video = write_video(tmp_path / "clip.mkv", example_input)
    code, out, err = run_cli(capsys, "run", video, "--out", tmp_path / "out", "--capacity-frames", 3, "--quiet",
                             *FAST)
    assert code == 2 and "--capacity-frames 3" in err and "stopped at frame 3" in err, err
    summary = eio.read_json(tmp_path / "out" / "summary.json")
    assert summary["stopped_at"] == 3 and summary["frames"] == 3 and not summary["completed"]
    assert len(eio.read_tum(tmp_path / "out" / "trajectory_tum.txt")[0]) == 3


# ----------------------------------------------------------------------------------------------------
# A run stopped at frame k keeps frames 0..k-1 and says where it stopped
# ----------------------------------------------------------------------------------------------------


def interrupt_at(monkeypatch, frame_index: int, error: BaseException):
    real = runner.pipeline.jitted_step

    def patched(cfg, camera_mode="upstream", policy="none"):
        step = real(cfg, camera_mode, policy)
        calls = []

        def step_that_fails(params, state, frame):  # no .lower: the runner calls it as it is
            if len(calls) == frame_index:
                raise error
            if not calls:  # the compiled program of the earlier runs (same shapes), not a fresh compilation
                calls.append(step.lower(params, state, frame).compile())
            else:
                calls.append(calls[0])
            return calls[0](params, state, frame)

        return step_that_fails

    monkeypatch.setattr(runner.pipeline, "jitted_step", patched)


def check_partial(out: Path, kept: int):
    summary = eio.read_json(out / "summary.json")
    assert summary["completed"] is False and summary["stopped_at"] == kept and summary["frames"] == kept
    assert summary["error"]
    assert sorted(p.stem for p in (out / "frames").glob("*.npz")) == [f"frame_{i:04d}" for i in range(kept)]
    assert sorted(p.stem for p in (out / "depth").glob("*.png")) == [f"frame_{i:04d}" for i in range(kept)]
    for i in range(kept):
        eio.read_frame_npz(out / "frames" / f"frame_{i:04d}.npz")   # complete, readable files
    assert len(eio.read_tum(out / "trajectory_tum.txt")[0]) == kept
    assert len(eio.read_ply(out / "points.ply")[0]) > 0
    assert eio.read_intrinsics_json(out / "intrinsics.json")["intrinsics"].shape == (kept, 3, 3)
    assert not [p for p in out.rglob(".*") if p.is_file()]
    return summary


def test_keyboard_interrupt_at_frame_2(capsys, tmp_path, example_input, monkeypatch):
    interrupt_at(monkeypatch, 2, KeyboardInterrupt())
    code, out, err = run_cli(capsys, "run", example_input, "--out", tmp_path / "out", "--quiet", *FAST)
    assert code == 130
    assert "interrupted" in err and "stopped at frame 2" in err
    summary = check_partial(tmp_path / "out", 2)
    assert "KeyboardInterrupt" in summary["error"]


def test_exception_at_frame_2_from_python(tmp_path, example_input, monkeypatch):
    interrupt_at(monkeypatch, 2, RuntimeError("device lost"))
    with pytest.raises(RuntimeError, match="device lost") as error:
        runner.run_stream_to_dir(example_input, tmp_path / "out", size=SIZE, progress=False)
    assert error.value.summary["stopped_at"] == 2
    summary = check_partial(tmp_path / "out", 2)
    assert "device lost" in summary["error"]


def test_truncated_image_mid_stream(capsys, tmp_path, example_input):
    """A frame whose header is fine but whose pixels are cut off fails when it is decoded: frames before it stay."""
    folder = copy_frames(example_input, tmp_path / "frames")
    data = (folder / "frame_0002.png").read_bytes()
    (folder / "frame_0002.png").write_bytes(data[: len(data) // 2])
    code, out, err = run_cli(capsys, "run", folder, "--out", tmp_path / "out", "--quiet", *FAST)
    assert code == 2, err
    assert str(folder / "frame_0002.png") in err and "stopped at frame 2" in err and "Traceback" not in err
    check_partial(tmp_path / "out", 2)


# ----------------------------------------------------------------------------------------------------
# Checkpoints: convert round trip, on-the-fly conversion and its cache, refusals listing the offenders
# ----------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def tiny_state_dict():
    cfg, sd, _, _ = goldens.load("tiny_conv")
    assert cfg == runner.config_lib.tiny()
    return sd


def save_pth(path: Path, state_dict: dict) -> Path:
    torch = pytest.importorskip("torch")
    torch.save({k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in state_dict.items()}, path)
    return path


def test_convert_round_trip_and_run_with_it(capsys, tmp_path, tiny_state_dict, example_input):
    from weights_convert import convert_state_dict, load_checkpoint

    pth = save_pth(tmp_path / "tiny.pth", tiny_state_dict)
    code, out, err = run_cli(capsys, "convert", pth, tmp_path / "ckpt", "--preset", "tiny")
    assert code == 0, err
    assert "mapped" in out and "skipped 0" in out
    params, cfg = load_checkpoint(tmp_path / "ckpt")
    assert cfg == runner.config_lib.tiny()
    expected, _ = convert_state_dict(tiny_state_dict, cfg)
    flat, reference = jax.tree_util.tree_leaves_with_path(params), dict(jax.tree_util.tree_leaves_with_path(expected))
    assert len(flat) == len(reference)
    for path, leaf in flat:
        np.testing.assert_array_equal(np.asarray(leaf), reference[path])

    code, out, err = run_cli(capsys, "run", example_input, "--out", tmp_path / "out", "--checkpoint",
                             tmp_path / "ckpt", "--quiet", *FAST)
    assert code == 0, err
    assert "RANDOM WEIGHTS" not in out + err
    summary = eio.read_json(tmp_path / "out" / "summary.json")
    assert summary["random_weights"] is False and summary["warnings"] == []
    assert summary["pretrained"] is None and summary["notes"] == [] and NOT_RELEASED not in out + err
    assert summary["model"]["config_name"] == "tiny" and summary["model"]["checkpoint"] == str(tmp_path / "ckpt")


def test_torch_checkpoint_converted_on_the_fly_and_cached(capsys, tmp_path, tiny_state_dict, example_input):
    pth = save_pth(tmp_path / "tiny.pth", tiny_state_dict)
    argv = ["run", example_input, "--out", tmp_path / "out", "--checkpoint", pth, "--preset", "tiny",
            "--cache-dir", tmp_path / "cache", "--max-frames", 2, "--capacity-frames", N, *FAST]
    code, out, err = run_cli(capsys, *argv)
    assert code == 0, err
    entries = [p for p in (tmp_path / "cache").iterdir() if not p.name.startswith(".") and p.name != "xla"]
    assert len(entries) == 1 and entries[0].name.startswith("tiny-tiny-")
    first = eio.read_json(tmp_path / "out" / "summary.json")
    assert first["model"]["conversion"]["mapped"] > 0 and first["random_weights"] is False
    code, out, err = run_cli(capsys, *argv, "--overwrite")
    assert code == 0, err
    assert "using the converted copy" in err
    second = eio.read_json(tmp_path / "out" / "summary.json")
    assert second["model"]["conversion"] is None   # loaded from the cache this time
    a = eio.read_frame_npz(tmp_path / "out" / "frames" / "frame_0001.npz")
    assert np.isfinite(a["depth"]).all()


def test_checkpoint_with_missing_and_extra_keys_is_refused_listing_them(capsys, tmp_path, tiny_state_dict,
                                                                         example_input):
    bad = dict(tiny_state_dict)
    del bad["depth_head.norm.weight"]
    bad["aggregator.bogus.weight"] = np.zeros(3, np.float32)
    pth = save_pth(tmp_path / "bad.pth", bad)
    err = assert_refused(capsys, ["convert", pth, tmp_path / "ckpt", "--preset", "tiny"], pth,
                         "depth_head/norm/scale", "aggregator.bogus.weight", "unmapped 1", "unfilled 1")
    assert not (tmp_path / "ckpt").exists()
    assert "mapped" in err
    assert_refused(capsys, ["run", example_input, "--out", tmp_path / "out", "--checkpoint", pth, "--preset", "tiny",
                            "--cache-dir", tmp_path / "cache", *FAST],
                   pth, "depth_head/norm/scale", "aggregator.bogus.weight")


def test_checkpoint_of_another_preset_is_refused(capsys, tmp_path, tiny_state_dict, example_input):
    pth = save_pth(tmp_path / "tiny.pth", tiny_state_dict)
    err = assert_refused(capsys, ["convert", pth, tmp_path / "ckpt", "--preset", "tiny_dino"], pth, "tiny_dino",
                         "unmapped", "--preset tiny")   # it suggests the preset the checkpoint fits
    assert "more (--log-level debug lists them all)" in err or len(err.splitlines()) < 60


def test_orbax_checkpoint_with_missing_and_extra_leaves_is_refused(capsys, tmp_path, tiny_state_dict,
                                                                   example_input):
    from weights_convert import convert_state_dict, save_checkpoint

    params, _ = convert_state_dict(tiny_state_dict, runner.config_lib.tiny())
    del params["depth_head"]["norm"]
    params["bogus"] = {"w": np.zeros(3, np.float32)}
    save_checkpoint(tmp_path / "ckpt", params, runner.config_lib.tiny())
    assert_refused(capsys, ["run", example_input, "--out", tmp_path / "out", "--checkpoint", tmp_path / "ckpt",
                            *FAST], tmp_path / "ckpt", "depth_head.norm", "bogus")
    assert not (tmp_path / "out").exists()


def test_python_m_weights_convert(tmp_path, tiny_state_dict):
    pth = save_pth(tmp_path / "tiny.pth", tiny_state_dict)
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    result = subprocess.run([sys.executable, "-m", "weights_convert", str(pth), str(tmp_path / "ckpt"), "--preset",
                             "tiny"], capture_output=True, text=True, env=env, timeout=300)
    assert result.returncode == 0, result.stderr
    assert "mapped" in result.stdout
    assert (tmp_path / "ckpt" / "evict3r_config.json").exists()
    result = subprocess.run([sys.executable, "-m", "weights_convert", str(tmp_path / "missing.pth"),
                             str(tmp_path / "ckpt2")], capture_output=True, text=True, env=env, timeout=300)
    assert result.returncode == 2 and "missing.pth" in result.stderr and "Traceback" not in result.stderr


# ----------------------------------------------------------------------------------------------------
# Sub-commands provided by other modules
# ----------------------------------------------------------------------------------------------------


def test_external_subcommands_are_forwarded(monkeypatch, capsys):
    import types

    seen = {}
    fake = types.ModuleType("fake_benchmark")
    fake.main = lambda argv: seen.setdefault("argv", argv) and 0
    monkeypatch.setitem(sys.modules, "fake_benchmark", fake)
    monkeypatch.setitem(cli.EXTERNAL_COMMANDS, "benchmark", ("fake_benchmark", "a fake benchmark"))
    monkeypatch.setattr(cli, "_module_exists", lambda name: name in sys.modules or name == "fake_benchmark")
    assert cli.main(["benchmark", "--frames", "3"]) == 0
    assert seen["argv"] == ["--frames", "3"]
    assert "benchmark" in cli.build_parser().format_help()


def test_help_lists_the_commands(capsys):
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["--help"])
    assert exit_info.value.code == 0
    out = capsys.readouterr().out
    assert "run" in out and "convert" in out
    assert cli.main([]) == 2
    with pytest.raises(SystemExit):
        cli.main(["run", "--help"])
    run_help = " ".join(capsys.readouterr().out.split())
    assert "--random-weights" in run_help and "trained on generated scenes only (not the released checkpoint)" in \
        run_help


def test_run_with_an_eviction_budget_holds_it(capsys, tmp_path, example_input):
    out = tmp_path / "evicting"
    tokens_per_frame = 5 + (84 // 14) * (112 // 14)
    code, stdout, _ = run_cli(capsys, "run", example_input, "--out", out, "--policy", "evict3r", "--budget",
                              f"{2 * tokens_per_frame}tok", "--quiet", *FAST)
    assert code == 0
    summary = eio.read_json(out / "summary.json")
    assert summary["completed"] and summary["model"]["policy"] == "evict3r"
    assert sum(summary["evicted_tokens_per_layer"]) > 0
    assert sum(summary["valid_tokens_per_layer"]) <= 4 * 2 * tokens_per_frame  # 4 layers (small's) x the budget
    assert len(list((out / "frames").glob("*.npz"))) == N


@pytest.mark.parametrize("argv,needle", [
    (["--policy", "evict3r"], "needs --budget"),
    (["--policy", "evict3r", "--budget", "lots"], "option --budget lots"),
    (["--policy", "evict3r", "--budget", "10tok"], "hard-protected"),
    (["--policy", "none", "--budget", "0.5"], "takes no budget"),
    (["--policy", "lru", "--budget", "0.5"], "option --policy lru"),
])
def test_impossible_budgets_are_refused(capsys, tmp_path, example_input, argv, needle):
    assert_refused(capsys, ["run", example_input, "--out", tmp_path / "o", *argv, *FAST], needle)


def test_the_converter_does_not_import_the_tool():
    """Imports go one way (DESIGN.md): the tool uses the converter, never the other way round."""
    code = ("import sys, weights_convert, weights_convert.files, weights_convert.__main__; "
            "print([m for m in sys.modules if m.startswith(('evict3r_jax.cli', 'evict3r_jax.runner'))])")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                            env={**os.environ, "JAX_PLATFORMS": "cpu"})
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "[]"

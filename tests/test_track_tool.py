"""`evict3r-jax run --track`: query points tracked per frame under an eviction budget (tiny_track preset)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from evict3r_jax import cli
from evict3r_jax.runner import RunError, tracking

FRAMES = 3
SIZE = 56  # the example at width 56 is 56x42


def run_cli(capsys, *argv):
    code = cli.main(list(argv))
    captured = capsys.readouterr()
    return code, captured.out, captured.err


@pytest.fixture(scope="module")
def tracked(tmp_path_factory):
    out = tmp_path_factory.mktemp("tracked")
    code = cli.main(["run", "--example", "--example-frames", str(FRAMES), "--size", str(SIZE), "--out", str(out),
                     "--preset", "tiny_track", "--random-weights", "--budget", "0.5", "--track", "grid:3", "-q",
                     "--no-compilation-cache"])
    assert code == 0
    return out


def test_track_grid_under_budget(tracked):
    summary = json.loads((tracked / "summary.json").read_text())
    assert summary["completed"] and summary["model"]["policy"] == "evict3r"
    assert summary["track"]["spec"] == "grid:3" and summary["track"]["mode"] == "query"
    assert summary["track"]["num_points"] == 9
    assert summary["outputs"]["tracks_npz"] == "tracks.npz" and summary["outputs"]["tracks_png"] == "tracks.png"
    assert sum(summary["evicted_tokens_per_layer"]) > 0  # the budget did evict while tracking
    names = summary["frame_names"]
    assert len(names) == FRAMES
    per_frame = []
    for name in names:
        with np.load(tracked / "frames" / f"{name}.npz") as frame:
            assert frame["track"].shape == (9, 2)
            assert frame["track_vis"].shape == (9,) and frame["track_conf"].shape == (9,)
            assert frame["depth"].shape == (42, 56)
            per_frame.append(frame["track"])
    with np.load(tracked / "tracks.npz") as tracks:
        assert tracks["tracks"].shape == (FRAMES, 9, 2)
        assert tracks["vis"].shape == (FRAMES, 9) and tracks["conf"].shape == (FRAMES, 9)
        assert tracks["query_points"].shape == (9, 2)
        np.testing.assert_array_equal(tracks["tracks"], np.stack(per_frame))
        assert np.isfinite(tracks["tracks"]).all() and np.isfinite(tracks["conf"]).all()
        # Frame 0 is the query frame: its track is the query grid; "query" mode moves the later frames' tracks.
        np.testing.assert_allclose(tracks["tracks"][0], tracks["query_points"], atol=1e-5)
        np.testing.assert_allclose(tracks["query_points"], tracking.query_points("grid:3", (56, 42)))
        assert np.abs(tracks["tracks"][-1] - tracks["query_points"]).max() > 1e-3


def test_tracks_png_draws_over_last_frame(tracked):
    summary = json.loads((tracked / "summary.json").read_text())
    scale = summary["outputs"]["tracks_png_scale"]
    picture = np.asarray(Image.open(tracked / "tracks.png").convert("RGB"))
    with np.load(tracked / "frames" / f"{summary['frame_names'][-1]}.npz") as frame:
        image = frame["image"]
    assert picture.shape == (42 * scale, 56 * scale, 3)
    plain = np.asarray(Image.fromarray(image).resize((56 * scale, 42 * scale), Image.NEAREST))
    changed = np.any(picture != plain, axis=-1).mean()
    assert 0.001 < changed < 0.5  # tracks drawn, the frame still there


def test_points_file_parsing(tmp_path):
    path = tmp_path / "points.txt"
    path.write_text("# x y\n1 2\n\n 30.5, 20\n55 41\n")
    kind, points = tracking.parse_spec(str(path))
    assert kind == "points"
    np.testing.assert_array_equal(points, np.float32([[1, 2], [30.5, 20], [55, 41]]))
    np.testing.assert_array_equal(tracking.query_points(str(path), (56, 42)), points)
    assert tracking.parse_spec("grid:4") == ("grid", 4)
    assert tracking.query_points("grid:4", (56, 42)).shape == (16, 2)
    with pytest.raises(RunError, match="outside the preprocessed frame"):
        tracking.query_points(str(path), (50, 42))
    for bad, match in [("grid:0", "grid side"), ("grid:x", "grid:N"), (str(tmp_path / "nope.txt"), "no such")]:
        with pytest.raises(RunError, match=match):
            tracking.parse_spec(bad)
    for text, match in [("1 2 3\n", "line 1"), ("1 2\nx y\n", "line 2"), ("1 nan\n", "line 1"), ("# only\n", "no points")]:
        path.write_text(text)
        with pytest.raises(RunError, match=match):
            tracking.parse_spec(str(path))


@pytest.mark.parametrize("content, extra, message", [
    ("1 2\n3 oops\n", (), "line 2"),
    ("10 10\n60 10\n", (), "point 2 (60, 10) is outside"),
    (None, ("--preset", "tiny", "--random-weights"), "has no track head"),
    (None, ("--preset", "tiny_track", "--random-weights", "--checkpoint-every", "2"), "--checkpoint-every"),
])
def test_refusals_exit_2(tmp_path, capsys, content, extra, message):
    track = "grid:3"
    if content is not None:
        track = str(tmp_path / "points.txt")
        (tmp_path / "points.txt").write_text(content)
        extra = ("--preset", "tiny_track", "--random-weights")
    out = tmp_path / "out"
    code, _, err = run_cli(capsys, "run", "--example", "--example-frames", "2", "--size", str(SIZE), "--out",
                           str(out), "--track", track, "-q", *extra)
    assert code == 2, err
    assert message in err
    if content is not None:
        assert track in err  # the message names the file
    assert not (out / "frames").exists()  # refused before anything was streamed


def test_track_mode_choice(capsys):
    with pytest.raises(SystemExit) as raised:
        cli.main(["run", "--example", "--out", "x", "--track", "grid:2", "--track-mode", "sideways"])
    assert raised.value.code == 2
    assert "--track-mode" in capsys.readouterr().err
    with pytest.raises(RunError, match="--track-mode"):
        from evict3r_jax.runner.options import RunOptions, check_options

        check_options(RunOptions(track="grid:2", track_mode="sideways"))


def test_track_without_options_uses_the_shipped_head_and_scores_as_track_eval(tmp_path, capsys):
    """`run --example --track grid:8` and nothing else: the shipped small_scenes_track (said in the summary and
    the report), its tracks scored against the example's ground truth exactly as train.track_eval scores the
    streaming tracker (mode "query", full cache) on the same frames."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from evict3r_jax import io as eio
    from evict3r_jax import pretrained, track_truth
    from evict3r_jax.train import track_eval

    out = tmp_path / "out"
    code, stdout, err = run_cli(capsys, "run", "--example", "--example-frames", "6", "--out", str(out),
                                "--track", "grid:8", "--no-compilation-cache")
    assert code == 0, err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["pretrained"] == "small_scenes_track" and summary["random_weights"] is False
    assert "shipped weights small_scenes_track" in stdout and "tracks vs ground truth" in stdout
    scored = summary["example_metrics"]["tracks"]

    cfg, params = pretrained.load_pretrained("small_scenes_track")
    width = eio.read_frame_npz(out / "frames" / "frame_0000.npz")["depth"].shape[1]
    images = np.stack([frame.image for frame in eio.iter_frames(out / "input", target=width)])  # as the run read them
    written = np.load(out / "tracks.npz")
    tracks, vis = track_eval.stream_tracks(jax.tree_util.tree_map(jnp.asarray, params), cfg, images,
                                           written["query_points"], "query")
    np.testing.assert_allclose(written["tracks"], tracks, atol=1e-3)
    truth = eio.read_frame_npz(out / "input" / "ground_truth.npz")
    gt = track_truth.ground_truth_tracks(track_truth.SequenceCameras(truth["depth"], truth["extrinsic"],
                                                                     truth["intrinsic"]), written["query_points"])
    expected = track_eval.summarise(*track_eval.errors(tracks, vis, gt))
    assert scored["visible_points"] == expected["visible_points"] > 0
    for key in ("median_px", "mean_px", "within_4px", "vis_acc"):
        assert abs(scored[key] - expected[key]) < 1e-3, (key, scored[key], expected[key])

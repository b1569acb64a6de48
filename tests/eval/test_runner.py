"""The evaluation runner end to end on the fake dataset trees: tiny random weights, a few frames.

Shapes repeat on purpose (the fake Sintel frames give 518x210 inputs for video depth and for pose, 3 frames
each), so the jitted steps the runner caches compile once for both tasks.
"""

import csv
import json
import os
import shutil

import numpy as np
import pytest

from evict3r_jax import config, model
from evict3r_jax.eval import datasets, runner
from evict3r_jax.eval.fake_data import write_fake_datasets


@pytest.fixture(scope="module")
def fake_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("fake_eval")
    write_fake_datasets(root)
    return root


@pytest.fixture(scope="module")
def tiny():
    cfg = config.tiny()
    return model.init_params(cfg, seed=0), cfg


def read_csv(path):
    with open(path, newline="") as file:
        return list(csv.DictReader(file))


def check_outputs(results, out_dir, task_slug, methods, groups, metric_keys, timed=True):
    files = {kind: os.path.basename(path) for kind, path in results["files"].items()}
    assert files == {"markdown": f"{task_slug}.md", "csv": f"{task_slug}.csv",
                     "per_dataset_csv": f"{task_slug}_per_dataset.csv", "json": f"{task_slug}.json"}
    assert results["methods"] == methods
    assert [group["label"] for group in results["groups"]] == groups

    rows = read_csv(out_dir / f"{task_slug}.csv")
    assert [row["method"] for row in rows] == methods
    for group in groups:
        for key in metric_keys:
            column = f"{group}/{key}"
            assert column in rows[0], column
            assert all(row[column] != "" and np.isfinite(float(row[column])) for row in rows), column
    for column in ("kv_alloc_bytes", "kv_used_bytes", "ms_per_frame", "skipped"):
        assert column in rows[0]
        if column != "ms_per_frame" or timed:  # a one-frame stream has no step after the compiling one
            assert all(row[column] != "" for row in rows), column

    detail = read_csv(out_dir / f"{task_slug}_per_dataset.csv")
    assert [(row["dataset"] + ("@" + row["density"] if row["density"] else ""), row["method"]) for row in detail] \
        == [(group, method) for group in groups for method in methods]
    assert all(int(row["kv_used_bytes"]) <= int(row["kv_alloc_bytes"]) for row in detail)

    text = (out_dir / f"{task_slug}.md").read_text()
    assert ("RANDOM WEIGHTS" in text) == bool(results["model"].get("random_weights"))   # which weights made it
    if results["model"].get("pretrained"):
        assert "the shipped weights" in text
    header = next(line for line in text.splitlines() if line.startswith("| method |"))
    for group in groups:
        assert f"| {group} " in header or f" {group} " in header
    assert "KV alloc MiB" in header and "KV used MiB" in header and "ms/frame" in header
    for method in methods:
        assert f"| {method} |" in text

    saved = json.loads((out_dir / f"{task_slug}.json").read_text())
    assert saved["methods"] == methods and saved["task"] == results["task"]
    return rows


def group_average(results, label, method):
    group = next(group for group in results["groups"] if group["label"] == label)
    return group["methods"][method]


def test_video_depth_end_to_end_and_full_budget_equals_baseline(fake_root, tiny, tmp_path):
    params, cfg = tiny
    results = runner.run_eval("video-depth", fake_root, params=params, cfg=cfg, datasets=["sintel"],
                              budgets=[1.0], out_dir=tmp_path, max_sequences=2,
                              model_info={"config_name": "tiny", "random_weights": True, "seed": 0})
    check_outputs(results, tmp_path, "video_depth", ["full cache", "evict3r@1"], ["sintel"],
                  ["abs_rel", "delta_1.25", "rmse", "valid_pixels"])
    full = group_average(results, "sintel", "full cache")
    budget = group_average(results, "sintel", "evict3r@1")
    assert full["evaluated"] == budget["evaluated"] == 2 and full["frames"] == 6
    # A budget covering every token keeps everything: identical predictions, identical metrics
    # (a one-budget sweep is bit-identical to the single stream).
    assert budget["average"] == pytest.approx(full["average"], rel=1e-9, abs=1e-12)
    for base_seq, budget_seq in zip(full["per_sequence"], budget["per_sequence"]):
        assert budget_seq["metrics"] == pytest.approx(base_seq["metrics"], rel=1e-9, abs=1e-12)
        assert budget_seq["peak_tokens_per_layer"] == base_seq["peak_tokens_per_layer"] == 3 * cfg.tokens_per_frame(210, 518)
    # Memory and latency are filled in; the baseline allocates exactly its T frames of slots.
    from evict3r_jax.budgets import bytes_per_slot
    import jax.numpy as jnp

    slot = bytes_per_slot(cfg, jnp.float32, jnp.float32)
    assert full["memory"]["kv_used_bytes"] == cfg.depth * 3 * cfg.tokens_per_frame(210, 518) * slot
    assert full["memory"]["kv_alloc_bytes"] == cfg.depth * 2048 * slot  # 1680 slots, whole 1024-key blocks
    assert budget["memory"]["kv_alloc_bytes"] >= budget["memory"]["kv_used_bytes"] > 0
    assert full["latency"]["timed_frames"] == 4 and full["latency"]["ms_per_frame"] > 0
    assert full["peak_rss_mib"] > 0


def test_pose_via_main_on_generated_fake_data(tmp_path, capsys):
    out = tmp_path / "out"
    code = runner.main(["pose", "--fake-data", "--out", str(out), "--datasets", "sintel", "--max-sequences", "2",
                        "--budgets", "1.0", "--log-level", "warning"])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert "weights: the shipped small_scenes" in captured.err   # no --checkpoint: the shipped weights, said so
    assert (out / "fake_data" / "tum").is_dir() and (out / "fake_data" / "neural_rgbd").is_dir()
    results = json.loads((out / "pose.json").read_text())
    methods = ["full cache", "evict3r@1.0"]
    check_outputs(results, out, "pose", methods, ["sintel"], ["ate", "rpe_trans", "rpe_rot"])
    assert "| method | sintel ATE↓ | sintel RPE-t↓ | sintel RPE-r°↓ |" in captured.out
    group = results["groups"][0]["methods"]
    for method in methods:
        assert group[method]["evaluated"] + group[method]["skipped"] == 2
    assert group["evict3r@1.0"]["skipped"] == group["full cache"]["skipped"]
    if group["full cache"]["evaluated"]:
        assert group["evict3r@1.0"]["average"] == pytest.approx(group["full cache"]["average"], rel=1e-9, abs=1e-12)


def test_recon_end_to_end(fake_root, tiny, tmp_path):
    params, cfg = tiny
    results = runner.run_eval("recon", fake_root, params=params, cfg=cfg, datasets=["7scenes"], densities=["1x"],
                              budgets=["1.0", "0.5"], out_dir=tmp_path, max_sequences=1,
                              model_info={"config_name": "tiny", "random_weights": True, "seed": 0})
    methods = ["full cache", "evict3r@1.0", "evict3r@0.5"]
    check_outputs(results, tmp_path, "recon", methods, ["7scenes@1x"],
                  ["acc", "acc_med", "comp", "comp_med", "nc", "nc_med"], timed=False)
    header = next(line for line in (tmp_path / "recon.md").read_text().splitlines() if line.startswith("| method"))
    assert "7scenes@1x Acc↓" in header and "7scenes@1x NC↑" in header
    full = group_average(results, "7scenes@1x", "full cache")
    budget = group_average(results, "7scenes@1x", "evict3r@1.0")
    half = group_average(results, "7scenes@1x", "evict3r@0.5")
    # 7-Scenes' [::200] of the 5 fake frames is frame 0 alone: P = 0.5 is half a frame, below frame 0's
    # never-evicted tokens, so it is raised to them and counted.
    assert full["frames"] == 1 and half["clamped"] == 1 and budget["clamped"] == 0
    assert "raised to frame 0" in (tmp_path / "recon.md").read_text()
    assert full["latency"]["timed_frames"] == 0 and full["latency"]["ms_per_frame"] is None
    assert budget["average"] == pytest.approx(full["average"], rel=1e-3, abs=1e-4)
    assert half["average"] == pytest.approx(full["average"], rel=1e-3, abs=1e-4)


def test_plan_and_budget_parsing(fake_root):
    groups = runner.plan_eval("recon", fake_root, densities=["1x", "8x", "10x"])
    assert [group.label for group in groups] == ["7scenes@1x", "7scenes@8x", "nrgbd@1x", "nrgbd@10x"]
    assert [group.label for group in runner.plan_eval("recon", fake_root)] == [
        "7scenes@1x", "7scenes@2x", "7scenes@8x", "nrgbd@1x", "nrgbd@2.5x", "nrgbd@10x"]
    assert len(runner.plan_eval("pose", fake_root, ["sintel"])[0].sequences) == 14
    assert runner.plan_eval("video-depth", fake_root, max_sequences=3)[0].sequences[:1] == ("alley_2",)
    with pytest.raises(runner.EvalError, match="3x"):
        runner.plan_eval("recon", fake_root, densities=["1x", "3x"])
    with pytest.raises(runner.EvalError, match="tum"):
        runner.plan_eval("video-depth", fake_root, ["tum"])
    specs = runner.parse_budgets("0.5, 2000tok,512MB")
    assert [(s.label, s.kind) for s in specs] == [("0.5", "fraction"), ("2000tok", "tokens"), ("512MB", "bytes")]
    assert specs[0].resolve(40).horizon_frames == 40
    with pytest.raises(runner.EvalError, match="1.5"):
        runner.parse_budgets([1.5])


def test_small_fraction_of_a_short_sequence_is_raised_to_frame_zero(tiny):
    params, cfg = tiny
    specs = runner.parse_budgets([0.1, 1.0])
    resolved = runner._resolve_budgets(cfg, (28, 42), "evict3r", specs, horizon=5, temp=1.5, camera_frames=5)
    assert resolved[0].clamped and resolved[0].budget.kind == "tokens"
    assert resolved[0].budget.value == cfg.tokens_per_frame(28, 42)
    assert not resolved[1].clamped and resolved[1].budget.horizon_frames == 5


def test_missing_dataset_folder_is_named(fake_root, tmp_path, capsys):
    root = tmp_path / "data"
    root.mkdir()
    shutil.copytree(fake_root / "sintel", root / "sintel")
    with pytest.raises(datasets.DatasetLayoutError, match="kitti"):
        runner.plan_eval("video-depth", root)
    code = runner.main(["video-depth", "--data", str(root), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert code == 2
    assert "error: KITTI images" in err and str(root / "kitti") in err
    assert "Traceback" not in err
    # Checked before any weights are loaded or anything is written.
    assert not (tmp_path / "out").exists()
    code = runner.main(["recon", "--data", str(tmp_path / "nowhere"), "--out", str(tmp_path / "out")])
    assert code == 2 and "nowhere" in capsys.readouterr().err
    code = runner.main(["pose", "--data", str(root), "--datasets", "kitti", "--out", str(tmp_path / "out")])
    assert code == 2 and "kitti" in capsys.readouterr().err

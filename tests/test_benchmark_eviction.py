"""Smoke tests of evict3r_jax.benchmarks.cache on the tiny preset, 3 frames (nothing is timed against a bound)."""

import json
import math
import os

import numpy as np
import pytest

from evict3r_jax.benchmarks import cache as be
from evict3r_jax import config

H, W, FRAMES, P = 28, 42, 3, 0.5


def _runs_by_policy(result):
    return {r["policy"]: r for r in result["runs"] if r["kind"] == "jax"}


def test_eviction_benchmark_prints_tables_with_sane_numbers(capsys, tmp_path):
    out = tmp_path / "bench.json"
    assert be.main(["--preset", "tiny", "--height", str(H), "--width", str(W), "--frames", str(FRAMES),
                    "--p", str(P), "--exact-scores", "off", "--no-pin", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    for heading in ("1. Memory against frames", "2. Per-frame latency against frame index",
                    "4. Cost of the exact statistic"):
        assert heading in text
    assert "| policy | budget | capacity slots/layer | frames | alloc MiB |" in text
    assert "ratio with/without" in text and "3. The official Evict3R code" not in text

    result = json.loads(out.read_text())
    runs = _runs_by_policy(result)
    assert set(runs) == {"none", "evict3r", "window"}
    cfg = config.tiny()
    n = cfg.tokens_per_frame(H, W)
    budget = P * FRAMES * n  # Budget.fraction(P, horizon = max frames), tokens per layer
    for r in runs.values():
        assert len(r["ms"]) == FRAMES and all(ms > 0 for ms in r["ms"])
        assert r["compile_s"] > 0 and r["peak_rss"][-1] >= r["rss_after_imports"] > 0
        assert all(a <= b for a, b in zip(r["peak_rss"], r["peak_rss"][1:]))  # a high-water mark
        assert not any(r["overflow"]) and sum(r["clipped"]) == 0
        # allocated bytes are exactly the slots: depth x capacity x bytes per slot (+ the camera cache)
        alloc = r["alloc_bytes"]
        slots = alloc["kv_keys_values"] + alloc["kv_metadata"] + alloc["eviction_scores"]
        assert slots == cfg.depth * r["capacity"] * r["bytes_per_slot"]
        # in use never exceeds what is allocated
        assert max(sum(v) for v in r["valid_before"]) <= cfg.depth * r["capacity"]

    none, ev, win = runs["none"], runs["evict3r"], runs["window"]
    assert none["capacity"] == FRAMES * n and none["valid"][-1] == [FRAMES * n] * cfg.depth
    assert ev["capacity"] == win["capacity"] == math.ceil(1.5 * budget) + n
    assert ev["valid"][0] == [n] * cfg.depth                      # frame 0 is under the budget
    assert sum(ev["valid"][-1]) <= cfg.depth * budget and min(ev["valid"][-1]) >= n  # frame 0 protected
    assert sum(win["valid"][-1]) <= cfg.depth * budget
    assert all(sum(e) > 0 for e in ev["evicted"][1:])            # over budget from frame 1 on: it evicts
    # the printed memory row of none is its own reference
    assert f"| none | - | {FRAMES * n} | {FRAMES} |" in text and "| 1.00 | " in text


@pytest.mark.slow  # heavy; run with -m slow
def test_eviction_benchmark_in_bf16_halves_the_kv_bytes(capsys, tmp_path):
    out = tmp_path / "bench.json"
    assert be.main(["--preset", "tiny", "--height", str(H), "--width", str(W), "--frames", "2", "--p", str(P),
                    "--no-pin", "--dtype", "bfloat16", "--json", str(out)]) == 0
    assert "OUR SIDE IN BF16" in capsys.readouterr().out
    runs = _runs_by_policy(json.loads(out.read_text()))
    cfg = config.tiny()
    for r in runs.values():
        assert r["kv_bytes_per_token"] == 2 * cfg.num_heads * cfg.head_dim * 2 and all(ms > 0 for ms in r["ms"])


def test_helpers():
    assert be.slope([100.0, 1.0, 3.0, 5.0, 7.0]) == pytest.approx(2.0)
    assert be.slope([5.0, 1.0]) == 0.0
    assert be.mean_after_first([100.0, 2.0, 4.0]) == 3.0
    assert [k for k, _ in be._buckets([9.0] + [1.0] * 8)] == ["0", "1-2", "3-4", "5-6", "7-8"]
    a, b = be.make_frame(3, 28, 42, seed=1), be.make_frame(3, 28, 42, seed=1)
    assert a.shape == (28, 42, 3) and a.dtype == np.float32 and np.array_equal(a, b)
    assert 0 <= a.min() and a.max() <= 1 and not np.array_equal(a, be.make_frame(4, 28, 42, seed=1))
    assert be._int_list("8, 16,32") == [8, 16, 32] and be._float_list("0.5,0.1") == [0.5, 0.1]


@pytest.mark.upstream
def test_official_comparison_runs(capsys, tmp_path):
    """Table 3 against the official Evict3R code (EVICT3R_SRC: StreamVGGT src/ with the five Evict3R files)."""
    src = os.environ.get("EVICT3R_SRC")
    if not src:
        pytest.skip("EVICT3R_SRC is not set (StreamVGGT src/ with the Evict3R files applied)")
    out = tmp_path / "bench.json"
    assert be.main(["--preset", "tiny", "--height", str(H), "--width", str(W), "--frames", str(FRAMES),
                    "--p", str(P), "--ev-src", src, "--ev-only", "--no-pin", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "3. The official Evict3R code" in text and "latency torch/jax" in text
    result = json.loads(out.read_text())
    torch_runs = [r for r in result["runs"] if r["kind"] == "torch"]
    jax_runs = [r for r in result["runs"] if r["kind"] == "jax"]
    assert len(torch_runs) == len(jax_runs) == 2  # none and P
    for th, jx in zip(torch_runs, jax_runs):
        assert len(th["ms"]) == len(jx["ms"]) == FRAMES and min(th["ms"]) > 0
        # same weights and frames: the camera outputs agree
        pose_t, pose_j = np.asarray(th["pose_enc"]), np.asarray(jx["pose_enc"])
        assert np.abs(pose_t - pose_j).max() <= 1e-3 * np.abs(pose_t).max()
        # equal budgets: the per-layer cache lengths after each eviction are equal
        for lt, lj in zip(th["lengths_after"], jx["valid"]):
            assert lt == lj


@pytest.mark.slow  # heavy; run with -m slow
def test_sweep_table_compares_one_program_with_each_budget_alone(capsys, tmp_path):
    out = tmp_path / "bench.json"
    assert be.main(["--preset", "tiny", "--height", str(H), "--width", str(W), "--frames", "4", "--p", "0.5,0.3",
                    "--sweep", "--no-pin", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "5. Budget sweep: P = 0.5, 0.3 in one compiled program" in text
    assert "| sweep, members layout | own |" in text and "| sweep, stacked layout |" in text
    assert "members: sweep / the costliest budget alone:" in text and "stacked: sweep / the costliest" in text
    runs = [r for r in json.loads(out.read_text())["runs"] if r.get("table") == "sweep"]
    singles, sweeps = [r for r in runs if not r["sweep"]], {r["sweep_layout"]: r for r in runs if r["sweep"]}
    assert len(singles) == 2 and set(sweeps) == {"members", "stacked"}
    for sweep in sweeps.values():
        assert [b["value"] for b in sweep["sweep"]] == [0.5, 0.3]
    largest = max(r["capacity"] for r in singles)
    assert sweeps["stacked"]["capacity"] == largest   # every member at the largest plan
    # the members layout allocates each budget's own plan: the sum of the singles' caches
    assert (sweeps["members"]["alloc_bytes"]["kv_keys_values"]
            == sum(r["alloc_bytes"]["kv_keys_values"] for r in singles)
            < sweeps["stacked"]["alloc_bytes"]["kv_keys_values"])
    for r in runs:
        assert len(r["ms"]) == 4 and all(ms > 0 for ms in r["ms"]) and not any(r["overflow"])


def test_sweep_only_refuses_a_budget_below_frame_0_before_running_anything(tmp_path):
    """--sweep-only (table 5 alone): a P whose budget is below frame 0's tokens is a clear error, not a child's
    traceback."""
    with pytest.raises(SystemExit, match="below the .* hard-protected tokens of frame 0; raise P or --frames"):
        be.main(["--preset", "tiny", "--height", str(H), "--width", str(W), "--frames", "3", "--p", "0.5,0.3",
                 "--sweep-only", "--no-pin", "--workdir", str(tmp_path)])

"""The bf16 mode (``model.cast_params`` plus a bf16 KV cache) drifts from float32 about as far as upstream's bf16
autocast drifts from upstream's float32 (within DRIFT_RATIO_BOUND).

Goldens: tests/golden/bf16/{tiny_conv,tiny_dino}.npz, upstream's streaming inference with its aggregator under CPU
bf16 autocast (tests/golden/bf16/make_bf16_goldens.py), beside the float32 goldens tests/golden/{name}.npz of the
same weights and frames. Measure: max|bf16 - f32| / max|f32| per output (``goldens.rel_err``).
"""

import functools
import os

import jax.numpy as jnp
import numpy as np
import pytest

import goldens
from evict3r_jax import model, stream
from evict3r_jax.budgets import Budget
from weights_convert import convert_state_dict

OUTPUTS = ["depth", "depth_conf", "world_points", "world_points_conf", "pose_enc"]
BF16_DIR = os.path.join(goldens.GOLDEN_DIR, "bf16")


@functools.lru_cache(maxsize=None)
def converted(name):
    cfg, sd, arrays, _ = goldens.load(name)
    params, report = convert_state_dict(sd, cfg)
    assert report.ok, report.summary()
    return cfg, params, arrays


def upstream(arrays, key):
    x = arrays[f"stream/{key}"]
    return x[..., 0] if key == "depth" else x  # upstream depth carries a trailing channel axis


@functools.lru_cache(maxsize=None)
def our_stream(name, dtype):
    """Our streamed outputs of the golden's frames, {output: [S, ...]}, in float32 or the bf16 mode."""
    cfg, params, arrays = converted(name)
    frames = goldens.images_hwc(arrays)[0]
    if dtype == "bfloat16":
        params = model.cast_params(params, jnp.bfloat16)
    outs = list(stream.run_stream(params, cfg, frames, capacity_frames=len(frames), dtype=jnp.dtype(dtype)))
    return {k: np.stack([np.asarray(o[k]) for o in outs]) for k in OUTPUTS}


# At the golden's tiny size one rounding draw decides an output's max-based error: ours over upstream's is at most
# 1.7 here (tiny_conv depth: 7.4e-3 against 4.4e-3) while over seeds the two are equal (test below, docs/parity.md).
# This bound holds each single draw; the seeds' geometric mean holds the bar of "no larger than upstream's".
DRIFT_RATIO_BOUND = 2.0
SEEDS_GEOMEAN_BOUND = 1.1


@pytest.mark.parametrize("name", ["tiny_conv", "tiny_dino"])
def test_bf16_drift_within_twice_upstream_autocast(name):
    _, _, f32 = converted(name)
    bf16 = dict(np.load(os.path.join(BF16_DIR, f"{name}.npz")))
    ours_f32, ours_bf16 = our_stream(name, "float32"), our_stream(name, "bfloat16")
    for key in OUTPUTS:
        theirs = goldens.rel_err(upstream(bf16, key), upstream(f32, key))
        ours = goldens.rel_err(ours_bf16[key], ours_f32[key])
        assert 0 < ours <= DRIFT_RATIO_BOUND * theirs, (key, ours, theirs)
        # and against upstream's float32 (ours is within 1e-4 of it, test_parity_golden)
        assert goldens.rel_err(ours_bf16[key], upstream(f32, key)) <= DRIFT_RATIO_BOUND * theirs + 1e-4, key


def test_bf16_mode_keeps_a_float32_residual_stream_and_a_bf16_cache():
    """Upstream autocast's dtypes: the blocks' outputs (the residual stream) in float32, the cache in bf16."""
    cfg, params, arrays = converted("tiny_conv")
    frame = goldens.images_hwc(arrays)[0, 0]
    state = stream.init_state(cfg, frame.shape[:2], capacity_frames=2, dtype=jnp.bfloat16)
    out, state = stream.make_step(cfg, collect=tuple(range(cfg.depth)))(
        model.cast_params(params, jnp.bfloat16), state, frame)
    assert out["layers"].dtype == jnp.float32
    assert state.kv.dtype == jnp.bfloat16


def test_bf16_keeps_the_retained_tokens_of_float32_under_a_budget():
    """Under an evict3r budget the bf16 mode keeps (nearly) the tokens float32 keeps."""
    cfg, params, arrays = converted("tiny_conv")
    frames = goldens.images_hwc(arrays)[0]
    n = cfg.tokens_per_frame(*frames.shape[1:3])
    kept = {}
    for dtype, p in (("float32", params), ("bfloat16", model.cast_params(params, jnp.bfloat16))):
        state = stream.init_state(cfg, frames.shape[1:3], policy="evict3r", budget=Budget.tokens(2.5 * n),
                                  dtype=jnp.dtype(dtype))
        step_fn = stream.make_step(cfg, policy="evict3r")
        for f in frames:
            _, state = step_fn(p, state, f)
        kept[dtype] = np.asarray(stream.cache.retained_token_mask(state.kv, len(frames), n))
    assert kept["float32"].sum() < len(frames) * n * cfg.depth  # the budget evicted something
    overlap = (kept["float32"] & kept["bfloat16"]).sum() / kept["float32"].sum()
    assert overlap >= 0.95, overlap


def test_drift_tool_tables_every_tap_in_flow_order_and_the_budget_overlap():
    from evict3r_jax import config
    from evict3r_jax.benchmarks import bf16_drift

    lines = []
    r = bf16_drift.run(config.tiny_dino(), height=42, width=56, frames=2, budget=0.5, print_fn=lines.append)
    assert list(r["jax"]) == bf16_drift.tap_names(config.tiny_dino())
    assert all(0 < r["jax"][k] < 5e-2 for k in r["jax"])                     # bf16 rounding, not a broken path
    assert all(0 < r["jax_rms"][k] <= r["jax"][k] * 2 for k in OUTPUTS)
    assert 0.9 <= r["budget"]["overlap"]["all"] <= 1.0
    assert "| cache_k/0 |" in lines[0] and "retained tokens in both runs" in lines[0]


@pytest.mark.upstream
def test_bf16_drift_over_seeds_is_no_larger_than_upstream_autocasts(upstream_src):
    """The bar with the draw averaged out: over 4 seeds (weights and frames) of the DINOv2 tiny config, ours over
    upstream's error per output, geometric mean, max-based and rms, at most SEEDS_GEOMEAN_BOUND."""
    from evict3r_jax import config
    from evict3r_jax.benchmarks import bf16_drift

    rs = [bf16_drift.run(config.tiny_dino(), height=42, width=56, frames=4, seed=seed, upstream_src=upstream_src,
                         print_fn=lambda _: None) for seed in range(4)]
    for key in OUTPUTS:
        ratios = [(r["jax"][key] / r["upstream"][key], r["jax_rms"][key] / r["upstream_rms"][key]) for r in rs]
        geomean = np.exp(np.mean(np.log(ratios), axis=0))
        assert (geomean <= SEEDS_GEOMEAN_BOUND).all(), (key, ratios)

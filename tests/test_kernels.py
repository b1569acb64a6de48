"""The Pallas flash-attention kernel (interpret mode on CPU) against ``layers.blocked_attention``, its lowering
for GPU (Triton) and TPU (Mosaic), and a CPU smoke run of the GPU long-stream benchmark."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evict3r_jax import layers
from evict3r_jax.benchmarks import gpu_stream
from evict3r_jax.kernels import flash_attention as fa_module
from evict3r_jax.kernels.flash_attention import flash_attention, plan_tiles


def _inputs(h, m, c, d, dtype=jnp.float32, seed=0):
    rng = np.random.default_rng(seed)
    q, k, v = (jnp.asarray(rng.normal(size=s) * 1.5, dtype) for s in ((h, m, d), (h, c, d), (h, c, d)))
    allowed = rng.uniform(size=c) < 0.6
    allowed[64:128] = False   # a whole invalid key block (skipped by both)
    allowed[200:] = False     # and a partly invalid one
    return q, k, v, jnp.asarray(allowed)


_blocked = jax.jit(layers.blocked_attention, static_argnums=(4, 5))   # one compile per shape, not per call


def _reference(q, k, v, allowed, block, with_totals=True):
    """The reference in float32 (bf16 inputs upcast: the exact math on the same values)."""
    f32 = lambda x: x.astype(jnp.float32)  # noqa: E731
    with jax.default_matmul_precision("highest"):
        return _blocked(f32(q), f32(k), f32(v), allowed, block, with_totals)


def _close(got, want, rtol):
    got, want = np.asarray(got, np.float64), np.asarray(want, np.float64)
    scale = np.abs(want).max()
    np.testing.assert_allclose(got, want, rtol=rtol, atol=rtol * scale)
    return float(np.abs(got - want).max() / scale)


@pytest.mark.parametrize("tiles", [(16, 64), (None, None)], ids=["tiles16x64", "default_tiles"])
def test_matches_blocked_attention_f32(tiles):
    h, m, c, d = 2, 37, 256, 32
    q, k, v, allowed = _inputs(h, m, c, d)
    out, tot = flash_attention(q, k, v, allowed, 64, True, block_q=tiles[0], block_k=tiles[1], interpret=True)
    ref_out, ref_tot = _reference(q, k, v, allowed, 64)
    assert out.shape == (h, m, d) and out.dtype == jnp.float32
    assert tot.shape == (c,) and tot.dtype == jnp.float32
    _close(out, ref_out, 1e-5)
    _close(tot, ref_tot, 1e-5)
    assert np.all(np.asarray(tot)[~np.asarray(allowed)] == 0.0)       # masked keys contribute exactly 0
    np.testing.assert_allclose(float(tot.sum()), m, rtol=1e-5)        # each real query row sums to 1 (no pad rows)


def test_no_allowed_key_gives_zero():
    h, m, c, d = 2, 37, 256, 32
    q, k, v, _ = _inputs(h, m, c, d)
    none = jnp.zeros((c,), bool)
    out, tot = flash_attention(q, k, v, none, 64, True, block_q=16, block_k=64, interpret=True)
    ref_out, ref_tot = _reference(q, k, v, none, 64)
    assert np.all(np.isfinite(out)) and np.all(np.asarray(out) == 0.0) and np.all(np.asarray(tot) == 0.0)
    np.testing.assert_array_equal(np.asarray(ref_out), 0.0)
    np.testing.assert_array_equal(np.asarray(ref_tot), 0.0)


def test_padding_of_keys_and_head_dim():
    """c and d that are not tile multiples (padded inside: keys as disallowed, head dim with zero columns)."""
    h, m, c, d = 3, 5, 50, 24
    rng = np.random.default_rng(1)
    q, k, v = (jnp.asarray(rng.normal(size=s), jnp.float32) for s in ((h, m, d), (h, c, d), (h, c, d)))
    allowed = jnp.asarray(rng.uniform(size=c) < 0.7)
    tiles = plan_tiles(m, c, d, "gpu")
    assert (tiles.block_q, tiles.block_k, tiles.m_pad, tiles.c_pad, tiles.d_pad) == (16, 64, 16, 64, 32)
    out, tot = flash_attention(q, k, v, allowed, c, True, interpret=True)
    ref_out, ref_tot = _reference(q, k, v, allowed, c)   # one reference block of all 50 keys
    assert out.shape == (h, m, d) and tot.shape == (c,)
    _close(out, ref_out, 1e-5)
    _close(tot, ref_tot, 1e-5)
    out2, none = flash_attention(q, k, v, allowed, c, False, interpret=True)
    assert none is None
    np.testing.assert_array_equal(np.asarray(out2), np.asarray(out))


def test_bf16_inputs():
    h, m, c, d = 2, 37, 256, 32
    q, k, v, allowed = _inputs(h, m, c, d, jnp.bfloat16)
    out, tot = flash_attention(q, k, v, allowed, 64, True, block_q=16, block_k=64, interpret=True)
    assert out.dtype == jnp.bfloat16 and tot.dtype == jnp.float32
    ref_out, ref_tot = _reference(q, k, v, allowed, 64)   # the exact math on the same bf16 values
    # Scores are float32 dots of the bf16 inputs, so the statistic is float32-exact; the output carries the
    # bf16 rounding of p (for the p @ v dot) and of the result, as the reference's bf16 path does.
    _close(tot, ref_tot, 1e-5)
    err = _close(out, ref_out, 2e-2)
    ref_bf16_out, _ = _blocked(q, k, v, allowed, 64, True)
    ref_bf16_err = float(np.abs(np.asarray(ref_bf16_out, np.float64) - np.asarray(ref_out, np.float64)).max()
                         / np.abs(np.asarray(ref_out)).max())
    assert err <= 1.5 * ref_bf16_err + 1e-3   # no worse than the reference's own bf16 path


def test_vmap_over_masks_equals_loop():
    """The sweep case: one kernel vmapped over budgets' masks (a grid axis, the tile skipping stays a branch)."""
    h, m, c, d = 2, 37, 256, 32
    q, k, v, allowed = _inputs(h, m, c, d)
    rng = np.random.default_rng(2)
    masks = jnp.stack([allowed, jnp.asarray(rng.uniform(size=c) < 0.2), jnp.zeros((c,), bool)])
    fn = lambda a: flash_attention(q, k, v, a, 64, True, block_q=16, block_k=64, interpret=True)  # noqa: E731
    outs, tots = jax.vmap(fn)(masks)
    for i in range(masks.shape[0]):
        ref_out, ref_tot = _reference(q, k, v, masks[i], 64)
        _close(outs[i], ref_out, 1e-5) if np.abs(ref_out).max() else np.testing.assert_array_equal(outs[i], 0)
        _close(tots[i], ref_tot, 1e-5) if np.abs(ref_tot).max() else np.testing.assert_array_equal(tots[i], 0)


@pytest.mark.parametrize("platform,target", [("cuda", "gpu"), ("tpu", "tpu")])
def test_lowers_for_accelerators(platform, target):
    """The kernel body lowers to Triton IR (GPU) and Mosaic (TPU) at streamvggt_1b's global-attention shapes
    (16 heads, 1041 queries of 518x392, 8192 cache slots, head dim 64, bf16). This checks the lowering only;
    Triton's/Mosaic's own compilation needs the device."""
    fn = lambda q, k, v, a: fa_module._flash_attention(q, k, v, a, 1024, True, None, None, False, target,  # noqa
                                                       None, None)
    q = jax.ShapeDtypeStruct((16, 1041, 64), jnp.bfloat16)
    kv = jax.ShapeDtypeStruct((16, 8192, 64), jnp.bfloat16)
    text = jax.jit(fn).trace(q, kv, kv, jax.ShapeDtypeStruct((8192,), jnp.bool_)).lower(
        lowering_platforms=(platform,)).as_text()
    assert ("triton" if platform == "cuda" else "tpu_custom_call") in text


def test_interpret_is_automatic_on_cpu():
    assert jax.default_backend() == "cpu"
    q, k, v, allowed = _inputs(2, 37, 256, 32)
    out, tot = flash_attention(q, k, v, allowed, 64, True, block_q=16, block_k=64)   # interpret=None
    ref_out, ref_tot = _reference(q, k, v, allowed, 64)
    _close(out, ref_out, 1e-5)
    _close(tot, ref_tot, 1e-5)
    with pytest.raises(ValueError, match="interpret"):
        flash_attention(q, k, v, allowed, 64, True, interpret=False)


def test_gpu_stream_benchmark_smoke(tmp_path, capsys):
    path = tmp_path / "gpu_stream.json"
    rc = gpu_stream.main(["--preset", "tiny", "--frames", "4", "--size", "56x42", "--budget", "64tok",
                          "--json", str(path)])
    printed = capsys.readouterr().out
    assert rc == 0
    for figure in ("frames/s:", "frame 2 latency:", "frame 3 latency:", "peak RSS:", "peak device memory:"):
        assert figure in printed, figure
    r = json.loads(path.read_text())
    assert r["frames"] == 4 and len(r["ms"]) == 4 and r["dtype"] == "bfloat16" and r["policy"] == "evict3r"
    assert r["frames_per_s"] > 0 and r["peak_rss_mib"] > 0 and r["early_frame"] == 2 and r["last_frame"] == 3
    assert r["tokens_per_frame"] == 17
    # Under a 64-token budget the cache holds 64 tokens per layer on average after frame 3, never more than
    # its capacity; the budget is really applied (4 frames are 68 tokens).
    assert sum(r["valid_tokens_end"]) <= 64 * 4 and max(r["valid_tokens_end"]) <= r["capacity_tokens_per_layer"]


@pytest.mark.slow
def test_gpu_stream_benchmark_kernel_mode(tmp_path, capsys):
    """--attention kernel really runs the Pallas kernel in the step (interpret mode here) and keeps the tokens
    the reference path keeps."""
    runs = {}
    for mode in ("default", "kernel"):
        path = tmp_path / f"{mode}.json"
        assert gpu_stream.main(["--preset", "tiny", "--frames", "4", "--size", "56x42", "--budget", "64tok",
                                "--dtype", "float32", "--attention", mode, "--json", str(path)]) == 0
        runs[mode] = json.loads(path.read_text())
    printed = capsys.readouterr().out
    assert "attention: kernel (Pallas kernel traced in 1 global-attention call(s)" in printed
    assert runs["default"]["kernel_calls"] is None
    assert runs["kernel"]["kernel_calls"] == [[[2, 17, 16], [2, 113, 16], "float32", True]]
    assert runs["kernel"]["valid_tokens_end"] == runs["default"]["valid_tokens_end"]
    assert layers.blocked_attention.__name__ == "blocked_attention"   # the patch is undone


def test_gpu_stream_rejects_bad_options(capsys):
    assert gpu_stream.main(["--preset", "tiny", "--frames", "2", "--size", "50x42"]) == 2   # not a multiple of 14
    assert "multiples of 14" in capsys.readouterr().err


@pytest.mark.slow
def test_drop_in_for_the_streaming_step(monkeypatch):
    """The kernel swapped in for ``layers.blocked_attention`` in the real step (tiny, evict3r under a budget):
    same outputs and the same retained tokens per layer on every frame as the reference."""
    from evict3r_jax import cache, config, model, stream
    from evict3r_jax.benchmarks.streaming import random_frames
    from evict3r_jax.budgets import Budget

    cfg = config.tiny()
    hw = (42, 56)
    params = model.init_params(cfg, seed=0)
    frames = jnp.asarray(random_frames(5, *hw, seed=3))

    def run():
        state = stream.init_state(cfg, hw, policy="evict3r", budget=Budget.tokens(40))
        step = stream.make_step(cfg, policy="evict3r")
        outs = []
        for f in frames:
            out, state = step(params, state, f)
            outs.append(jax.tree_util.tree_map(np.asarray, (out, state.kv.valid)))
        return outs

    reference = run()
    assert cache.layers is layers
    monkeypatch.setattr(layers, "blocked_attention", lambda q, k, v, a, b, w: flash_attention(
        q, k, v, a, b, w, interpret=True))
    kernel = run()
    evicted, worst = 0, {}
    for (ro, rvalid), (ko, kvalid) in zip(reference, kernel):
        np.testing.assert_array_equal(kvalid, rvalid)                    # the same tokens survive
        evicted += int(ro["stats"]["evicted"].sum())
        for name in ("depth", "world_points", "pose_enc"):
            worst[name] = max(worst.get(name, 0.0), _close(ko[name], ro[name], 1e-4))
    assert evicted > 0
    print(f"kernel vs reference over the stream, max relative error: {worst}; {evicted} evictions")

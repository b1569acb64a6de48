"""The Pallas flash-attention kernel: interpret mode on CPU (both the GPU and the TPU kernel) against
``layers.blocked_attention``; what its Triton (cuda) and Mosaic (tpu) lowerings hold, read from the lowered text
(``kernels.lowered``); its cost figures; and a CPU smoke run of the GPU long-stream benchmark."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evict3r_jax import config, layers
from evict3r_jax.benchmarks import gpu_stream
from evict3r_jax.kernels import lowered
from evict3r_jax.kernels.flash_attention import call_cost, flash_attention, num_warps_for, plan_tiles

def _inputs(h, m, c, d, dtype=jnp.float32, seed=0):
    rng = np.random.default_rng(seed)
    q, k, v = (jnp.asarray(rng.normal(size=s) * 1.5, dtype) for s in ((h, m, d), (h, c, d), (h, c, d)))
    allowed = rng.uniform(size=c) < 0.6
    allowed[128:256] = False  # a whole empty key tile (left out of the tile list) at every tile size used here
    return q, k, v, jnp.asarray(allowed)


_blocked = jax.jit(layers.blocked_attention, static_argnums=(4, 5))   # one compile per shape, not per call


def _close(got, want, rtol):
    got, want = np.asarray(got, np.float64), np.asarray(want, np.float64)
    scale = np.abs(want).max()
    np.testing.assert_allclose(got, want, rtol=rtol, atol=rtol * scale)
    return float(np.abs(got - want).max() / scale)


# float32: the same products, sums in another order. bf16: the statistic is float32 arithmetic on the same bf16
# products; the output is rounded to bf16 by both, so they may differ by one bf16 step (2^-8 relative).
TOLERANCE = {jnp.float32: (1e-5, 1e-5), jnp.bfloat16: (2.0 ** -7, 1e-5)}   # (output, statistic)

H, C, D, REF_BLOCK = 2, 333, 32, 111   # 333 keys: not a multiple of any key tile (64, 128), 3 reference blocks


@pytest.mark.parametrize("target,dtype,m,tiles", [
    ("gpu", jnp.float32, 37, (16, 64)), ("gpu", jnp.bfloat16, 17, (16, 64)),
    ("tpu", jnp.float32, 17, (8, 128)), ("tpu", jnp.bfloat16, 37, (16, 128)),
], ids=["gpu-f32", "gpu-bf16", "tpu-f32", "tpu-bf16"])
def test_equals_blocked_form_under_vmap(target, dtype, m, tiles):
    """Each kernel, vmapped over three masks (as a budget sweep runs it): a random one with an empty tile, none
    allowed (output and statistic exactly 0), and the last tile's keys only; ragged query and key counts."""
    q, k, v, allowed = _inputs(H, m, C, D, dtype)
    masks = jnp.stack([allowed, jnp.zeros((C,), bool), jnp.arange(C) >= 300])
    outs, tots = jax.vmap(lambda a: flash_attention(q, k, v, a, REF_BLOCK, True, block_q=tiles[0],
                                                    block_k=tiles[1], interpret=True, target=target))(masks)
    assert outs.shape == (3, H, m, D) and outs.dtype == dtype and tots.shape == (3, C) and tots.dtype == jnp.float32
    out_tol, tot_tol = TOLERANCE[dtype]
    errors = []
    for mask, out, tot in zip(masks, outs, tots):
        ref_out, ref_tot = _blocked(q, k, v, mask, REF_BLOCK, True)
        if not mask.any():
            np.testing.assert_array_equal(np.asarray(out, np.float32), 0.0)
            np.testing.assert_array_equal(np.asarray(tot), 0.0)
            continue
        errors.append((_close(out, ref_out, out_tol), _close(tot, ref_tot, tot_tol)))
        assert np.all(np.asarray(tot)[~np.asarray(mask)] == 0.0)           # masked keys contribute exactly 0
        np.testing.assert_allclose(float(tot.sum()), m, rtol=1e-5)        # each real query row sums to 1
    print(f"{target} {jnp.dtype(dtype).name} m={m}: max relative error (output, statistic) per mask {errors}")


def test_padding_of_keys_and_head_dim():
    """c and d that are not tile multiples (padded inside: keys as disallowed, head dim with zero columns)."""
    h, m, c, d = 3, 5, 50, 24
    rng = np.random.default_rng(1)
    q, k, v = (jnp.asarray(rng.normal(size=s), jnp.float32) for s in ((h, m, d), (h, c, d), (h, c, d)))
    allowed = jnp.asarray(rng.uniform(size=c) < 0.7)
    tiles = plan_tiles(m, c, d, "gpu")
    assert (tiles.block_q, tiles.block_k, tiles.m_pad, tiles.c_pad, tiles.d_pad) == (16, 64, 16, 64, 32)
    out, tot = flash_attention(q, k, v, allowed, c, True, interpret=True)
    ref_out, ref_tot = _blocked(q, k, v, allowed, c, True)   # one reference block of all 50 keys
    assert out.shape == (h, m, d) and tot.shape == (c,)
    _close(out, ref_out, 1e-5)
    _close(tot, ref_tot, 1e-5)
    out2, none = flash_attention(q, k, v, allowed, c, False, interpret=True)
    assert none is None
    np.testing.assert_array_equal(np.asarray(out2), np.asarray(out))


def test_tile_sizes_per_target_and_dtype():
    one_b = config.streamvggt_1b()
    m, d = one_b.tokens_per_frame(392, 518), one_b.embed_dim // one_b.num_heads      # 1041 queries, 64
    for dtype in (jnp.float32, jnp.bfloat16):
        rows = 16 if dtype == jnp.bfloat16 else 8                                     # TPU sublanes of the dtype
        big = plan_tiles(m, 14336, d, "tpu", dtype=dtype)
        assert (big.block_q, big.block_k, big.d_pad, big.c_pad) == (128, 512, 64, 14336)
        for short in (17, 37):                                                        # short frames: whole sublanes
            t = plan_tiles(short, 333, d, "tpu", dtype=dtype)
            assert t.block_q == -(-short // rows) * rows and t.m_pad == t.block_q and t.block_k == 384
        gpu = plan_tiles(m, 14336, d, "gpu", dtype=dtype)
        assert (gpu.block_q, gpu.block_k, gpu.m_pad, gpu.d_pad) == (64, 128, 1088, 64)
        assert plan_tiles(17, 333, d, "gpu", dtype=dtype).block_q == 32               # powers of two for Triton
    assert num_warps_for(plan_tiles(m, 8192, 64, "gpu")) == 4
    assert num_warps_for(plan_tiles(m, 8192, 128, "gpu")) == 8
    assert num_warps_for(plan_tiles(m, 8192, 96, "gpu")) == 8                       # 96 is padded to 128
    with pytest.raises(ValueError, match="multiple of 16"):
        plan_tiles(m, 8192, d, "tpu", block_q=24, dtype=jnp.bfloat16)
    with pytest.raises(ValueError, match="powers of two"):
        plan_tiles(m, 8192, d, "gpu", block_k=96)


ONE_B_Q = (16, 1041, 64)   # streamvggt_1b's global attention at 518x392: 16 heads, 1041 queries, head dim 64


@pytest.mark.parametrize("capacity", [8192, 14336])
def test_triton_loops_have_dots_at_top_level(capacity):
    """In the Triton IR: no tt.dot under an scf.if, both sweeps' dots at the top level of a loop whose upper
    bound is loaded (the traced tile count), so Triton's pipeliner can multi-buffer the K/V loads."""
    loops, under_if = lowered.cuda_loops(ONE_B_Q, capacity, jnp.bfloat16)
    assert under_if == 0
    assert [(lp.depth, lp.dots, lp.bound_from_load) for lp in loops] == [(1, 2, True), (1, 1, True)]
    loops, under_if = lowered.cuda_loops(ONE_B_Q, capacity, jnp.float32, with_key_totals=False)
    assert under_if == 0 and [(lp.depth, lp.dots, lp.bound_from_load) for lp in loops] == [(1, 2, True)]


def test_mosaic_vmem_is_a_few_tiles_whatever_the_capacity():
    """The VMEM the Mosaic blocks and scratch imply, within the 16 MiB default scoped VMEM of v4/v5e/v5p, and the
    same at every capacity up to the largest the planner gives at 518x392 (a whole v5p's HBM of cache)."""
    one_b = config.streamvggt_1b()
    for dtype in (jnp.bfloat16, jnp.float32):
        largest = lowered.largest_capacity(one_b, (392, 518), dtype)
        assert largest > 500_000
        figures = {c: lowered.tpu_vmem(ONE_B_Q, c, dtype) for c in (2048, 14336, 16384, largest)}
        totals = {c: v.total for c, v in figures.items()}
        assert len(set(totals.values())) == 1 and max(totals.values()) < lowered.DEFAULT_SCOPED_VMEM, totals
        windows = figures[largest].windows
        mlir_dtype = "bf16" if dtype == jnp.bfloat16 else "f32"
        assert windows.count(((1, 512, 64), mlir_dtype, 2)) == 2   # K and V come in as [512, d] key tiles
        assert all(np.prod(shape) <= 512 * 128 for shape, _, _ in windows)
        print(f"{jnp.dtype(dtype).name}: VMEM {totals[largest] / 2**20:.2f} MiB at {sorted(totals)} keys; "
              f"SMEM {figures[largest].smem} bytes at {largest}")


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.bfloat16], ids=["f32", "bf16"])
def test_one_precision_for_kernel_and_blocked_form(dtype):
    """float32: IEEE products in the Triton dots (no TF32), fp32 contraction on the MXU, HIGHEST in the blocked
    XLA form; bf16: DEFAULT in all three."""
    f32 = dtype == jnp.float32
    assert layers.matmul_precision(dtype) == (jax.lax.Precision.HIGHEST if f32 else jax.lax.Precision.DEFAULT)
    q_shape, capacity = (2, 40, 64), 1024
    (triton,) = lowered.kernel_bodies(lowered.lower_flash(q_shape, capacity, dtype, "cuda"))
    (mosaic,) = lowered.kernel_bodies(lowered.lower_flash(q_shape, capacity, dtype, "tpu"))
    triton_dots = [line for line in triton.splitlines() if "tt.dot" in line]
    mosaic_dots = [line for line in mosaic.splitlines() if "tpu.matmul" in line]
    assert len(triton_dots) == len(mosaic_dots) == 3
    # Triton prints inputPrecision only where it is not the default (ieee); for bf16 operands it is moot.
    assert all(("inputPrecision" not in line) == f32 for line in triton_dots)
    assert all(("contract_precision<fp32>" in line) == f32 for line in mosaic_dots)
    kv = jax.ShapeDtypeStruct((2, capacity, 64), dtype)
    blocked = jax.jit(layers.blocked_attention, static_argnums=(4, 5)).trace(
        jax.ShapeDtypeStruct(q_shape, dtype), kv, kv, jax.ShapeDtypeStruct((capacity,), jnp.bool_), 512, True
    ).lower(lowering_platforms=("cuda",)).as_text()
    xla_dots = [line for line in blocked.splitlines() if "stablehlo.dot_general" in line]
    want = "precision = [HIGHEST, HIGHEST]" if f32 else "precision = [DEFAULT, DEFAULT]"
    assert len(xla_dots) == 3 and all(want in line for line in xla_dots)


def test_cost_counts_the_listed_tiles():
    """The FLOPs and bytes of a call grow by the same amount per listed tile, cover at least the unpadded
    problem's dots, and the statistic adds one q k^T pass."""
    h, m, c, d = ONE_B_Q[0], ONE_B_Q[1], 8192, ONE_B_Q[2]
    tile = plan_tiles(m, c, d, "gpu").block_k
    full = call_cost(ONE_B_Q, c, jnp.bfloat16, True)
    assert call_cost(ONE_B_Q, c, jnp.bfloat16, True, allowed=np.ones(c, bool)) == full
    by_listed = [call_cost(ONE_B_Q, c, jnp.bfloat16, True, allowed=np.arange(c) < n * tile - tile // 2)
                 for n in (1, 2, 3)]
    for field in ("flops", "bytes_accessed", "transcendentals"):
        a, b, cc = (getattr(x, field) for x in by_listed)
        assert b - a == cc - b > 0
    without = call_cost(ONE_B_Q, c, jnp.bfloat16, False)
    assert without.flops >= 4 * h * m * c * d and full.flops >= 6 * h * m * c * d
    assert full.flops - without.flops >= 2 * h * m * c * d
    f32 = call_cost(ONE_B_Q, c, jnp.float32, True)
    assert f32.flops == full.flops and f32.bytes_accessed > full.bytes_accessed


def test_interpret_is_automatic_on_cpu():
    assert jax.default_backend() == "cpu"
    q, k, v, allowed = _inputs(2, 37, 256, 32)
    out, tot = flash_attention(q, k, v, allowed, 64, True, block_q=16, block_k=64)   # interpret=None
    ref_out, ref_tot = _blocked(q, k, v, allowed, 64, True)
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

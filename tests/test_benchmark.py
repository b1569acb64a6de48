"""Smoke tests of evict3r_jax.benchmarks.streaming on the tiny preset (nothing is timed against a bound)."""

import json

import pytest

from evict3r_jax import config
from evict3r_jax.benchmarks import streaming as benchmark


def test_benchmark_jax_only_runs_and_prints_a_table(capsys, tmp_path):
    out = tmp_path / "bench.json"
    assert benchmark.main(["--preset", "tiny", "--height", "28", "--width", "42", "--frames", "3",
                           "--no-upstream", "--no-pin", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "JAX compile: lower" in text and "| frame | jax ms |" in text and "peak RSS" in text
    result = json.loads(out.read_text())
    assert len(result["jax"]["ms"]) == 3 and all(ms > 0 for ms in result["jax"]["ms"])
    assert result["jax"]["compile_s"] > 0 and result["peak_rss_mb"] > 0
    assert "torch" not in result


def test_benchmark_bf16_rows_and_their_error_against_float32(capsys):
    result = benchmark.run_benchmark(config.tiny(), height=28, width=42, frames=2, bf16=True)
    text = capsys.readouterr().out
    assert "| JAX bf16 |" in text and "JAX bf16 vs JAX f32" in text
    assert len(result["jax_bf16"]["ms"]) == 2
    errors = result["jax_bf16_vs_f32"]
    assert 0 < errors["depth"] < 5e-2 and 0 < errors["pose_enc"] < 5e-2, errors  # bf16 differs, but not much


def test_upstream_kwargs_cover_the_config():
    kw = benchmark.upstream_kwargs(config.mid())
    assert kw["dino"]["embed_dim"] == kw["aggregator"]["embed_dim"] == 384
    assert (kw["dino"]["depth"], kw["dino"]["num_heads"], kw["aggregator"]["depth"]) == (4, 6, 8)
    assert kw["depth_head"]["intermediate_layer_idx"] == [1, 3, 5, 7]
    assert benchmark.upstream_kwargs(config.tiny())["dino"] is None
    with pytest.raises(ValueError):
        benchmark.upstream_kwargs(config.tiny().replace(camera_iterations=2))


@pytest.mark.upstream
def test_benchmark_with_upstream_runs_identical_weights(upstream_src, capsys):
    """Both sides run the same converted weights: their outputs agree to parity tolerance."""
    result = benchmark.run_benchmark(config.tiny_dino(), height=56, width=84, frames=3, upstream_src=upstream_src)
    text = capsys.readouterr().out
    assert "| frame | jax ms | torch ms | ratio torch/jax |" in text and "mean ratio torch/jax" in text
    assert len(result["torch"]["ms"]) == len(result["ratio"]) == 3
    assert max(result["parity"].values()) <= 1e-4, result["parity"]


@pytest.mark.upstream
def test_benchmark_bf16_runs_upstream_aggregator_under_autocast(upstream_src, capsys):
    result = benchmark.run_benchmark(config.tiny_dino(), height=56, width=84, frames=2, upstream_src=upstream_src,
                                     bf16=True)
    assert "| torch bf16 (aggregator autocast) |" in capsys.readouterr().out
    errors = result["torch_bf16_vs_f32"]
    assert 0 < max(errors.values()) < 5e-2, errors


def test_flop_count_walks_scans_conds_and_custom_vmap():
    import jax
    import jax.numpy as jnp

    from evict3r_jax import layers
    from evict3r_jax.benchmarks import breakdown

    def f(x, w):
        y, _ = jax.lax.scan(lambda c, _: (c @ w, None), x, None, length=3)       # 3 matmuls of 2*4*8*8
        return jax.lax.cond(y.sum() > 0, lambda y: y @ w @ w, lambda y: y, y)    # the costly branch: 2 more

    x, w = jnp.ones((4, 8)), jnp.ones((8, 8))
    ops = breakdown.heavy_ops(jax.make_jaxpr(f)(x, w))
    assert sum(op.flops * m for op, m in ops.items()) == 5 * 2 * 4 * 8 * 8
    img, kern = jnp.ones((1, 6, 6, 3)), jnp.ones((3, 3, 3, 5))
    conv = lambda a, b: jax.lax.conv_general_dilated(a, b, (1, 1), "SAME", dimension_numbers=("NHWC", "HWIO", "NHWC"))
    ops = breakdown.heavy_ops(jax.make_jaxpr(conv)(img, kern))
    assert sum(op.flops * m for op, m in ops.items()) == 2 * (6 * 6 * 5) * (3 * 3 * 3)
    # The cache attention (a custom_vmap around scans of conds): q k^T and p v over 2 valid blocks of 16 keys,
    # plus q k^T again for the statistic.
    h, m, d, c = 2, 8, 16, 32
    att = lambda q, k: layers.blocked_attention(q, k, k, jnp.ones(c, bool), 16, True)
    ops = breakdown.heavy_ops(jax.make_jaxpr(att)(jnp.ones((h, m, d)), jnp.ones((h, c, d))))
    assert sum(op.flops * m_ for op, m_ in ops.items()) == 3 * 2 * h * m * c * d
    # The C++ CPU kernel (an FFI call) counts as the blocked attention it replaces.
    from evict3r_jax.kernels import cpu_attention

    if cpu_attention.available(d, jnp.float32):
        kernel = lambda q, k: cpu_attention.cache_attention(q, k, k, jnp.ones(c, bool), 16, True)
        ops = breakdown.heavy_ops(jax.make_jaxpr(kernel)(jnp.ones((h, m, d)), jnp.ones((h, c, d))))
        assert sum(op.flops * m_ for op, m_ in ops.items()) == 3 * 2 * h * m * c * d


@pytest.mark.slow  # heavy; run with -m slow
def test_breakdown_jax_only_prints_every_component(capsys, tmp_path):
    out = tmp_path / "breakdown.json"
    assert benchmark.main(["--preset", "tiny", "--height", "28", "--width", "42", "--frames", "3", "--breakdown",
                           "--no-upstream", "--no-pin", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    for name in ("patch embed", "frame blocks", "global attention core", "key statistic", "eviction", "camera head",
                 "depth head", "point head", "host transfer", "whole step"):
        assert name in text, name
    rows = {r["name"].strip(): r for r in json.loads(out.read_text())["rows"]}
    assert rows["frame blocks"]["gflop"] > 0 and rows["frame blocks"]["own_shapes_ms"] > 0
    assert rows["attention core + key statistic"]["gflop"] > rows["global attention core"]["gflop"] > 0


@pytest.mark.upstream
def test_breakdown_with_upstream_fills_the_torch_columns(upstream_src, capsys):
    from evict3r_jax import model
    from evict3r_jax.benchmarks import breakdown

    cfg = config.tiny_dino()
    torch_model = benchmark.build_upstream_model(upstream_src, cfg)
    result = breakdown.run_breakdown(cfg, benchmark.upstream_params(torch_model, cfg), (56, 84), 3, torch_model,
                                     repeats=1)
    for key in ("patch embed", "frame blocks", "global blocks", "global attention core", "camera head",
                "depth head", "point head"):
        assert result["torch_ms"][key][1] > 0, key
    assert "| frame blocks |" in capsys.readouterr().out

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

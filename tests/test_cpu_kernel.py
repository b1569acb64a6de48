"""The C++ CPU cache attention (kernels/cpu_attention.cc via the XLA FFI) against ``layers.blocked_attention``."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evict3r_jax import cache, layers
from evict3r_jax.kernels import cpu_attention

pytestmark = pytest.mark.skipif(cpu_attention.unavailable_reason() is not None,
                                reason=f"CPU kernel not built: {cpu_attention.unavailable_reason()}")

_blocked = jax.jit(layers.blocked_attention, static_argnums=(4, 5))
_kernel = jax.jit(cpu_attention.cache_attention, static_argnums=(4, 5))


def _inputs(h, m, c, d, frac, seed=0):
    rng = np.random.default_rng(seed)
    q, k, v = (jnp.asarray(rng.normal(size=s) * 1.5, jnp.float32) for s in ((h, m, d), (h, c, d), (h, c, d)))
    allowed = rng.uniform(size=c) < frac
    return q, k, v, jnp.asarray(allowed)


def _rel(got, want):
    got, want = np.asarray(got, np.float64), np.asarray(want, np.float64)
    return float(np.abs(got - want).max() / max(np.abs(want).max(), 1e-30))


# Head sizes of every kernel instance; query counts off the 8-row strips and 64-row tiles; valid key counts off
# the 32-column groups and 256-key chunks (1024 keys at 0.45 leave ~460, a partial chunk and group).
@pytest.mark.parametrize("h,m,c,d,frac", [(2, 37, 256, 16, 0.6), (3, 70, 1024, 32, 0.45), (2, 129, 512, 64, 1.0),
                                          (1, 9, 256, 128, 0.3)])
def test_matches_blocked_attention(h, m, c, d, frac):
    q, k, v, allowed = _inputs(h, m, c, d, frac)
    for with_totals in (True, False):
        out, tot = _kernel(q, k, v, allowed, 256, with_totals)
        ref_out, ref_tot = _blocked(q, k, v, allowed, 256, with_totals)
        assert out.shape == (h, m, d) and out.dtype == jnp.float32
        assert _rel(out, ref_out) < 1e-5
        if with_totals:
            assert tot.shape == (c,) and _rel(tot, ref_tot) < 1e-5
            assert np.all(np.asarray(tot)[~np.asarray(allowed)] == 0.0)   # not-allowed keys: exactly 0
            np.testing.assert_allclose(float(tot.sum()), m, rtol=1e-5)     # every query row sums to 1
        else:
            assert tot is None


def test_no_allowed_key_gives_zero():
    q, k, v, _ = _inputs(2, 20, 256, 32, 0.0)
    out, tot = _kernel(q, k, v, jnp.zeros((256,), bool), 256, True)
    assert np.all(np.asarray(out) == 0.0) and np.all(np.asarray(tot) == 0.0)


def test_one_allowed_key_copies_its_value():
    q, k, v, _ = _inputs(2, 11, 256, 16, 0.0)
    allowed = jnp.zeros((256,), bool).at[77].set(True)
    out, tot = _kernel(q, k, v, allowed, 256, True)
    np.testing.assert_allclose(np.asarray(out), np.broadcast_to(np.asarray(v)[:, 77:78], out.shape), rtol=1e-6)
    assert float(tot[77]) == pytest.approx(11.0) and float(jnp.abs(tot).sum()) == pytest.approx(11.0)



def _stacked_cache(layers_, h, c, d, seed, dtype=jnp.float32):
    rng = np.random.default_rng(seed)
    k, v = (jnp.asarray(rng.normal(size=(layers_, h, c, d)) * 1.5, dtype) for _ in range(2))
    valid = jnp.asarray(rng.uniform(size=(layers_, c)) < rng.uniform(0.05, 1.0, size=(layers_, 1)))
    return k, v, valid


def test_layer_in_place_equals_its_slice_and_vmaps_over_stacked_caches():
    """cache_attention_at reads layer ``layer`` of the whole cache; under vmap (a sweep of stacked caches, one
    traced layer index) every member reads its own layer of its own cache."""
    h, m, c, d, L, B = 2, 21, 512, 32, 3, 3
    q = jnp.asarray(np.random.default_rng(0).normal(size=(B, h, m, d)), jnp.float32)
    caches = [_stacked_cache(L, h, c, d, seed) for seed in range(B)]
    at = jax.jit(cpu_attention.cache_attention_at, static_argnums=(5, 6))
    for layer in range(L):
        k, v, valid = caches[0]
        out, tot = at(q[0], k, v, valid, jnp.int32(layer), 256, True)
        ref_out, ref_tot = _blocked(q[0], k[layer], v[layer], valid[layer], 256, True)
        assert _rel(out, ref_out) < 1e-5 and _rel(tot, ref_tot) < 1e-5
    k, v, valid = (jnp.stack(x) for x in zip(*caches))
    swept = jax.jit(jax.vmap(lambda q_, k_, v_, a_, layer: cpu_attention.cache_attention_at(q_, k_, v_, a_, layer,
                                                                                             256, True),
                             in_axes=(0, 0, 0, 0, None)))
    for layer in (0, 2):
        out, tot = swept(q, k, v, valid, jnp.int32(layer))
        for b in range(B):
            ref_out, ref_tot = _blocked(q[b], k[b, layer], v[b, layer], valid[b, layer], 256, True)
            assert _rel(out[b], ref_out) < 1e-5 and _rel(tot[b], ref_tot) < 1e-5
    # A bf16 cache as its uint16 storage reads the same values as the bf16 cache.
    kb, vb = (cache.to_storage(x.astype(jnp.bfloat16), jnp.uint16) for x in caches[0][:2])
    bits_out, _ = at(q[0], kb, vb, caches[0][2], jnp.int32(1), 256, False)
    ref_out, _ = _kernel(q[0], caches[0][0][1].astype(jnp.bfloat16), caches[0][1][1].astype(jnp.bfloat16),
                         caches[0][2][1], 256, False)
    np.testing.assert_array_equal(np.asarray(bits_out), np.asarray(ref_out))

def test_vmap_over_budgets_equals_loop():
    """A sweep: each member's mask, shared q/k/v; the batching rule calls the kernel once per member."""
    q, k, v, _ = _inputs(2, 30, 512, 32, 1.0)
    rng = np.random.default_rng(3)
    masks = jnp.asarray(rng.uniform(size=(3, 512)) < np.array([[0.9], [0.4], [0.05]]))
    out, tot = jax.jit(jax.vmap(lambda a: cpu_attention.cache_attention(q, k, v, a, 256, True)))(masks)
    for i in range(3):
        ref_out, ref_tot = _blocked(q, k, v, masks[i], 256, True)
        assert _rel(out[i], ref_out) < 1e-5 and _rel(tot[i], ref_tot) < 1e-5


def test_auto_falls_back_where_the_kernel_cannot_run():
    """Head size 24 is not a kernel instance (float16 is not a kernel dtype): "auto" takes the blocked attention,
    "cpu" says why."""
    q, k, v, allowed = _inputs(2, 5, 256, 24, 0.7)
    auto = cache.cache_attention_fn("auto")
    out, _ = jax.jit(auto, static_argnums=(4, 5))(q, k, v, allowed, 256, True)
    ref, _ = _blocked(q, k, v, allowed, 256, True)
    np.testing.assert_array_equal(np.asarray(out), np.asarray(ref))
    assert not cpu_attention.available(64, jnp.float16)
    with pytest.raises(ValueError, match="head dimension 24"):
        cpu_attention.cache_attention(q, k, v, allowed, 256, True)


def _reference64(q, k, v, allowed):
    q, k, v = (np.asarray(x, np.float64) for x in (q, k, v))
    s = np.einsum("hmd,hcd->hmc", q, k) / np.sqrt(q.shape[-1])
    s = np.where(np.asarray(allowed)[None, None], s, -np.inf)
    p = np.exp(s - s.max(-1, keepdims=True))
    p /= p.sum(-1, keepdims=True)
    return np.einsum("hmc,hcd->hmd", p, v), p.mean(0).sum(0)


@pytest.mark.parametrize("d", [16, 32, 64, 128])
def test_bf16_cache_against_float64(d):
    """A bf16 cache (the bf16 mode): with AMX (head sizes that are multiples of 32) both matmuls run in bf16 with
    f32 accumulation, elsewhere keys and values are widened to f32; either way within bf16 accuracy of the
    float64 attention of the bf16-rounded operands, and bf16 queries come back in bf16."""
    q, k, v, allowed = _inputs(3, 70, 300, d, 0.7)
    kb, vb = k.astype(jnp.bfloat16), v.astype(jnp.bfloat16)
    out, tot = _kernel(q, kb, vb, allowed, 256, True)
    ref_out, ref_tot = _reference64(q.astype(jnp.bfloat16), kb, vb, allowed)
    assert _rel(out, ref_out) < 1e-2 and _rel(tot, ref_tot) < 1e-2
    out16, _ = _kernel(q.astype(jnp.bfloat16), kb, vb, allowed, 256, False)
    assert out16.dtype == jnp.bfloat16 and _rel(out16.astype(jnp.float32), ref_out) < 2e-2
    # "auto" takes the kernel for bf16 operands too (the XLA forms' bf16 batched dots are slow on CPU).
    auto_out, _ = jax.jit(cache.cache_attention_fn("auto"), static_argnums=(4, 5))(q, kb, vb, allowed, 256, True)
    np.testing.assert_array_equal(np.asarray(auto_out), np.asarray(out))


def test_bf16_cache_with_no_or_one_allowed_key():
    q, k, v, _ = _inputs(2, 20, 64, 64, 1.0)
    kb, vb = k.astype(jnp.bfloat16), v.astype(jnp.bfloat16)
    none = jnp.zeros((64,), bool)
    out, tot = _kernel(q, kb, vb, none, 256, True)
    assert not np.asarray(out).any() and not np.asarray(tot).any()
    one = none.at[37].set(True)
    out, tot = _kernel(q, kb, vb, one, 256, True)
    np.testing.assert_allclose(np.asarray(out), np.broadcast_to(np.asarray(vb[:, 37:38], np.float32), out.shape),
                               rtol=0, atol=0)
    assert abs(float(tot[37]) - 20.0) < 1e-3 and float(np.abs(np.delete(np.asarray(tot), 37)).max()) == 0.0


def test_threads_setting(monkeypatch):
    q, k, v, allowed = _inputs(2, 40, 512, 32, 0.5)
    want = _kernel(q, k, v, allowed, 256, True)
    monkeypatch.setenv("EVICT3R_CPU_THREADS", "1")   # read at trace time: a fresh trace
    got = jax.jit(cpu_attention.cache_attention, static_argnums=(4, 5))(q, k, v, allowed, 256, True)
    assert _rel(got[0], want[0]) < 1e-6 and _rel(got[1], want[1]) < 1e-6
    monkeypatch.setenv("EVICT3R_CPU_THREADS", "two")
    with pytest.raises(ValueError, match="EVICT3R_CPU_THREADS"):
        jax.jit(cpu_attention.cache_attention, static_argnums=(4, 5))(q, k, v, allowed, 256, False)


def test_key_totals_are_the_same_on_every_run(monkeypatch):
    """The statistic is summed per worker over a fixed set of (head, query tile) tasks, then over the workers in
    order: repeated calls give the same bits (a ranking must not flip between two runs of one stream)."""
    monkeypatch.setenv("EVICT3R_CPU_THREADS", "3")   # more workers than cores: the tasks' timing varies
    fn = jax.jit(cpu_attention.cache_attention, static_argnums=(4, 5))
    q, k, v, allowed = _inputs(3, 200, 1024, 32, 0.7, seed=4)
    first = np.asarray(fn(q, k, v, allowed, 256, True)[1])
    ref = np.asarray(_blocked(q, k, v, allowed, 256, True)[1])
    assert _rel(first, ref) < 1e-5
    for _ in range(5):
        np.testing.assert_array_equal(np.asarray(fn(q + 0.0, k, v, allowed, 256, True)[1]), first)


def test_unavailable_reasons(monkeypatch, tmp_path):
    """No compiler, a compiler that fails, or the kernel turned off: a reason, and "auto" uses XLA's attention."""
    cpu_attention._load.cache_clear()
    try:
        monkeypatch.setenv("EVICT3R_CPU_KERNEL", "0")
        assert "EVICT3R_CPU_KERNEL" in cpu_attention._load()
        cpu_attention._load.cache_clear()
        monkeypatch.delenv("EVICT3R_CPU_KERNEL")
        monkeypatch.setenv("CXX", str(tmp_path / "no-such-compiler"))
        assert "no C++ compiler" in cpu_attention._load()
        cpu_attention._load.cache_clear()
        failing = tmp_path / "cxx"
        failing.write_text("#!/bin/sh\n[ \"$1\" = --version ] && echo fake 1.0 && exit 0\necho broken >&2; exit 1\n")
        failing.chmod(0o755)
        monkeypatch.setenv("CXX", str(failing))
        monkeypatch.setenv("EVICT3R_KERNEL_CACHE", str(tmp_path / "cache"))
        assert "broken" in cpu_attention._load()
        assert not cpu_attention.available(32, jnp.float32)
        assert not list((tmp_path / "cache").glob("*.so*"))   # no half-built library left behind
    finally:
        monkeypatch.undo()
        cpu_attention._load.cache_clear()
    assert cpu_attention.unavailable_reason() is None   # registered again (same target, same library)


def test_unmasked_attend_uses_the_kernel_and_keeps_the_xla_derivative():
    """layers.attend without a mask (frame, DINOv2 blocks) on CPU: the kernel's output, XLA's gradient."""
    rng = np.random.default_rng(4)
    q, k, v = (jnp.asarray(rng.normal(size=(2, 3, 45, 32)), jnp.float32) for _ in range(3))  # [batch, h, n, d]
    jaxpr = str(jax.make_jaxpr(layers.attend)(q, k, v))
    assert cpu_attention.TARGET in jaxpr
    want = layers._materialised_attention(q, k, v)
    assert _rel(jax.jit(layers.attend)(q, k, v), want) < 1e-5
    loss = lambda f: lambda *a: jnp.sum(jnp.sin(f(*a)))  # noqa: E731
    got = jax.grad(loss(layers.attend), argnums=(0, 1, 2))(q, k, v)
    ref = jax.grad(loss(layers._materialised_attention), argnums=(0, 1, 2))(q, k, v)
    for g, r in zip(got, ref):
        assert _rel(g, r) < 1e-4
    # Masked calls, other head sizes and bf16 keep the materialised form.
    assert cpu_attention.TARGET not in str(jax.make_jaxpr(layers.attend)(q, k, v, jnp.ones((45, 45), bool)))
    q24 = jnp.ones((1, 2, 5, 24))
    assert cpu_attention.TARGET not in str(jax.make_jaxpr(layers.attend)(q24, q24, q24))


_OTHER_WIDTH = """
import jax, jax.numpy as jnp, numpy as np
from evict3r_jax import layers
from evict3r_jax.kernels import cpu_attention
assert cpu_attention.unavailable_reason() is None, cpu_attention.unavailable_reason()
rng = np.random.default_rng(1)
for h, m, c, d, frac in [(2, 37, 256, 16, 0.6), (2, 70, 512, 64, 0.45)]:
    q, k, v = (jnp.asarray(rng.normal(size=s), jnp.float32) for s in ((h, m, d), (h, c, d), (h, c, d)))
    allowed = jnp.asarray(rng.uniform(size=c) < frac)
    out, tot = cpu_attention.cache_attention(q, k, v, allowed, 256, True)
    ref_out, ref_tot = layers.blocked_attention(q, k, v, allowed, 256, True)
    for got, want in ((out, ref_out), (tot, ref_tot)):
        err = float(np.abs(np.asarray(got) - np.asarray(want)).max() / np.abs(np.asarray(want)).max())
        assert err < 1e-5, (h, m, c, d, err)
print("ok")
"""


@pytest.mark.skipif(__import__("platform").machine() != "x86_64", reason="builds for -march=x86-64")
def test_other_vector_width_matches_blocked_attention(tmp_path):
    """The kernel built for plain x86-64 (SSE2: 4-float vectors and 16 registers, the shapes NEON builds also use;
    this machine's build covers its own width): same outputs as the XLA form. In a subprocess, since a process
    registers one kernel library."""
    import os
    import subprocess
    import sys

    env = dict(os.environ, EVICT3R_KERNEL_MARCH="x86-64", EVICT3R_KERNEL_CACHE=str(tmp_path))
    result = subprocess.run([sys.executable, "-c", _OTHER_WIDTH], env=env, capture_output=True, text=True,
                            timeout=300)
    assert result.returncode == 0 and result.stdout.strip().endswith("ok"), result.stderr[-2000:]

"""Flash attention over the streaming KV cache, with Evict3R's per-key statistic from the same kernel.

Contract of ``layers.blocked_attention`` (the reference this must equal):

    flash_attention(q [h, m, d], k [h, c, d], v [h, c, d], allowed [c] bool, block, with_key_totals)
        -> (out [h, m, d] in q's dtype, key_totals [c] float32 or None)

where key_totals[j] = sum_q mean_h softmax(q k^T / sqrt(d))[h, q, j] over the allowed keys, masked keys give 0,
and with no allowed key at all the output is 0 (not NaN).

One Pallas program per (head, query tile) of ``block_q`` rows:
  1. sweep the key tiles of ``block_k`` keys with an online softmax (running max, denominator and float32
     accumulator); a key tile without an allowed key is skipped by a real branch (``lax.cond`` on a scalar, which
     stays a branch under ``jax.vmap`` too: the batching rule adds a grid axis, it does not vectorise the body);
  2. with the rows' final log-sum-exp, sweep the key tiles again and write, per key, the sum over the tile's
     queries of exp(s - lse) (exactly the softmax probability) into a per-(head, query tile) row of partial
     totals [h, q_tiles, 1, c]. Skipped tiles write zeros. The partials are summed (and divided by h) outside,
     so the statistic is deterministic (no atomics) and the same code lowers for Triton and Mosaic.

Scores, softmax and both accumulations are float32; inputs float32 (dots at HIGHEST precision: IEEE on GPU, not
TF32) or bfloat16 (p is cast to bf16 for the p @ v dot, as the reference does).

Padding, done here, never by the caller: the query rows up to a multiple of ``block_q`` (padded rows are dropped
from the output and masked out of the totals), the keys up to a multiple of ``block_k`` (as disallowed keys; a
cache whose capacity is a multiple of ``block_k``, e.g. of the 1024-key blocks ``stream`` uses, is not copied), and
on GPU the head dim up to a power of two >= 16 (zero columns change no score).

``interpret=None`` picks Pallas interpret mode on CPU, the compiled kernel elsewhere (Triton on GPU, Mosaic on
TPU). Interpret mode uses the GPU tiling by default, so CPU tests run the padding a GPU run does.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
from jax import lax
from jax.experimental import pallas as pl

from evict3r_jax.layers import MASK_VALUE

DEFAULT_BLOCK_Q = 64
DEFAULT_BLOCK_K = 128


@dataclasses.dataclass(frozen=True)
class Tiles:
    """How an [h, m, d] x [h, c, d] problem is tiled and padded for one target."""
    block_q: int
    block_k: int
    m_pad: int       # query rows after padding (a multiple of block_q)
    c_pad: int       # keys after padding (a multiple of block_k)
    d_pad: int       # head dim after padding

    @property
    def q_tiles(self) -> int:
        return self.m_pad // self.block_q

    @property
    def k_tiles(self) -> int:
        return self.c_pad // self.block_k


def _round_up(x: int, to: int) -> int:
    return -(-x // to) * to


def plan_tiles(m: int, c: int, d: int, target: str = "gpu", block_q: int | None = None,
               block_k: int | None = None) -> Tiles:
    """Tile sizes and padding for ``target`` ("gpu": Triton wants power-of-two tiles >= 16; "tpu": query tiles
    a multiple of 8 sublanes, key tiles a multiple of 128 lanes)."""
    bq = DEFAULT_BLOCK_Q if block_q is None else block_q
    bk = DEFAULT_BLOCK_K if block_k is None else block_k
    if target == "gpu":
        for name, b in (("block_q", bq), ("block_k", bk)):
            if b < 16 or b & (b - 1):
                raise ValueError(f"{name}={b}: Triton tiles are powers of two >= 16")
        bq = min(bq, max(16, pl.next_power_of_2(m)))
        bk = min(bk, max(16, pl.next_power_of_2(c)))
        d_pad = max(16, pl.next_power_of_2(d))
    elif target == "tpu":
        if bq % 8 or bk % 128:
            raise ValueError(f"block_q={bq} must be a multiple of 8 and block_k={bk} of 128 on TPU")
        bq = min(bq, _round_up(m, 8))
        bk = min(bk, _round_up(c, 128))
        d_pad = d  # a block dim equal to the full array dim is always legal in Mosaic
    else:
        raise ValueError(f"unknown target {target!r} (gpu or tpu)")
    return Tiles(block_q=bq, block_k=bk, m_pad=_round_up(m, bq), c_pad=_round_up(c, bk), d_pad=d_pad)


def _kernel(q_ref, k_ref, v_ref, allowed_ref, o_ref, *tot_refs, scale: float, tiles: Tiles, m: int,
            precision):
    bq, bk = tiles.block_q, tiles.block_k
    q = q_ref[...]                                                   # [bq, dp]
    dims_qk = (((1,), (1,)), ((), ()))                               # q @ k^T without a transpose
    dims_pv = (((1,), (0,)), ((), ()))

    def tile_start(j):
        return pl.multiple_of(j * bk, bk)

    def tile_allowed(start):
        """The tile's mask [1, bk] and whether any key of it is allowed (one load of the mask)."""
        a = allowed_ref[:, pl.ds(start, bk)]
        return a > 0, jnp.max(a) > 0

    def logits(start, ab):
        kb = k_ref[pl.ds(start, bk), :]                              # [bk, dp]
        s = lax.dot_general(q, kb, dims_qk, precision=precision, preferred_element_type=jnp.float32) * scale
        return jnp.where(ab, s, MASK_VALUE)                          # [bq, bk] float32

    # Sweep 1: online softmax over the key tiles.
    def online(j, carry):
        start = tile_start(j)
        ab, any_allowed = tile_allowed(start)

        def update(carry):
            mx, den, acc = carry
            s = logits(start, ab)
            mx_new = jnp.maximum(mx, jnp.max(s, axis=1, keepdims=True))
            p = jnp.where(ab, jnp.exp(s - mx_new), 0.0)
            corr = jnp.exp(mx - mx_new)
            den = den * corr + jnp.sum(p, axis=1, keepdims=True)
            vb = v_ref[pl.ds(start, bk), :]
            pv = lax.dot_general(p.astype(vb.dtype), vb, dims_pv, precision=precision,
                                 preferred_element_type=jnp.float32)
            return mx_new, den, acc * corr + pv

        return lax.cond(any_allowed, update, lambda c: c, carry)

    init = (jnp.full((bq, 1), MASK_VALUE, jnp.float32), jnp.zeros((bq, 1), jnp.float32),
            jnp.zeros((bq, tiles.d_pad), jnp.float32))
    mx, den, acc = lax.fori_loop(0, tiles.k_tiles, online, init)
    den = jnp.maximum(den, jnp.finfo(jnp.float32).tiny)              # no allowed key: output 0, not NaN
    o_ref[...] = (acc / den).astype(o_ref.dtype)
    if not tot_refs:
        return
    (tot_ref,) = tot_refs
    lse = mx + jnp.log(den)                                          # [bq, 1]
    padded_rows = tiles.m_pad != m
    if padded_rows:
        row = pl.program_id(1) * bq + lax.broadcasted_iota(jnp.int32, (bq, bk), 0)
        real_row = row < m

    # Sweep 2: per key, the sum over this tile's queries of the softmax probability exp(s - lse).
    def totals(j, carry):
        start = tile_start(j)
        ab, any_allowed = tile_allowed(start)

        def column_sums():
            p = jnp.where(ab, jnp.exp(logits(start, ab) - lse), 0.0)
            if padded_rows:
                p = jnp.where(real_row, p, 0.0)
            return jnp.sum(p, axis=0, keepdims=True)                 # [1, bk]

        tot_ref[:, pl.ds(start, bk)] = lax.cond(any_allowed, column_sums,
                                                lambda: jnp.zeros((1, bk), jnp.float32))
        return carry

    lax.fori_loop(0, tiles.k_tiles, totals, 0)


def _target_of(backend: str) -> str:
    return "tpu" if backend == "tpu" else "gpu"


def _compiler_params(backend: str, num_warps: int | None, num_stages: int | None):
    if backend == "tpu":
        from jax.experimental.pallas import tpu as pltpu
        return pltpu.CompilerParams(dimension_semantics=("parallel", "parallel"))
    from jax.experimental.pallas import triton as pltriton
    return pltriton.CompilerParams(num_warps=4 if num_warps is None else num_warps,
                                   num_stages=2 if num_stages is None else num_stages)


@functools.partial(jax.jit, static_argnames=("block", "with_key_totals", "block_q", "block_k", "interpret",
                                             "target", "num_warps", "num_stages", "precision"))
def _flash_attention(q, k, v, allowed, block, with_key_totals, block_q, block_k, interpret, target,
                     num_warps, num_stages, precision=None):
    del block  # the caller's reference key block; the kernel has its own tiles
    h, m, d = q.shape
    c = k.shape[1]
    if k.shape != (h, c, d) or v.shape != (h, c, d) or allowed.shape != (c,):
        raise ValueError(f"shapes q {q.shape}, k {k.shape}, v {v.shape}, allowed {allowed.shape} do not match "
                         f"q [h, m, d], k/v [h, c, d], allowed [c]")
    k = k.astype(q.dtype)
    v = v.astype(q.dtype)
    tiles = plan_tiles(m, c, d, target, block_q, block_k)
    if (tiles.m_pad, tiles.d_pad) != (m, d):
        q = jnp.pad(q, ((0, 0), (0, tiles.m_pad - m), (0, tiles.d_pad - d)))
    if (tiles.c_pad, tiles.d_pad) != (c, d):
        pad = ((0, 0), (0, tiles.c_pad - c), (0, tiles.d_pad - d))
        k, v = jnp.pad(k, pad), jnp.pad(v, pad)
    allowed_row = jnp.pad(allowed.astype(jnp.int32), (0, tiles.c_pad - c))[None, :]   # [1, c_pad]
    if precision is None:
        precision = lax.Precision.HIGHEST if q.dtype == jnp.float32 else lax.Precision.DEFAULT
    kernel = functools.partial(_kernel, scale=d ** -0.5, tiles=tiles, m=m, precision=precision)

    in_specs = [
        pl.BlockSpec((None, tiles.block_q, tiles.d_pad), lambda hh, i: (hh, i, 0)),
        pl.BlockSpec((None, tiles.c_pad, tiles.d_pad), lambda hh, i: (hh, 0, 0)),
        pl.BlockSpec((None, tiles.c_pad, tiles.d_pad), lambda hh, i: (hh, 0, 0)),
        pl.BlockSpec((1, tiles.c_pad), lambda hh, i: (0, 0)),
    ]
    out_shape = [jax.ShapeDtypeStruct((h, tiles.m_pad, tiles.d_pad), q.dtype)]
    out_specs = [pl.BlockSpec((None, tiles.block_q, tiles.d_pad), lambda hh, i: (hh, i, 0))]
    if with_key_totals:
        out_shape.append(jax.ShapeDtypeStruct((h, tiles.q_tiles, 1, tiles.c_pad), jnp.float32))
        out_specs.append(pl.BlockSpec((None, None, 1, tiles.c_pad), lambda hh, i: (hh, i, 0, 0)))
    backend = "tpu" if target == "tpu" else "gpu"
    results = pl.pallas_call(
        kernel,
        grid=(h, tiles.q_tiles),
        in_specs=in_specs,
        out_specs=out_specs,
        out_shape=out_shape,
        compiler_params=None if interpret else _compiler_params(backend, num_warps, num_stages),
        interpret=interpret,
        name="evict3r_flash_attention",
    )(q, k, v, allowed_row)
    out = results[0][:, :m, :d]
    if not with_key_totals:
        return out, None
    return out, results[1].sum((0, 1, 2))[:c] / h


def flash_attention(q, k, v, allowed, block: int | None = None, with_key_totals: bool = False, *,
                    block_q: int | None = None, block_k: int | None = None, interpret: bool | None = None,
                    target: str | None = None, num_warps: int | None = None, num_stages: int | None = None,
                    precision: lax.Precision | None = None):
    """Drop-in for ``layers.blocked_attention(q, k, v, allowed, block, with_key_totals)`` as a Pallas kernel.

    q [h, m, d], k and v [h, c, d] (cast to q's dtype; float32 or bfloat16), allowed [c] bool. Returns
    (out [h, m, d] in q's dtype, key totals [c] float32 or None). ``block`` (the reference's key block) is
    accepted for the drop-in and ignored: the kernel tiles by ``block_q`` query rows and ``block_k`` keys
    (defaults 64 and 128, clipped to the problem; see ``plan_tiles``) and pads m, c and d itself, so any m, c, d
    work. ``interpret=None``: interpret mode exactly when the default backend is the CPU. ``target`` ("gpu" or
    "tpu") picks the tiling rules, by default from the backend (GPU rules on CPU). ``num_warps``/``num_stages``
    are Triton's (defaults 4 and 2). ``precision`` of both dots: by default HIGHEST for float32 inputs (IEEE
    float32 on GPU, the reference's parity precision; ``lax.Precision.DEFAULT`` gives TF32) and DEFAULT for
    bf16. Differentiation is not supported (inference only).
    """
    backend = jax.default_backend()
    if interpret is None:
        interpret = backend == "cpu"
    if target is None:
        target = _target_of(backend)
    if not interpret and backend == "cpu":
        raise ValueError("the compiled kernel needs a GPU or TPU backend; use interpret=True on CPU")
    return _flash_attention(q, k, v, allowed, block, bool(with_key_totals), block_q, block_k, bool(interpret),
                            target, num_warps, num_stages, precision)

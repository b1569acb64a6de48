"""Flash attention over the streaming KV cache, with Evict3R's per-key statistic from the same kernel.

Contract of ``layers.blocked_attention`` (the reference this must equal):

    flash_attention(q [h, m, d], k [h, c, d], v [h, c, d], allowed [c] bool, block, with_key_totals)
        -> (out [h, m, d] in q's dtype, key_totals [c] float32 or None)

where key_totals[j] = sum_q mean_h softmax(q k^T / sqrt(d))[h, q, j] over the allowed keys, masked keys give 0,
and with no allowed key at all the output is 0 (not NaN).

Outside the kernel (XLA, a few [c]-sized ops): the key tiles of ``block_k`` keys that hold an allowed key, as a
compact list of tile indices and its count (``jnp.nonzero(..., size=k_tiles)``; the unused tail repeats the last
listed tile), and the mask as an additive float32 bias row (0 or ``MASK_VALUE``). The kernel never branches on
the mask: it runs over the listed tiles only, so a step costs the tiles the cache holds, not its capacity.

GPU (Triton): one program per (head, query tile of ``block_q`` rows); two loops to the traced tile count, with
the K/V loads and the dots at the loops' top level (no branch around them), which is what Triton's software
pipeliner multi-buffers (``num_stages``):
  1. online softmax over the listed tiles (running max, denominator, float32 accumulator);
  2. with the rows' final log-sum-exp, the per-key sums over the tile's queries of exp(s - lse) (exactly the
     softmax probability), one [1, block_k] row per listed tile.

TPU (Mosaic): the same two sweeps as a sequential ("arbitrary") grid axis of 2 x k_tiles steps over the listed
tiles, whose indices are scalar-prefetched (``PrefetchScalarGridSpec``) into the K/V/bias index maps, so Pallas
DMAs only the listed tiles (steps past the count repeat the last tile's block index: no copy, the body is
skipped by ``pl.when``). VMEM holds a few tiles (``kernels.lowered.tpu_vmem``) whatever the capacity; the running max,
denominator and accumulator live in VMEM scratch, the max and denominator lane-replicated [block_q, 128].

Both write the statistic as per-(head, query tile, listed tile) rows, summed over heads and query tiles and put
back in key order in XLA, so it is deterministic (no atomics).

Precision: one rule for the kernel and ``layers.blocked_attention`` on every backend (``matmul_precision``):
float32 inputs run both dots at HIGHEST (IEEE float32 products: no TF32 on GPU, the 6-pass MXU form on TPU),
bfloat16 inputs at DEFAULT (bf16 products are exact in float32; p is cast to bf16 for the p @ v dot in both). Both
scale q by 1/sqrt(d) in its own dtype before the q k^T dot. So "the same tokens" means: the two paths compute
the same products and differ only in the order of the float32 sums (tile sizes, online-softmax order), about
1e-6 relative in the statistic; the kept sets are equal except where two keys' priorities tie to within that.

Padding, done here, never by the caller: the query rows up to a multiple of ``block_q`` (padded rows are dropped
from the output and kept out of the statistic by an infinite log-sum-exp), the keys up to a multiple of
``block_k`` (as disallowed keys; a cache whose capacity is a multiple of ``block_k``, e.g. of the 1024-key blocks
``stream`` uses, is not copied), and on GPU the head dim up to a power of two >= 16 (zero columns change no score).

``interpret=None`` picks Pallas interpret mode on CPU, the compiled kernel elsewhere (Triton on GPU, Mosaic on
TPU). Interpret mode runs the GPU kernel by default (``target="tpu"`` runs the TPU one), so CPU tests run the
padding and the loops a device run does.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.experimental import pallas as pl

from evict3r_jax.layers import MASK_VALUE, matmul_precision

DEFAULT_BLOCKS = {"gpu": (64, 128), "tpu": (128, 512)}   # (block_q, block_k) by target
LANES = 128
DIMS_QK = (((1,), (1,)), ((), ()))                          # q @ k^T without a transpose
DIMS_PV = (((1,), (0,)), ((), ()))


@dataclasses.dataclass(frozen=True)
class Tiles:
    """How an [h, m, d] x [h, c, d] problem is tiled and padded for one target."""
    target: str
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


def sublanes(dtype) -> int:
    """Rows of a TPU vreg tile for ``dtype``: 8 for 32-bit, 16 for 16-bit (bf16's native tile is 16 x 128)."""
    return 8 * 4 // jnp.dtype(dtype).itemsize


def plan_tiles(m: int, c: int, d: int, target: str = "gpu", block_q: int | None = None,
               block_k: int | None = None, dtype=jnp.float32) -> Tiles:
    """Tile sizes and padding for ``target``. "gpu": Triton wants power-of-two tiles >= 16 (defaults 64 x 128,
    clipped to the problem). "tpu": query tiles a multiple of ``sublanes(dtype)`` (16 rows for bf16, 8 for f32;
    default 128, clipped to m rounded up to that), key tiles a multiple of 128 lanes (default 512)."""
    if target not in DEFAULT_BLOCKS:
        raise ValueError(f"unknown target {target!r} (gpu or tpu)")
    bq = DEFAULT_BLOCKS[target][0] if block_q is None else block_q
    bk = DEFAULT_BLOCKS[target][1] if block_k is None else block_k
    if target == "gpu":
        for name, b in (("block_q", bq), ("block_k", bk)):
            if b < 16 or b & (b - 1):
                raise ValueError(f"{name}={b}: Triton tiles are powers of two >= 16")
        bq = min(bq, max(16, pl.next_power_of_2(m)))
        bk = min(bk, max(16, pl.next_power_of_2(c)))
        d_pad = max(16, pl.next_power_of_2(d))
    else:
        rows = sublanes(dtype)
        if bq % rows or bk % LANES:
            raise ValueError(f"block_q={bq} must be a multiple of {rows} ({jnp.dtype(dtype).name}) and "
                             f"block_k={bk} of {LANES} on TPU")
        bq = min(bq, _round_up(m, rows))
        bk = min(bk, _round_up(c, LANES))
        # A block dim equal to the full array dim is legal in Mosaic; above one vreg, whole vregs of lanes.
        d_pad = d if d <= LANES else _round_up(d, LANES)
    return Tiles(target=target, block_q=bq, block_k=bk, m_pad=_round_up(m, bq), c_pad=_round_up(c, bk),
                 d_pad=d_pad)


def num_warps_for(tiles: Tiles) -> int:
    """Triton warps: 8 where the padded head size is 128 or more (as JAX's own GPU attention), else 4."""
    return 8 if tiles.d_pad >= 128 else 4


# ------------------------------------------------------------------------------------------------ GPU kernel
def _gpu_kernel(idx_ref, count_ref, q_ref, k_ref, v_ref, bias_ref, o_ref, *tot_refs, tiles: Tiles, m: int,
                precision):
    bq, bk = tiles.block_q, tiles.block_k
    q = q_ref[...]                                                   # [bq, dp], already scaled by 1/sqrt(d)
    n = count_ref[0]                                                 # listed (non-empty) key tiles

    def tile(j):
        start = pl.multiple_of(idx_ref[j] * bk, bk)
        return pl.ds(start, bk)

    def scores(keys):
        kb = k_ref[keys, :]                                          # [bk, dp]
        s = lax.dot_general(q, kb, DIMS_QK, precision=precision, preferred_element_type=jnp.float32)
        return s + bias_ref[:, keys]                                 # [bq, bk] + [1, bk] float32

    def online(j, carry):
        mx, den, acc = carry
        keys = tile(j)
        s = scores(keys)
        mx_new = jnp.maximum(mx, jnp.max(s, axis=1))
        p = jnp.exp(s - mx_new[:, None])                            # masked keys: exp(-1e30 - max) == 0
        corr = jnp.exp(mx - mx_new)
        vb = v_ref[keys, :]
        pv = lax.dot_general(p.astype(vb.dtype), vb, DIMS_PV, precision=precision,
                             preferred_element_type=jnp.float32)
        return mx_new, den * corr + jnp.sum(p, axis=1), acc * corr[:, None] + pv

    init = (jnp.full((bq,), MASK_VALUE, jnp.float32), jnp.zeros((bq,), jnp.float32),
            jnp.zeros((bq, tiles.d_pad), jnp.float32))
    mx, den, acc = lax.fori_loop(0, n, online, init)
    den = jnp.maximum(den, jnp.finfo(jnp.float32).tiny)              # no allowed key: output 0, not NaN
    o_ref[...] = (acc / den[:, None]).astype(o_ref.dtype)
    if not tot_refs:
        return
    (tot_ref,) = tot_refs
    lse = mx + jnp.log(den)
    if tiles.m_pad != m:                                             # padded query rows count for nothing
        row = pl.program_id(1) * bq + jnp.arange(bq, dtype=jnp.int32)
        lse = jnp.where(row < m, lse, jnp.inf)

    def totals(j, carry):
        p = jnp.exp(scores(tile(j)) - lse[:, None])
        tot_ref[pl.ds(j, 1), :] = jnp.sum(p, axis=0, keepdims=True)  # [1, bk], row j of the listed tiles
        return carry

    lax.fori_loop(0, n, totals, 0)


# ------------------------------------------------------------------------------------------------ TPU kernel
def _lanes(x, n: int):
    """A lane-replicated [rows, 128] value as [rows, n]."""
    return x[:, :n] if n <= LANES else jnp.tile(x, (1, n // LANES))


def _tpu_kernel(idx_ref, count_ref, q_ref, k_ref, v_ref, bias_ref, o_ref, *rest, tiles: Tiles, m: int,
                precision, with_key_totals: bool):
    tot_ref = rest[0] if with_key_totals else None
    mx_ref, den_ref, acc_ref = rest[-3:]                            # VMEM scratch
    bq, bk, kt = tiles.block_q, tiles.block_k, tiles.k_tiles
    i, j = pl.program_id(1), pl.program_id(2)                      # read here: not inside the branches
    n = count_ref[0]

    def scores():
        s = lax.dot_general(q_ref[...], k_ref[...], DIMS_QK, precision=precision,
                            preferred_element_type=jnp.float32)
        return s + bias_ref[...]                                     # [bq, bk] + [1, bk] float32

    @pl.when(j == 0)
    def _():
        mx_ref[...] = jnp.full(mx_ref.shape, MASK_VALUE, jnp.float32)
        den_ref[...] = jnp.zeros(den_ref.shape, jnp.float32)
        acc_ref[...] = jnp.zeros(acc_ref.shape, jnp.float32)

    @pl.when(j < n)
    def _():
        s = scores()
        mx_prev = mx_ref[...]                                        # [bq, 128]
        mx_new = jnp.maximum(mx_prev, jnp.max(s, axis=1, keepdims=True))
        p = jnp.exp(s - _lanes(mx_new, bk))
        corr = jnp.exp(mx_prev - mx_new)
        mx_ref[...] = mx_new
        den_ref[...] = den_ref[...] * corr + jnp.sum(p, axis=1, keepdims=True)
        v = v_ref[...]
        pv = lax.dot_general(p.astype(v.dtype), v, DIMS_PV, precision=precision,
                             preferred_element_type=jnp.float32)
        acc_ref[...] = acc_ref[...] * _lanes(corr, tiles.d_pad) + pv

    @pl.when(j == kt - 1)
    def _():
        den = jnp.maximum(den_ref[...], jnp.finfo(jnp.float32).tiny)  # no allowed key: output 0, not NaN
        o_ref[...] = (acc_ref[...] / _lanes(den, tiles.d_pad)).astype(o_ref.dtype)
        if with_key_totals:
            lse = mx_ref[...] + jnp.log(den)
            if tiles.m_pad != m:                                     # padded query rows count for nothing
                row = i * bq + lax.broadcasted_iota(jnp.int32, (bq, LANES), 0)
                lse = jnp.where(row < m, lse, jnp.inf)
            mx_ref[...] = lse                                        # the second sweep reads it

    if with_key_totals:
        @pl.when((j >= kt) & (j - kt < n))
        def _():
            p = jnp.exp(scores() - _lanes(mx_ref[...], bk))
            tot_ref[...] = jnp.sum(p, axis=0, keepdims=True)


def _tpu_index_maps(kt: int):
    """Block indices of the TPU grid (head, query tile, step): step j < kt is sweep 1 over listed tile j, step
    kt + j sweep 2 over listed tile j. V stays on the last tile in sweep 2 (not copied again)."""
    def listed(j, idx_ref):
        return idx_ref[jnp.where(j < kt, j, j - kt)]

    def position(j, count_ref):                                     # which statistic row sweep 2 writes
        return jnp.clip(j - kt, 0, jnp.maximum(count_ref[0] - 1, 0))

    return dict(
        q=lambda hh, i, j, idx, cnt: (hh, i, 0),
        k=lambda hh, i, j, idx, cnt: (hh, listed(j, idx), 0),
        v=lambda hh, i, j, idx, cnt: (hh, idx[jnp.minimum(j, kt - 1)], 0),
        bias=lambda hh, i, j, idx, cnt: (0, listed(j, idx)),
        out=lambda hh, i, j, idx, cnt: (hh, i, 0),
        tot=lambda hh, i, j, idx, cnt: (hh, i, position(j, cnt), 0, 0),
    )


# --------------------------------------------------------------------------------------------------- driver
def listed_tiles(allowed_pad, block_k: int):
    """(tile indices [k_tiles] int32, count [1] int32): the key tiles holding an allowed key, in order; the
    tail past the count repeats the last listed tile (tile 0 when none), so a TPU step there copies nothing."""
    any_allowed = allowed_pad.reshape(-1, block_k).any(axis=1)
    kt = any_allowed.shape[0]
    count = jnp.sum(any_allowed, dtype=jnp.int32)
    (idx,) = jnp.nonzero(any_allowed, size=kt, fill_value=0)
    idx = idx.astype(jnp.int32)
    idx = jnp.where(jnp.arange(kt) < count, idx, idx[jnp.maximum(count - 1, 0)])
    return idx, count[None]


@dataclasses.dataclass(frozen=True)
class KernelCost:
    """What one call executes (padded tiles included, as the device runs them) and moves to or from HBM."""
    flops: int
    transcendentals: int
    bytes_accessed: int


def kernel_cost(tiles: Tiles, heads: int, listed: int, itemsize: int, with_key_totals: bool) -> KernelCost:
    """FLOPs and bytes of one call over ``listed`` non-empty key tiles (the figures a roofline needs): per
    program (head, query tile) and listed tile, the q k^T and p v dots and, with the statistic, q k^T again;
    bytes as the programs request them (on GPU, L2 serves some of the repeats across a head's query tiles): q in
    and out once per program, the tile list and count, K once per sweep and V once per listed tile, the bias
    row per listed tile and sweep, the statistic's float32 row per listed tile."""
    programs = heads * tiles.q_tiles
    bq, bk, dp = tiles.block_q, tiles.block_k, tiles.d_pad
    sweeps = 2 if with_key_totals else 1
    dot = 2 * bq * bk * dp
    flops = programs * listed * (dot * (1 + sweeps) + 6 * bq * bk)
    transcendentals = programs * listed * (bq * bk * sweeps + bq)
    tile_bytes = bk * dp * itemsize
    moved = programs * (2 * bq * dp * itemsize + 4 * (tiles.k_tiles + 1)
                        + listed * (tile_bytes * (1 + sweeps) + 4 * bk * sweeps
                                    + (4 * bk if with_key_totals else 0)))
    return KernelCost(int(flops), int(transcendentals), int(moved))


def call_cost(q_shape, capacity: int, dtype, with_key_totals: bool, allowed=None, target: str = "gpu",
              block_q: int | None = None, block_k: int | None = None) -> KernelCost:
    """``kernel_cost`` of ``flash_attention`` on q [h, m, d] over ``capacity`` keys: over the tiles that
    ``allowed`` (a [capacity] bool array, host or device) leaves non-empty, or every tile when it is None."""
    h, m, d = q_shape
    tiles = plan_tiles(m, capacity, d, target, block_q, block_k, dtype)
    if allowed is None:
        listed = tiles.k_tiles
    else:
        pad = np.zeros(tiles.c_pad, bool)
        pad[:capacity] = np.asarray(allowed, bool)
        listed = int(pad.reshape(tiles.k_tiles, tiles.block_k).any(axis=1).sum())
    return kernel_cost(tiles, h, listed, jnp.dtype(dtype).itemsize, with_key_totals)


def _compiler_params(tiles: Tiles, num_warps: int | None, num_stages: int | None):
    if tiles.target == "tpu":
        from jax.experimental.pallas import tpu as pltpu
        return pltpu.CompilerParams(dimension_semantics=("parallel", "parallel", "arbitrary"))
    from jax.experimental.pallas import triton as pltriton
    return pltriton.CompilerParams(num_warps=num_warps_for(tiles) if num_warps is None else num_warps,
                                   num_stages=2 if num_stages is None else num_stages)


def _call_gpu(kernel, tiles: Tiles, h: int, dtype, with_key_totals: bool, **call):
    bq, kt, dp, cp = tiles.block_q, tiles.k_tiles, tiles.d_pad, tiles.c_pad
    in_specs = [
        pl.BlockSpec((kt,), lambda hh, i: (0,)),
        pl.BlockSpec((1,), lambda hh, i: (0,)),
        pl.BlockSpec((None, bq, dp), lambda hh, i: (hh, i, 0)),
        pl.BlockSpec((None, cp, dp), lambda hh, i: (hh, 0, 0)),      # whole heads in global memory
        pl.BlockSpec((None, cp, dp), lambda hh, i: (hh, 0, 0)),
        pl.BlockSpec((1, cp), lambda hh, i: (0, 0)),
    ]
    out_shape = [jax.ShapeDtypeStruct((h, tiles.m_pad, dp), dtype)]
    out_specs = [pl.BlockSpec((None, bq, dp), lambda hh, i: (hh, i, 0))]
    if with_key_totals:
        out_shape.append(jax.ShapeDtypeStruct((h, tiles.q_tiles, kt, tiles.block_k), jnp.float32))
        out_specs.append(pl.BlockSpec((None, None, kt, tiles.block_k), lambda hh, i: (hh, i, 0, 0)))
    return pl.pallas_call(kernel, grid=(h, tiles.q_tiles), in_specs=in_specs, out_specs=out_specs,
                          out_shape=out_shape, **call)


def _call_tpu(kernel, tiles: Tiles, h: int, dtype, with_key_totals: bool, **call):
    from jax.experimental.pallas import tpu as pltpu

    bq, bk, kt, dp = tiles.block_q, tiles.block_k, tiles.k_tiles, tiles.d_pad
    maps = _tpu_index_maps(kt)
    in_specs = [
        pl.BlockSpec((None, bq, dp), maps["q"]),
        pl.BlockSpec((None, bk, dp), maps["k"]),
        pl.BlockSpec((None, bk, dp), maps["v"]),
        pl.BlockSpec((1, bk), maps["bias"]),
    ]
    out_shape = [jax.ShapeDtypeStruct((h, tiles.m_pad, dp), dtype)]
    out_specs = [pl.BlockSpec((None, bq, dp), maps["out"])]
    if with_key_totals:
        out_shape.append(jax.ShapeDtypeStruct((h, tiles.q_tiles, kt, 1, bk), jnp.float32))
        out_specs.append(pl.BlockSpec((None, None, None, 1, bk), maps["tot"]))
    scratch = [pltpu.VMEM((bq, LANES), jnp.float32), pltpu.VMEM((bq, LANES), jnp.float32),
               pltpu.VMEM((bq, dp), jnp.float32)]
    grid_spec = pltpu.PrefetchScalarGridSpec(
        num_scalar_prefetch=2, grid=(h, tiles.q_tiles, kt * (2 if with_key_totals else 1)),
        in_specs=in_specs, out_specs=out_specs, scratch_shapes=scratch)
    return pl.pallas_call(kernel, grid_spec=grid_spec, out_shape=out_shape, **call)


@functools.partial(jax.jit, static_argnames=("block", "with_key_totals", "block_q", "block_k", "interpret",
                                             "target", "num_warps", "num_stages"))
def _flash_attention(q, k, v, allowed, block, with_key_totals, block_q, block_k, interpret, target, num_warps,
                     num_stages):
    del block  # the caller's reference key block; the kernel has its own tiles
    h, m, d = q.shape
    c = k.shape[1]
    if k.shape != (h, c, d) or v.shape != (h, c, d) or allowed.shape != (c,):
        raise ValueError(f"shapes q {q.shape}, k {k.shape}, v {v.shape}, allowed {allowed.shape} do not match "
                         f"q [h, m, d], k/v [h, c, d], allowed [c]")
    tiles = plan_tiles(m, c, d, target, block_q, block_k, q.dtype)
    precision = matmul_precision(q.dtype)
    q = q * jnp.asarray(d ** -0.5, q.dtype)                          # as the reference scales it
    k = k.astype(q.dtype)
    v = v.astype(q.dtype)
    if (tiles.m_pad, tiles.d_pad) != (m, d):
        q = jnp.pad(q, ((0, 0), (0, tiles.m_pad - m), (0, tiles.d_pad - d)))
    if (tiles.c_pad, tiles.d_pad) != (c, d):
        pad = ((0, 0), (0, tiles.c_pad - c), (0, tiles.d_pad - d))
        k, v = jnp.pad(k, pad), jnp.pad(v, pad)
    allowed_pad = jnp.pad(allowed, (0, tiles.c_pad - c))
    bias = jnp.where(allowed_pad, 0.0, MASK_VALUE).astype(jnp.float32)[None, :]       # [1, c_pad]
    idx, count = listed_tiles(allowed_pad, tiles.block_k)

    worst = kernel_cost(tiles, h, tiles.k_tiles, q.dtype.itemsize, with_key_totals)
    call = dict(compiler_params=None if interpret else _compiler_params(tiles, num_warps, num_stages),
                interpret=interpret, name="evict3r_flash_attention",
                cost_estimate=pl.CostEstimate(flops=worst.flops, transcendentals=worst.transcendentals,
                                              bytes_accessed=worst.bytes_accessed))
    if target == "tpu":
        kernel = functools.partial(_tpu_kernel, tiles=tiles, m=m, precision=precision,
                                   with_key_totals=with_key_totals)
        results = _call_tpu(kernel, tiles, h, q.dtype, with_key_totals, **call)(idx, count, q, k, v, bias)
    else:
        kernel = functools.partial(_gpu_kernel, tiles=tiles, m=m, precision=precision)
        results = _call_gpu(kernel, tiles, h, q.dtype, with_key_totals, **call)(idx, count, q, k, v, bias)
    out = results[0][:, :m, :d]
    if not with_key_totals:
        return out, None
    rows = results[1].reshape(h * tiles.q_tiles, tiles.k_tiles, tiles.block_k).sum(0)   # [listed, bk]
    rows = jnp.where((jnp.arange(tiles.k_tiles) < count[0])[:, None], rows, 0.0)         # unwritten rows: 0
    tot = jnp.zeros((tiles.k_tiles, tiles.block_k), jnp.float32).at[idx].add(rows)
    return out, tot.reshape(-1)[:c] / h


def flash_attention(q, k, v, allowed, block: int | None = None, with_key_totals: bool = False, *,
                    block_q: int | None = None, block_k: int | None = None, interpret: bool | None = None,
                    target: str | None = None, num_warps: int | None = None, num_stages: int | None = None):
    """Drop-in for ``layers.blocked_attention(q, k, v, allowed, block, with_key_totals)`` as a Pallas kernel.

    q [h, m, d], k and v [h, c, d] (cast to q's dtype; float32 or bfloat16), allowed [c] bool. Returns
    (out [h, m, d] in q's dtype, key totals [c] float32 or None). ``block`` (the reference's key block) is
    accepted for the drop-in and ignored: the kernel tiles by ``block_q`` query rows and ``block_k`` keys (see
    ``plan_tiles``: 64 x 128 on GPU, 128 x 512 on TPU, clipped to the problem) and pads m, c and d itself, so any
    m, c, d work. ``interpret=None``: interpret mode exactly when the default backend is the CPU. ``target``
    ("gpu" or "tpu") picks the kernel and its tiling, by default from the backend (the GPU kernel on CPU).
    ``num_warps``/``num_stages`` are Triton's (defaults ``num_warps_for(tiles)`` and 2). The dots run at
    ``layers.matmul_precision(q.dtype)``, as the reference's. Differentiation is not supported (inference only).
    """
    backend = jax.default_backend()
    if interpret is None:
        interpret = backend == "cpu"
    if target is None:
        target = "tpu" if backend == "tpu" else "gpu"
    if not interpret and backend == "cpu":
        raise ValueError("the compiled kernel needs a GPU or TPU backend; use interpret=True on CPU")
    return _flash_attention(q, k, v, allowed, block, bool(with_key_totals), block_q, block_k, bool(interpret),
                            target, num_warps, num_stages)

"""Transformer building blocks shared by DINOv2, the aggregator and the camera trunk.

Parameters are built by the small NNX modules below (names match the upstream module tree, so the converter's
key table reads like the torch state dict); the forward functions are pure functions of plain dict pytrees.
"""

from __future__ import annotations

import functools
from typing import Callable

import jax
import jax.numpy as jnp
from flax import nnx
from jaxtyping import Array, Float, Int

from evict3r_jax import hardware

# Additive value for masked attention logits: finite, so a fully masked row gives a uniform (not NaN) softmax,
# and so large that exp() underflows to exactly 0 next to any real logit, as upstream's finfo.min mask does.
MASK_VALUE = -1e30


# ----------------------------------------------------------------------------------------------- parameters
class LayerScale(nnx.Module):
    def __init__(self, dim: int, init_value: float):
        self.gamma = nnx.Param(jnp.full((dim,), init_value, jnp.float32))


class Mlp(nnx.Module):
    def __init__(self, dim: int, hidden: int, out: int, *, rngs: nnx.Rngs):
        self.fc1 = nnx.Linear(dim, hidden, rngs=rngs)
        self.fc2 = nnx.Linear(hidden, out, rngs=rngs)


class Attention(nnx.Module):
    def __init__(self, dim: int, num_heads: int, qk_norm: bool, *, rngs: nnx.Rngs):
        self.qkv = nnx.Linear(dim, 3 * dim, rngs=rngs)
        if qk_norm:
            self.q_norm = nnx.LayerNorm(dim // num_heads, rngs=rngs)
            self.k_norm = nnx.LayerNorm(dim // num_heads, rngs=rngs)
        self.proj = nnx.Linear(dim, dim, rngs=rngs)


class Block(nnx.Module):
    """Pre-norm transformer block (upstream ``layers/block.py::Block``) with LayerScale on both branches."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float, qk_norm: bool, init_value: float,
                 *, rngs: nnx.Rngs):
        self.norm1 = nnx.LayerNorm(dim, rngs=rngs)
        self.attn = Attention(dim, num_heads, qk_norm, rngs=rngs)
        self.ls1 = LayerScale(dim, init_value)
        self.norm2 = nnx.LayerNorm(dim, rngs=rngs)
        self.mlp = Mlp(dim, int(dim * mlp_ratio), dim, rngs=rngs)
        self.ls2 = LayerScale(dim, init_value)


def stacked_blocks(n: int, dim: int, num_heads: int, mlp_ratio: float, qk_norm: bool, init_value: float,
                   rngs: nnx.Rngs) -> Block:
    """``n`` blocks with every parameter stacked on a leading axis, to be run by ``jax.lax.scan``."""

    @nnx.split_rngs(splits=n)
    @nnx.vmap(in_axes=(0,), out_axes=0)
    def make(r: nnx.Rngs) -> Block:
        return Block(dim, num_heads, mlp_ratio, qk_norm, init_value, rngs=r)

    return make(rngs)


# ----------------------------------------------------------------------------------------------- forward
def linear(p: dict, x: Float[Array, "... i"]) -> Float[Array, "... o"]:
    """x @ kernel + bias in the kernel's dtype. A bf16 kernel multiplies bf16 inputs with float32 accumulation
    (the bias added in float32) and rounds the result to bf16, as torch autocast does; asking for the float32
    accumulator is also what puts the dot on oneDNN's bf16 (AMX) path on CPU: 5-6x the f32 rate there, where a
    dot with a bf16 result ran slower than f32. On a CPU without fast bf16 dots (``hardware.fast_bf16_matmul``)
    the bf16-rounded operands are multiplied as f32: a product of two bf16 values is exact in f32, so this is the
    same arithmetic (f32 sums, in another order) at the f32 rate. The residual stream, norms and softmax stay
    float32."""
    kernel = p["kernel"]
    if kernel.dtype == jnp.float32:
        return jnp.einsum("...i,io->...o", x.astype(kernel.dtype), kernel) + p["bias"]
    y = einsum_f32("...i,io->...o", x.astype(kernel.dtype), kernel)
    return (y + p["bias"].astype(jnp.float32)).astype(kernel.dtype)


def einsum_f32(spec: str, a: Array, b: Array) -> Array:
    """A float32 einsum of (possibly bf16) operands: bf16 products accumulated in float32 (``linear``)."""
    if a.dtype == b.dtype == jnp.float32 or hardware.fast_bf16_matmul():
        return jnp.einsum(spec, a, b, preferred_element_type=jnp.float32)
    return jnp.einsum(spec, a.astype(jnp.float32), b.astype(jnp.float32))


def layer_norm(p: dict | None, x: Float[Array, "... d"], eps: float) -> Float[Array, "... d"]:
    """LayerNorm computed in float32 (upstream autocast keeps norms in fp32); ``p=None`` means no affine."""
    xf = x.astype(jnp.float32)
    mean = xf.mean(-1, keepdims=True)
    var = jnp.square(xf - mean).mean(-1, keepdims=True)
    y = (xf - mean) * jax.lax.rsqrt(var + eps)
    if p is not None:
        y = y * p["scale"] + p["bias"]
    return y


def gelu(x: Array) -> Array:
    # torch nn.GELU() is the exact erf form.
    return jax.nn.gelu(x, approximate=False)


def mlp(p: dict, x: Float[Array, "... d"]) -> Float[Array, "... d"]:
    return linear(p["fc2"], gelu(linear(p["fc1"], x)))


def rope_2d(x: Float[Array, "... n d"], pos: Int[Array, "n 2"], base: float) -> Float[Array, "... n d"]:
    """Upstream ``RotaryPositionEmbedding2D``: first half of the head dims rotated by y, second half by x.

    Each half uses the rotate-half convention with frequencies 1/base^(2k/half) duplicated across the half.
    """
    half = x.shape[-1] // 2
    inv_freq = 1.0 / (base ** (jnp.arange(0, half, 2, dtype=jnp.float32) / half))

    def rotate(t, coord):
        angles = coord.astype(jnp.float32)[:, None] * inv_freq[None, :]
        angles = jnp.concatenate([angles, angles], axis=-1)
        cos, sin = jnp.cos(angles).astype(t.dtype), jnp.sin(angles).astype(t.dtype)
        t1, t2 = t[..., : half // 2], t[..., half // 2:]
        return t * cos + jnp.concatenate([-t2, t1], axis=-1) * sin

    return jnp.concatenate([rotate(x[..., :half], pos[:, 0]), rotate(x[..., half:], pos[:, 1])], axis=-1)


def project_qkv(p: dict, x: Float[Array, "... n d"], num_heads: int, pos: Int[Array, "n 2"] | None,
                rope_base: float | None):
    """q, k, v as [..., heads, n, head_dim]; q/k after qk-norm (if present) and then RoPE, as upstream.

    In the bf16 mode (a bf16 ``qkv`` kernel) q and k are normalised and rotated in float32 and then rounded to
    bf16 with v, as CUDA autocast runs them (layer_norm on its float32 list, the attention on its bf16 one).
    """
    *lead, n, d = x.shape
    qkv = linear(p["qkv"], x).reshape(*lead, n, 3, num_heads, d // num_heads)
    qkv = jnp.moveaxis(qkv, (-3, -2), (0, -3))  # [3, ..., heads, n, head_dim]
    q, k, v = qkv[0], qkv[1], qkv[2]
    if "q_norm" in p:
        q, k = layer_norm(p["q_norm"], q, 1e-5), layer_norm(p["k_norm"], k, 1e-5)
    if pos is not None:
        q, k = rope_2d(q, pos, rope_base), rope_2d(k, pos, rope_base)
    return q.astype(v.dtype), k.astype(v.dtype), v


def attention_logits(q: Float[Array, "... h m d"], k: Float[Array, "... h c d"],
                     allowed: Array | None) -> Float[Array, "... h m c"]:
    """q k^T / sqrt(d) in float32; ``allowed`` broadcasts to [..., m, c] (False = masked: MASK_VALUE)."""
    logits = einsum_f32("...md,...cd->...mc", q, k) * (q.shape[-1] ** -0.5)
    if allowed is not None:
        logits = jnp.where(allowed, logits, MASK_VALUE)
    return logits


def attention_weights(q: Float[Array, "... h m d"], k: Float[Array, "... h c d"],
                      allowed: Array | None) -> Float[Array, "... h m c"]:
    """Softmax(q k^T / sqrt(d)) in float32; ``allowed`` broadcasts to [..., m, c] (False = masked)."""
    return jax.nn.softmax(attention_logits(q, k, allowed), axis=-1)


def attend(q, k, v, allowed=None) -> Float[Array, "... h m d"]:
    """Softmax attention with the [..., m, c] scores materialised (short key axes: frames, DINO, camera).

    An unmasked call takes the form ``unmasked_kernel`` picks for the platform being built for: on GPU
    ``jax.nn.dot_product_attention`` (cuDNN's fused kernel where it applies), on CPU the C++ kernel of
    ``kernels.cpu_attention`` where it can run (f32 or bf16, its head sizes, a compiler present). Otherwise the
    einsum/softmax form, which XLA fuses; on CPU it measured faster than dot_product_attention's XLA lowering
    (22 vs 57 ms for 6 heads x 1041 tokens on one core).
    """
    if allowed is None and q.ndim >= 3:
        kernel = unmasked_kernel(q, k, v)
        if kernel in ("cudnn", "xla"):
            return fused_attention(q, k, v, implementation=kernel if kernel == "cudnn" else None)
        if kernel == "cpu":
            return _cpu_kernel_attention(q, k, v)  # bf16 operands too (AMX tiles where the CPU has them)
    return _materialised_attention(q, k, v, allowed)


def unmasked_kernel(q, k, v) -> str:
    """The form of an unmasked ``attend`` on ``hardware.target_platform()``: "cudnn" (CUDA, bf16/fp16, a head dim
    that is a multiple of 8 up to 128, cuDNN present, not turned off by the self-check), "xla"
    (dot_product_attention's XLA form: other GPU cases), "cpu" (the C++ kernel, where it can run) or "einsum"."""
    platform = hardware.target_platform()
    d = q.shape[-1]
    if hardware.is_gpu(platform):
        cudnn_fits = (q.dtype in (jnp.bfloat16, jnp.float16) and k.dtype == v.dtype == q.dtype and d % 8 == 0
                      and d <= 128 and v.shape[-1] == d)
        usable = platform == "cuda" and hardware.kernel_enabled("cudnn") and hardware.cudnn_version() is not None
        return "cudnn" if cudnn_fits and usable else "xla"
    if platform == "cpu" and hardware.kernel_enabled("cpu") and _cpu_kernel_fits(q, k, v):
        return "cpu"
    return "einsum"


def _materialised_attention(q, k, v, allowed=None):
    return attention_and_logits(q, k, v, allowed)[0]


def attention_and_logits(q, k, v, allowed=None):
    """The materialised attention and its float32 logits [..., h, m, c]: a loss on the attention
    (``train.correspondence``) reads the logits the forward computes anyway, with no second q k^T."""
    logits = attention_logits(q, k, allowed)
    w = jax.nn.softmax(logits, axis=-1).astype(v.dtype)
    return einsum_f32("...mc,...cd->...md", w, v).astype(q.dtype), logits


def _cpu_kernel_fits(q, k, v) -> bool:
    from evict3r_jax.kernels import cpu_attention

    same_lead = q.shape[:-2] == k.shape[:-2] == v.shape[:-2] and k.shape[-1] == v.shape[-1] == q.shape[-1]
    return same_lead and cpu_attention.fits(q, k, v)


@jax.custom_vjp
def _cpu_kernel_attention(q, k, v):
    """Unmasked attention through the C++ CPU kernel (kernels/cpu_attention): 6 heads x 1041 tokens took 15 ms
    against the materialised form's 23 on one core, 13 against 25 on two. Its derivative is the materialised
    form's (recomputed), so training is unaffected."""
    from evict3r_jax.kernels import cpu_attention

    return cpu_attention.attention(q, k, v)


def _cpu_kernel_fwd(q, k, v):
    return _cpu_kernel_attention(q, k, v), (q, k, v)


def _cpu_kernel_bwd(residuals, g):
    return jax.vjp(_materialised_attention, *residuals)[1](g)


_cpu_kernel_attention.defvjp(_cpu_kernel_fwd, _cpu_kernel_bwd)


def fused_attention(q: Float[Array, "... h m d"], k: Float[Array, "... h c d"],
                    v: Float[Array, "... h c d"], implementation: str | None = None) -> Float[Array, "... h m d"]:
    """Unmasked softmax attention through ``jax.nn.dot_product_attention`` (its [batch, n, heads, d] layout);
    ``implementation="cudnn"`` for cuDNN's fused kernel (None is its XLA form)."""
    to_bnhd = lambda x: jnp.swapaxes(x.reshape(-1, *x.shape[-3:]), 1, 2)  # noqa: E731
    o = jax.nn.dot_product_attention(to_bnhd(q), to_bnhd(k), to_bnhd(v).astype(q.dtype),
                                     implementation=implementation)
    return jnp.swapaxes(o, 1, 2).reshape(*q.shape[:-1], v.shape[-1])


# An attention core maps (q, k, v) of one block to (output [..., h, n, d], auxiliary result).
AttentionCore = Callable[[Array, Array, Array], tuple[Array, object]]


def plain_core(allowed=None) -> AttentionCore:
    return lambda q, k, v: (attend(q, k, v, allowed), None)


def block(p: dict, x: Float[Array, "... n d"], *, num_heads: int, eps: float, core: AttentionCore,
          pos: Int[Array, "n 2"] | None = None, rope_base: float | None = None):
    """x + ls1 * attn(norm1 x); then + ls2 * mlp(norm2 x). Returns (x, the core's auxiliary result)."""
    h = layer_norm(p["norm1"], x, eps).astype(x.dtype)
    q, k, v = project_qkv(p["attn"], h, num_heads, pos, rope_base)
    o, aux = core(q, k, v)
    o = jnp.moveaxis(o, -3, -2)
    o = linear(p["attn"]["proj"], o.reshape(*o.shape[:-2], -1))
    x = x + p["ls1"]["gamma"].astype(x.dtype) * o
    h = layer_norm(p["norm2"], x, eps).astype(x.dtype)
    x = x + p["ls2"]["gamma"].astype(x.dtype) * mlp(p["mlp"], h)
    return x, aux


def frame_causal_allowed(frame_of_query: Int[Array, "m"], frame_of_key: Int[Array, "c"]) -> Array:
    """Upstream's clip mask: a query may see keys of its own and earlier frames."""
    return frame_of_key[None, :] <= frame_of_query[:, None]


def matmul_precision(dtype) -> jax.lax.Precision:
    """The dots' precision of the cache attention, ``blocked_attention`` and the Pallas kernel alike, on every
    backend: HIGHEST for float32 (IEEE products: no TF32 on GPU, no one-pass bf16 on TPU; the parity mode),
    DEFAULT for 16-bit inputs (their products are exact in the float32 accumulator both use)."""
    return jax.lax.Precision.HIGHEST if jnp.dtype(dtype) == jnp.float32 else jax.lax.Precision.DEFAULT


def blocked_attention(q: Float[Array, "h m d"], k: Float[Array, "h c d"], v: Float[Array, "h c d"],
                      allowed: Array, block: int, with_key_totals: bool):
    """Attention over a long key axis in blocks of ``block`` keys (online softmax), never holding [h, m, c].

    ``allowed`` [c] marks usable keys. Returns (output [h, m, d], key totals [c] or None), where the key
    total of key j is sum over queries of the head-mean softmax probability, sum_q mean_h p[h, q, j]: Evict3R's
    per-key statistic. It comes from a second blocked pass with the per-row log-sum-exp, exp(s - lse), which is
    exactly the softmax, so the statistic costs no materialised attention matrix either.

    Blocks with no valid key are skipped (``lax.cond``), so a step costs what the cache holds, not its
    capacity. Under ``jax.vmap`` (a budget sweep) a batched ``cond`` would become a select that computes every
    block for every member, so the batching rule maps the members one after another instead
    (``map_over_members``): each member skips its own empty blocks.
    """
    c = k.shape[1]
    if c % block:
        raise ValueError(f"key count {c} is not a multiple of the key block {block}")
    return _blocked_attention_fn(block, with_key_totals)(q, k, v, allowed)


@functools.cache
def _blocked_attention_fn(block: int, with_key_totals: bool):
    fn = jax.custom_batching.custom_vmap(
        functools.partial(_blocked_attention_impl, block=block, with_key_totals=with_key_totals))
    fn.def_vmap(functools.partial(map_over_members, fn))
    return fn


def map_over_members(fn, axis_size: int, in_batched, *args):
    """vmap rule: run ``fn`` member by member (``lax.map``), unbatched operands shared by all members."""
    batched = [a for a, b in zip(args, in_batched) if b]

    def one(members):
        it = iter(members)
        return fn(*[next(it) if b else a for a, b in zip(args, in_batched)])

    out = jax.lax.map(one, batched)
    return out, jax.tree_util.tree_map(lambda _: True, out)


def _blocked_attention_impl(q, k, v, allowed, *, block: int, with_key_totals: bool):
    h, m, d = q.shape
    nb = k.shape[1] // block
    ab = allowed.reshape(nb, block)
    # The 1/sqrt(d) scale is applied to q once ([h, m, d]) rather than to every block of logits ([h, m, block]).
    qs = q * jnp.asarray(d ** -0.5, q.dtype)
    precision = matmul_precision(q.dtype)

    def key_block(x, i):  # a view of block i of [h, c, d]: no transposed copy of the whole cache
        return jax.lax.dynamic_slice_in_dim(x, i * block, block, axis=1)

    def logits(i, ablk):
        s = jnp.einsum("hmd,hcd->hmc", qs, key_block(k, i), precision=precision,
                       preferred_element_type=jnp.float32)
        return jnp.where(ablk[None, None, :], s, MASK_VALUE)

    def online_update(carry, i, ablk):
        mx, denom, acc = carry
        s = logits(i, ablk)
        mx_new = jnp.maximum(mx, s.max(-1))
        p = jnp.where(ablk[None, None, :], jnp.exp(s - mx_new[..., None]), 0.0)
        corr = jnp.exp(mx - mx_new)
        denom = denom * corr + p.sum(-1)
        vblk = key_block(v, i)
        acc = acc * corr[..., None] + jnp.einsum("hmc,hcd->hmd", p.astype(vblk.dtype), vblk, precision=precision,
                                                 preferred_element_type=jnp.float32)
        return mx_new, denom, acc

    def online(carry, xs):
        i, ablk = xs
        carry = jax.lax.cond(ablk.any(), lambda c: online_update(c, i, ablk), lambda c: c, carry)
        return carry, None

    init = (jnp.full((h, m), MASK_VALUE, jnp.float32), jnp.zeros((h, m), jnp.float32),
            jnp.zeros((h, m, d), jnp.float32))
    blocks = (jnp.arange(nb), ab)
    (mx, denom, acc), _ = jax.lax.scan(online, init, blocks)
    denom = jnp.maximum(denom, jnp.finfo(jnp.float32).tiny)  # no valid key at all: output 0, not NaN
    out = (acc / denom[..., None]).astype(q.dtype)
    if not with_key_totals:
        return out, None
    lse = mx + jnp.log(denom)

    def block_totals(i, ablk):
        p = jnp.where(ablk[None, None, :], jnp.exp(logits(i, ablk) - lse[..., None]), 0.0)
        return p.sum((0, 1)) / p.shape[0]  # one reduction: ~2x cheaper on CPU than mean-then-sum

    def totals(_, xs):
        i, ablk = xs
        return None, jax.lax.cond(ablk.any(), block_totals, lambda i, a: jnp.zeros((block,), jnp.float32), i, ablk)

    _, tot = jax.lax.scan(totals, None, blocks)
    return out, tot.reshape(-1)

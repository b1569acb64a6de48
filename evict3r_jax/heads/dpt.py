"""DPT head (upstream ``heads/dpt_head.py``) for depth and world points. Feature maps are NHWC."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from jaxtyping import Array, Float

from evict3r_jax import layers
from evict3r_jax.config import ModelConfig


class Conv(nnx.Module):
    def __init__(self, cin: int, cout: int, k: int, *, bias: bool = True, rngs: nnx.Rngs):
        self.kernel = nnx.Param(jax.random.normal(rngs.params(), (k, k, cin, cout)) / np.sqrt(cin * k * k))
        if bias:
            self.bias = nnx.Param(jnp.zeros((cout,)))


class ResidualConvUnit(nnx.Module):
    def __init__(self, f: int, *, rngs: nnx.Rngs):
        self.conv1 = Conv(f, f, 3, rngs=rngs)
        self.conv2 = Conv(f, f, 3, rngs=rngs)


class FusionBlock(nnx.Module):
    def __init__(self, f: int, has_residual: bool, *, rngs: nnx.Rngs):
        if has_residual:
            self.resConfUnit1 = ResidualConvUnit(f, rngs=rngs)
        self.resConfUnit2 = ResidualConvUnit(f, rngs=rngs)
        self.out_conv = Conv(f, f, 1, rngs=rngs)


class Scratch(nnx.Module):
    def __init__(self, out_channels, f: int, output_dim: int, *, rngs: nnx.Rngs):
        for i, c in enumerate(out_channels, start=1):
            setattr(self, f"layer{i}_rn", Conv(c, f, 3, bias=False, rngs=rngs))
        for i in range(1, 5):
            setattr(self, f"refinenet{i}", FusionBlock(f, has_residual=i != 4, rngs=rngs))
        self.output_conv1 = Conv(f, f // 2, 3, rngs=rngs)
        self.output_conv2_0 = Conv(f // 2, 32, 3, rngs=rngs)
        self.output_conv2_2 = Conv(32, output_dim, 1, rngs=rngs)


class DPTHead(nnx.Module):
    def __init__(self, cfg: ModelConfig, output_dim: int, *, rngs: nnx.Rngs):
        oc = cfg.dpt_out_channels
        self.norm = nnx.LayerNorm(2 * cfg.embed_dim, rngs=rngs)
        self.projects = nnx.List([Conv(2 * cfg.embed_dim, c, 1, rngs=rngs) for c in oc])
        # resize_layers: ConvTranspose k4 s4, ConvTranspose k2 s2, identity, Conv k3 s2 p1 (kernels HWIO).
        self.resize_0 = Conv(oc[0], oc[0], 4, rngs=rngs)
        self.resize_1 = Conv(oc[1], oc[1], 2, rngs=rngs)
        self.resize_3 = Conv(oc[3], oc[3], 3, rngs=rngs)
        self.scratch = Scratch(oc, cfg.dpt_features, output_dim, rngs=rngs)


# ----------------------------------------------------------------------------------------------- ops
def conv2d(p: dict, x: Float[Array, "n h w c"], stride: int = 1) -> Float[Array, "n h2 w2 o"]:
    k = p["kernel"].shape[0]
    y = jax.lax.conv_general_dilated(x, p["kernel"].astype(x.dtype), (stride, stride), [(k // 2, k // 2)] * 2,
                                     dimension_numbers=("NHWC", "HWIO", "NHWC"))
    return y + p["bias"].astype(x.dtype) if "bias" in p else y


def conv_transpose_stride_k(p: dict, x: Float[Array, "n h w c"]) -> Float[Array, "n hk wk o"]:
    """ConvTranspose2d with stride == kernel and no padding: each pixel paints its own k x k output block."""
    k = p["kernel"].shape[0]
    n, h, w, _ = x.shape
    y = jnp.einsum("nhwc,ijco->nhiwjo", x, p["kernel"].astype(x.dtype))
    return y.reshape(n, h * k, w * k, -1) + p["bias"].astype(x.dtype)


def _align_corners_taps(n_in: int, n_out: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For each output index: the two source indices and the weight of the upper one, with align_corners=True
    (torch's source-index rule)."""
    scale = (n_in - 1) / (n_out - 1) if n_out > 1 else 0.0
    src = np.arange(n_out, dtype=np.float32) * np.float32(scale)
    lo = np.minimum(np.floor(src).astype(np.int64), n_in - 1)
    hi = np.minimum(lo + 1, n_in - 1)
    return lo, hi, (src - lo).astype(np.float32)


def _lerp_axis(x: Array, n_out: int, axis: int) -> Array:
    lo, hi, frac = _align_corners_taps(x.shape[axis], n_out)
    shape = [1] * x.ndim
    shape[axis] = n_out
    frac = jnp.asarray(frac.reshape(shape), x.dtype)
    return jnp.take(x, lo, axis) * (1 - frac) + jnp.take(x, hi, axis) * frac


def resize_bilinear_align_corners(x: Float[Array, "n h w c"], size: tuple[int, int]) -> Float[Array, "n H W c"]:
    """torch ``F.interpolate(mode="bilinear", align_corners=True)``; jax.image.resize uses half-pixel centres.

    Two taps per output along each axis (gathers at static indices): the dense [H, h] x [W, w] interpolation
    matrices did 5.5 GFLOP for the final 224x296 -> 392x518 resize of mid's 32 channels, 48 ms against 2.2 ms
    for this form (torch's own kernel: 6.2 ms), with the same weights (to 7e-7).
    """
    return _lerp_axis(_lerp_axis(x, size[0], 1), size[1], 2)


def uv_pos_embed_tables(h: int, w: int, channels: int, aspect: float) -> tuple[np.ndarray, np.ndarray]:
    """Upstream ``create_uv_grid`` + ``position_grid_to_embed`` (omega 100), factored: the first half of the
    channels depends only on the column (u), the second only on the row (v). Returns ([w, C/2], [h, C/2])."""
    diag = (aspect ** 2 + 1.0) ** 0.5
    span_x, span_y = aspect / diag, 1.0 / diag
    u = np.linspace(-span_x * (w - 1) / w, span_x * (w - 1) / w, w, dtype=np.float32)
    v = np.linspace(-span_y * (h - 1) / h, span_y * (h - 1) / h, h, dtype=np.float32)
    quarter = channels // 4
    omega = 1.0 / 100.0 ** (np.arange(quarter, dtype=np.float64) / quarter)

    def sincos(coord):
        ang = coord.astype(np.float64)[:, None] * omega[None]
        return np.concatenate([np.sin(ang), np.cos(ang)], -1).astype(np.float32)

    return sincos(u), sincos(v)


def uv_pos_embed(h: int, w: int, channels: int, aspect: float) -> np.ndarray:
    """The full [h, w, channels] embedding (for tests; the head broadcasts the two tables instead)."""
    u_table, v_table = uv_pos_embed_tables(h, w, channels, aspect)
    half = channels // 2
    return np.concatenate([np.broadcast_to(u_table[None], (h, w, half)),
                           np.broadcast_to(v_table[:, None], (h, w, half))], -1)


def add_pos_embed(x: Float[Array, "n h w c"], aspect: float, ratio: float = 0.1) -> Float[Array, "n h w c"]:
    # Broadcast in the graph from [w, C/2] and [h, C/2] tables: a full-resolution constant would be ~100 MB
    # per head at 518x392 and slow XLA's constant folding.
    _, h, w, c = x.shape
    u_table, v_table = (jnp.asarray(t, x.dtype) for t in uv_pos_embed_tables(h, w, c, aspect))
    emb = jnp.concatenate([jnp.broadcast_to(u_table[None], (h, w, c // 2)),
                           jnp.broadcast_to(v_table[:, None], (h, w, c // 2))], -1)
    return x + ratio * emb


def residual_conv_unit(p: dict, x: Array) -> Array:
    # Upstream's ReLU(inplace=True) overwrites x before the skip, so the skip adds relu(x), not x.
    rx = jax.nn.relu(x)
    return conv2d(p["conv2"], jax.nn.relu(conv2d(p["conv1"], rx))) + rx


def fusion_block(p: dict, x: Array, skip: Array | None, size: tuple[int, int]) -> Array:
    if skip is not None:
        x = x + residual_conv_unit(p["resConfUnit1"], skip)
    x = residual_conv_unit(p["resConfUnit2"], x)
    return conv2d(p["out_conv"], resize_bilinear_align_corners(x, size))


# ----------------------------------------------------------------------------------------------- head
def dpt_head(p: dict, cfg: ModelConfig, level_tokens: list[Array], image_hw: tuple[int, int], activation: str):
    """Dense prediction from the four selected aggregator layers' patch tokens, each [n, h*w, 2*embed].

    Returns (values [n, H, W, c], confidence [n, H, W]); ``activation`` is "exp" (depth) or "inv_log" (points).
    """
    H, W = image_hw
    h, w = H // cfg.patch_size, W // cfg.patch_size
    aspect = W / H
    levels = []
    for i, tok in enumerate(level_tokens):
        x = layers.layer_norm(p["norm"], tok, 1e-5).astype(tok.dtype).reshape(-1, h, w, tok.shape[-1])
        x = add_pos_embed(conv2d(p["projects"][i], x), aspect)
        if i == 0:
            x = conv_transpose_stride_k(p["resize_0"], x)
        elif i == 1:
            x = conv_transpose_stride_k(p["resize_1"], x)
        elif i == 3:
            x = conv2d(p["resize_3"], x, stride=2)
        levels.append(x)

    s = p["scratch"]
    r1, r2, r3, r4 = (conv2d(s[f"layer{i}_rn"], x) for i, x in enumerate(levels, start=1))
    out = fusion_block(s["refinenet4"], r4, None, r3.shape[1:3])
    out = fusion_block(s["refinenet3"], out, r3, r2.shape[1:3])
    out = fusion_block(s["refinenet2"], out, r2, r1.shape[1:3])
    out = fusion_block(s["refinenet1"], out, r1, (2 * r1.shape[1], 2 * r1.shape[2]))
    out = conv2d(s["output_conv1"], out)
    out = add_pos_embed(resize_bilinear_align_corners(out, (h * cfg.patch_size, w * cfg.patch_size)), aspect)
    out = conv2d(s["output_conv2_2"], jax.nn.relu(conv2d(s["output_conv2_0"], out)))
    values, conf = out[..., :-1], 1.0 + jnp.exp(out[..., -1])
    if activation == "exp":
        values = jnp.exp(values)
    elif activation == "inv_log":
        values = jnp.sign(values) * jnp.expm1(jnp.abs(values))
    else:
        raise ValueError(f"unknown activation {activation!r}")
    return values, conf

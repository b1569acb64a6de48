"""Track head (upstream ``heads/track_head.py`` and ``heads/track_modules/``): point tracking from the aggregator.

A DPT feature extractor (128 channels at half resolution, no positional embedding, no output convolutions) gives
per-frame feature maps; the tracker samples a correlation pyramid around each track and refines coordinates and
track features with an EfficientUpdateFormer (time attention per track, space attention through virtual tracks).

The refinement is split so that the streaming tracker (``evict3r_jax.track_stream``) reuses it: everything the
query frame contributes (its coordinates, its sampled feature, its correlation windows and the positional
embedding at the query) is a ``query_context``, computed once, because upstream pins the query frame's
coordinates to the query points after every iteration. Feature maps are NHWC; coordinates are pixel (x, y).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from jaxtyping import Array, Bool, Float

from evict3r_jax import layers
from evict3r_jax.config import ModelConfig, TrackConfig
from evict3r_jax.heads import dpt

DOWN_RATIO = 2  # upstream TrackHead builds its DPT feature extractor with down_ratio=2


# ----------------------------------------------------------------------------------------------- parameters
class FeatureExtractor(nnx.Module):
    """Upstream ``DPTHead(feature_only=True, down_ratio=2, pos_embed=False)``: no ``output_conv2``."""

    def __init__(self, cfg: ModelConfig, *, rngs: nnx.Rngs):
        oc, f = cfg.track.out_channels, cfg.track.features
        self.norm = nnx.LayerNorm(2 * cfg.embed_dim, rngs=rngs)
        self.projects = nnx.List([dpt.Conv(2 * cfg.embed_dim, c, 1, rngs=rngs) for c in oc])
        self.resize_0 = dpt.Conv(oc[0], oc[0], 4, rngs=rngs)
        self.resize_1 = dpt.Conv(oc[1], oc[1], 2, rngs=rngs)
        self.resize_3 = dpt.Conv(oc[3], oc[3], 3, rngs=rngs)
        self.scratch = FeatureScratch(oc, f, rngs=rngs)


class FeatureScratch(nnx.Module):
    def __init__(self, out_channels, f: int, *, rngs: nnx.Rngs):
        for i, c in enumerate(out_channels, start=1):
            setattr(self, f"layer{i}_rn", dpt.Conv(c, f, 3, bias=False, rngs=rngs))
        for i in range(1, 5):
            setattr(self, f"refinenet{i}", dpt.FusionBlock(f, has_residual=i != 4, rngs=rngs))
        self.output_conv1 = dpt.Conv(f, f, 3, rngs=rngs)


class MultiheadAttention(nnx.Module):
    """torch ``nn.MultiheadAttention``: q, k, v packed in ``in_proj`` (in that order), then ``out_proj``."""

    def __init__(self, dim: int, *, rngs: nnx.Rngs):
        self.in_proj = nnx.Linear(dim, 3 * dim, rngs=rngs)
        self.out_proj = nnx.Linear(dim, dim, rngs=rngs)


class AttnBlock(nnx.Module):
    def __init__(self, dim: int, mlp_ratio: float, *, rngs: nnx.Rngs):
        self.norm1 = nnx.LayerNorm(dim, rngs=rngs)
        self.norm2 = nnx.LayerNorm(dim, rngs=rngs)
        self.attn = MultiheadAttention(dim, rngs=rngs)
        self.mlp = layers.Mlp(dim, int(dim * mlp_ratio), dim, rngs=rngs)


class CrossAttnBlock(nnx.Module):
    def __init__(self, dim: int, mlp_ratio: float, *, rngs: nnx.Rngs):
        self.norm1 = nnx.LayerNorm(dim, rngs=rngs)
        self.norm_context = nnx.LayerNorm(dim, rngs=rngs)
        self.norm2 = nnx.LayerNorm(dim, rngs=rngs)
        self.cross_attn = MultiheadAttention(dim, rngs=rngs)
        self.mlp = layers.Mlp(dim, int(dim * mlp_ratio), dim, rngs=rngs)


def _stacked(n: int, make, rngs: nnx.Rngs):
    @nnx.split_rngs(splits=n)
    @nnx.vmap(in_axes=(0,), out_axes=0)
    def build(r: nnx.Rngs):
        return make(r)

    return build(rngs)


class UpdateFormer(nnx.Module):
    """``EfficientUpdateFormer`` with its four block families stacked over depth (scanned together)."""

    def __init__(self, t: TrackConfig, *, rngs: nnx.Rngs):
        d, hid = t.transformer_dim, t.hidden_size
        self.input_norm = nnx.LayerNorm(d, rngs=rngs)
        self.input_transform = nnx.Linear(d, hid, rngs=rngs)
        self.output_norm = nnx.LayerNorm(hid, rngs=rngs)
        self.flow_head = nnx.Linear(hid, t.features + 2, rngs=rngs)
        self.virual_tracks = nnx.Param(jnp.zeros((1, t.num_virtual_tracks, 1, hid)))  # (sic) upstream's name
        self.time_blocks = _stacked(t.depth, lambda r: AttnBlock(hid, t.mlp_ratio, rngs=r), rngs)
        self.space_virtual_blocks = _stacked(t.depth, lambda r: AttnBlock(hid, t.mlp_ratio, rngs=r), rngs)
        self.space_point2virtual_blocks = _stacked(t.depth, lambda r: CrossAttnBlock(hid, t.mlp_ratio, rngs=r),
                                                   rngs)
        self.space_virtual2point_blocks = _stacked(t.depth, lambda r: CrossAttnBlock(hid, t.mlp_ratio, rngs=r),
                                                   rngs)


class Tracker(nnx.Module):
    """``BaseTrackerPredictor`` (use_spaceatt=True, predict_conf=True)."""

    def __init__(self, t: TrackConfig, *, rngs: nnx.Rngs):
        f = t.features
        self.corr_mlp = layers.Mlp(t.corr_levels * (2 * t.corr_radius + 1) ** 2, t.hidden_size, f, rngs=rngs)
        self.query_ref_token = nnx.Param(jnp.zeros((1, 2, t.transformer_dim)))
        self.updateformer = UpdateFormer(t, rngs=rngs)
        self.fmap_norm = nnx.LayerNorm(f, rngs=rngs)
        self.ffeat_norm = nnx.LayerNorm(f, rngs=rngs)    # upstream GroupNorm(1, f) on [points, f]: the same op
        self.ffeat_updater = nnx.Linear(f, f, rngs=rngs)  # upstream Sequential(Linear, GELU).0
        self.vis_predictor = nnx.Linear(f, 1, rngs=rngs)
        self.conf_predictor = nnx.Linear(f, 1, rngs=rngs)


class TrackHead(nnx.Module):
    def __init__(self, cfg: ModelConfig, *, rngs: nnx.Rngs):
        self.feature_extractor = FeatureExtractor(cfg, rngs=rngs)
        self.tracker = Tracker(cfg.track, rngs=rngs)


STACKED_GROUPS = tuple(f"track_head/tracker/updateformer/{g}/" for g in (
    "time_blocks", "space_virtual_blocks", "space_point2virtual_blocks", "space_virtual2point_blocks"))


# ----------------------------------------------------------------------------------------------- features
def feature_maps(p: dict, cfg: ModelConfig, level_tokens: list[Array],
                 image_hw: tuple[int, int]) -> Float[Array, "n h2 w2 f"]:
    """The feature extractor on the four selected layers' patch tokens, each [n, h*w, 2*embed]:
    [n, H/2, W/2, features] (the DPT fusion path without positional embeddings or output convolutions)."""
    H, W = image_hw
    ps = cfg.patch_size
    h, w = H // ps, W // ps
    levels = []
    for i, tok in enumerate(level_tokens):
        x = layers.layer_norm(p["norm"], tok, 1e-5).astype(tok.dtype).reshape(-1, h, w, tok.shape[-1])
        x = dpt.conv2d(p["projects"][i], x)
        if i == 0:
            x = dpt.conv_transpose_stride_k(p["resize_0"], x)
        elif i == 1:
            x = dpt.conv_transpose_stride_k(p["resize_1"], x)
        elif i == 3:
            x = dpt.conv2d(p["resize_3"], x, stride=2)
        levels.append(x)
    s = p["scratch"]
    r1, r2, r3, r4 = (dpt.conv2d(s[f"layer{i}_rn"], x) for i, x in enumerate(levels, start=1))
    out = dpt.fusion_block(s["refinenet4"], r4, None, r3.shape[1:3])
    out = dpt.fusion_block(s["refinenet3"], out, r3, r2.shape[1:3])
    out = dpt.fusion_block(s["refinenet2"], out, r2, r1.shape[1:3])
    out = dpt.fusion_block(s["refinenet1"], out, r1, (2 * r1.shape[1], 2 * r1.shape[2]))
    out = dpt.conv2d(s["output_conv1"], out)
    return dpt.resize_bilinear_align_corners(out, (h * ps // DOWN_RATIO, w * ps // DOWN_RATIO))


def level_tokens_from(collected: Float[Array, "k n p c2"], collect, cfg: ModelConfig) -> list[Array]:
    """The track head's four levels (patch tokens, float32) out of the collected aggregator layers."""
    return [collected[tuple(collect).index(layer)][:, cfg.num_special_tokens:].astype(jnp.float32)
            for layer in cfg.track.layers]


# ----------------------------------------------------------------------------------------------- sampling
def _source_index(coord: Array, size: int) -> Array:
    # Upstream's bilinear_sampler maps pixels to [-1, 1] with 2 / max(size - 1, 1) and grid_sample maps back with
    # align_corners=True; kept as the same round trip, which also sends every coordinate to 0 when size == 1.
    g = coord * np.float32(2.0 / max(size - 1, 1)) - 1.0
    return (g + 1.0) * np.float32((size - 1) / 2.0)


def bilinear_corners(xy: Float[Array, "... 2"], hw: tuple[int, int], padding: str):
    """torch ``grid_sample(align_corners=True)`` bilinear weights at pixel coordinates (x, y).

    Returns (rows [..., 4], cols [..., 4], weights [..., 4]) for the corners nw, ne, sw, se; out-of-bounds
    corners get weight 0 ("zeros" padding) and the coordinate is clamped first with "border" padding.
    """
    h, w = hw
    ix, iy = _source_index(xy[..., 0], w), _source_index(xy[..., 1], h)
    if padding == "border":
        ix, iy = jnp.clip(ix, 0.0, w - 1.0), jnp.clip(iy, 0.0, h - 1.0)
    elif padding != "zeros":
        raise ValueError(f"unknown padding {padding!r}")
    x0, y0 = jnp.floor(ix), jnp.floor(iy)
    x1, y1 = x0 + 1.0, y0 + 1.0
    cols = jnp.stack([x0, x1, x0, x1], -1)
    rows = jnp.stack([y0, y0, y1, y1], -1)
    weights = jnp.stack([(x1 - ix) * (y1 - iy), (ix - x0) * (y1 - iy), (x1 - ix) * (iy - y0),
                         (ix - x0) * (iy - y0)], -1)
    inside = (cols >= 0) & (cols <= w - 1) & (rows >= 0) & (rows <= h - 1)
    weights = jnp.where(inside, weights, 0.0)
    return (jnp.clip(rows, 0, h - 1).astype(jnp.int32), jnp.clip(cols, 0, w - 1).astype(jnp.int32), weights)


def bilinear_sample(fmap: Float[Array, "h w c"], xy: Float[Array, "... 2"], padding: str) -> Float[Array, "... c"]:
    """One feature map sampled at pixel coordinates (x, y) as upstream's ``bilinear_sampler``."""
    rows, cols, weights = bilinear_corners(xy, fmap.shape[:2], padding)
    return jnp.einsum("...k,...kc->...c", weights.astype(fmap.dtype), fmap[rows, cols])


def pyramid(fmaps: Float[Array, "... h w c"], levels: int) -> list[Array]:
    """Upstream CorrBlock's pyramid: 2x2 average pooling (floor) per level."""
    out = [fmaps]
    for _ in range(levels - 1):
        x = out[-1]
        h, w = x.shape[-3] // 2, x.shape[-2] // 2
        if h == 0 or w == 0:
            raise ValueError(f"feature map {fmaps.shape[-3:-1]} is too small for {levels} correlation levels")
        x = x[..., : 2 * h, : 2 * w, :].reshape(*x.shape[:-3], h, 2, w, 2, x.shape[-1])
        out.append(x.mean(axis=(-4, -2)))
    return out


def window_offsets(radius: int) -> np.ndarray:
    """[(2r+1)^2, 2] (dx, dy) offsets in upstream's order: torch.meshgrid(dy, dx, indexing="ij") stacked as the
    last axis and *added to (x, y)*, so the slow index moves x and the fast index moves y."""
    lin = np.linspace(-radius, radius, 2 * radius + 1, dtype=np.float32)
    slow, fast = np.meshgrid(lin, lin, indexing="ij")
    return np.stack([slow, fast], -1).reshape(-1, 2)


def correlation_windows(levels: list[Array], coords: Float[Array, "n 2"], radius: int) -> Float[Array, "n lk c"]:
    """Features of one frame's pyramid sampled on each point's (2r+1)^2 window, levels concatenated:
    [n, levels * (2r+1)^2, c] ("zeros" padding, as the correlation lookup)."""
    offsets = jnp.asarray(window_offsets(radius))
    return jnp.concatenate([bilinear_sample(lvl, coords[:, None] / np.float32(2 ** i) + offsets, "zeros")
                            for i, lvl in enumerate(levels)], axis=1)


def correlate(targets: Float[Array, "... c"], windows: Float[Array, "... lk c"]) -> Float[Array, "... lk"]:
    """Upstream samples the correlation volume targets . fmap / sqrt(c); sampling is linear, so this samples the
    features and correlates afterwards (81 taps per level instead of the whole map)."""
    return jnp.einsum("...c,...kc->...k", targets, windows) / np.float32(math.sqrt(targets.shape[-1]))


# ----------------------------------------------------------------------------------------------- embeddings
def flow_embedding(flows: Float[Array, "... 2"], channels: int) -> Float[Array, "... c2"]:
    """Upstream ``get_2d_embedding(cat_coords=False)``: per axis, even channels sin and odd cos of x * k * 1000 / C
    for k = 0, 2, ..., C - 2 (linear frequencies, not geometric)."""
    div = jnp.arange(0, channels, 2, dtype=jnp.float32) * np.float32(1000.0 / channels)

    def axis(v):
        ang = v[..., None] * div
        return jnp.stack([jnp.sin(ang), jnp.cos(ang)], -1).reshape(*v.shape, channels)

    return jnp.concatenate([axis(flows[..., 0]), axis(flows[..., 1])], -1)


def _sincos_1d(n: int, dim: int) -> np.ndarray:
    omega = 1.0 / 10000 ** (np.arange(dim // 2, dtype=np.float64) / (dim / 2.0))
    ang = np.arange(n, dtype=np.float64)[:, None] * omega[None]
    return np.concatenate([np.sin(ang), np.cos(ang)], -1).astype(np.float32)


def sample_pos_embed(coords: Float[Array, "... 2"], hw: tuple[int, int], dim: int) -> Float[Array, "... d"]:
    """Upstream ``get_2d_sincos_pos_embed(dim, (h, w))`` sampled bilinearly ("border") at feature-map coordinates.

    The table's first half depends only on the column (x) and its second half only on the row (y), so the corner
    values are gathered from two small [w, d/2] and [h, d/2] tables instead of a full [h, w, d] constant.
    """
    h, w = hw
    ex, ey = jnp.asarray(_sincos_1d(w, dim // 2)), jnp.asarray(_sincos_1d(h, dim // 2))
    rows, cols, weights = bilinear_corners(coords, hw, "border")
    corners = jnp.concatenate([ex[cols], ey[rows]], -1)
    return jnp.einsum("...k,...kd->...d", weights, corners)


# ----------------------------------------------------------------------------------------------- updateformer
def multihead_attention(p: dict, x: Array, context: Array, num_heads: int, allowed=None) -> Array:
    d = x.shape[-1]
    kernel, bias = p["in_proj"]["kernel"], p["in_proj"]["bias"]

    def heads(t, part):
        y = t @ kernel[:, part * d:(part + 1) * d] + bias[part * d:(part + 1) * d]
        return jnp.moveaxis(y.reshape(*y.shape[:-1], num_heads, d // num_heads), -2, -3)  # [..., h, n, dh]

    o = layers.attend(heads(x, 0), heads(context, 1), heads(context, 2), allowed)
    o = jnp.moveaxis(o, -3, -2)
    return layers.linear(p["out_proj"], o.reshape(*o.shape[:-2], d))


def attn_block(p: dict, x: Array, num_heads: int) -> Array:
    # Upstream overwrites x with norm1(x) before the residual: the skip adds the normalised x.
    x = layers.layer_norm(p["norm1"], x, 1e-5)
    x = x + multihead_attention(p["attn"], x, x, num_heads)
    return x + layers.mlp(p["mlp"], layers.layer_norm(p["norm2"], x, 1e-5))


def cross_attn_block(p: dict, x: Array, context: Array, num_heads: int, allowed=None) -> Array:
    x = layers.layer_norm(p["norm1"], x, 1e-5)
    context = layers.layer_norm(p["norm_context"], context, 1e-5)
    x = x + multihead_attention(p["cross_attn"], x, context, num_heads, allowed)
    return x + layers.mlp(p["mlp"], layers.layer_norm(p["norm2"], x, 1e-5))


def update_former(p: dict, t: TrackConfig, x: Float[Array, "b n s d"],
                  point_valid: Bool[Array, "b n"] | None) -> Float[Array, "b n s o"]:
    """EfficientUpdateFormer. ``point_valid`` masks padding points out of the virtual tracks' attention (the only
    place points see each other); all-valid is upstream's unmasked attention."""
    tokens = layers.linear(p["input_transform"], layers.layer_norm(p["input_norm"], x, 1e-5))
    init_tokens = tokens
    b, n, s, hid = tokens.shape
    virtual = jnp.broadcast_to(p["virual_tracks"], (b, t.num_virtual_tracks, s, hid))
    tokens = jnp.concatenate([tokens, virtual], axis=1)
    allowed = None if point_valid is None else point_valid[:, None, None, None, :]  # [b, s, heads, virtual, n]

    def layer(tokens, bp):
        time_p, virt_p, p2v_p, v2p_p = bp
        tokens = attn_block(time_p, tokens, t.num_heads)                      # attention over frames
        space = jnp.swapaxes(tokens, 1, 2)                                    # [b, s, n + virtual, hid]
        point, virt = space[:, :, :n], space[:, :, n:]
        virt = cross_attn_block(v2p_p, virt, point, t.num_heads, allowed)
        virt = attn_block(virt_p, virt, t.num_heads)
        point = cross_attn_block(p2v_p, point, virt, t.num_heads)
        return jnp.swapaxes(jnp.concatenate([point, virt], axis=2), 1, 2), None

    stacks = (p["time_blocks"], p["space_virtual_blocks"], p["space_point2virtual_blocks"],
              p["space_virtual2point_blocks"])
    tokens, _ = jax.lax.scan(layer, tokens, stacks)
    tokens = tokens[:, :n] + init_tokens
    return layers.linear(p["flow_head"], layers.layer_norm(p["output_norm"], tokens, 1e-5))


# ----------------------------------------------------------------------------------------------- tracker
def normalise_fmaps(p: dict, fmaps: Float[Array, "... h w c"]) -> Float[Array, "... h w c"]:
    """The tracker's ``fmap_norm`` (LayerNorm over channels), applied before anything samples the maps."""
    return layers.layer_norm(p["fmap_norm"], fmaps, 1e-5)


def query_context(t: TrackConfig, query_fmap: Float[Array, "b h w c"], query_points: Float[Array, "b n 2"]) -> dict:
    """What the query frame gives the refinement, fixed across iterations (its coordinates are pinned):
    coords [b, n, 2] (feature-map units), feat [b, n, c] (border-sampled), windows [b, n, L*(2r+1)^2, c],
    pos [b, n, transformer_dim] (the sincos embedding at the query)."""
    coords = query_points / np.float32(t.stride)
    levels = jax.vmap(lambda f: pyramid(f, t.corr_levels))(query_fmap)
    return dict(
        coords=coords,
        feat=jax.vmap(lambda f, c: bilinear_sample(f, c, "border"))(query_fmap, coords),
        windows=jax.vmap(lambda lv, c: correlation_windows(lv, c, t.corr_radius))(levels, coords),
        pos=sample_pos_embed(coords, query_fmap.shape[1:3], t.transformer_dim),
    )


def refine(p: dict, t: TrackConfig, query: dict, fmaps: Float[Array, "b s h w c"] | None,
           init_coords: Float[Array, "b s n 2"] | None, iterations: int,
           point_valid: Bool[Array, "b n"] | None = None):
    """Iterative refinement of the tracks in ``fmaps`` (the frames after the query frame, normalised; None for
    upstream's single-frame call) against the query context. ``init_coords`` (pixels) default to the query.

    Returns (coords of every iteration [iterations, b, 1 + s, n, 2] in pixels, vis [b, 1 + s, n],
    conf [b, 1 + s, n]); row 0 is the query frame, pinned to the query points.
    """
    b, n, c = query["feat"].shape
    s = 0 if fmaps is None else fmaps.shape[1]
    stride = np.float32(t.stride)
    q_coords = query["coords"]
    if s:
        rest = (jnp.broadcast_to(q_coords[:, None], (b, s, n, 2)) if init_coords is None
                else init_coords / stride)
        levels = pyramid(fmaps, t.corr_levels)            # each [b, s, h_l, w_l, c]
        sample_windows = jax.vmap(jax.vmap(lambda lv, xy: correlation_windows(lv, xy, t.corr_radius)))
    else:
        rest = jnp.zeros((b, 0, n, 2), q_coords.dtype)
    ref = p["query_ref_token"][0]
    ref_tokens = jnp.concatenate([ref[:1], jnp.broadcast_to(ref[1:2], (s, ref.shape[-1]))], 0)  # [1 + s, d]
    feats = jnp.broadcast_to(query["feat"][:, :, None], (b, n, 1 + s, c))                        # [b, n, 1 + s, c]

    def iteration(carry, _):
        rest, feats = carry
        rest = jax.lax.stop_gradient(rest)  # upstream detaches the coordinates at each iteration (training only)
        coords = jnp.concatenate([q_coords[:, None], rest], axis=1)                               # [b, 1 + s, n, 2]
        windows = query["windows"][:, :, None]
        if s:
            windows = jnp.concatenate([windows, jnp.moveaxis(sample_windows(levels, rest), 1, 2)], axis=2)
        corr = layers.mlp(p["corr_mlp"], correlate(feats, windows))                               # [b, n, 1 + s, c]
        flows = jnp.moveaxis(coords - coords[:, :1], 1, 2)                                        # [b, n, 1 + s, 2]
        flows_emb = jnp.concatenate([flow_embedding(flows, c // 2), flows / np.float32(t.max_scale),
                                     flows / np.float32(t.max_scale)], -1)
        x = jnp.concatenate([flows_emb, corr, feats], -1) + query["pos"][:, :, None]
        x = x + ref_tokens
        delta = update_former(p["updateformer"], t, x, point_valid)
        upd = layers.gelu(layers.linear(p["ffeat_updater"], layers.layer_norm(p["ffeat_norm"], delta[..., 2:], 1e-5)))
        feats = upd + feats
        rest = rest + jnp.moveaxis(delta[:, :, 1:, :2], 1, 2)
        coords = jnp.concatenate([q_coords[:, None], rest], axis=1)
        return (rest, feats), coords * stride

    (rest, feats), coord_iters = jax.lax.scan(iteration, (rest, feats), None, length=iterations)
    feats = jnp.moveaxis(feats, 1, 2)                                                             # [b, 1 + s, n, c]
    vis = jax.nn.sigmoid(layers.linear(p["vis_predictor"], feats)[..., 0])
    conf = jax.nn.sigmoid(layers.linear(p["conf_predictor"], feats)[..., 0])
    return coord_iters, vis, conf


def tracker(p: dict, t: TrackConfig, query_points: Float[Array, "b n 2"], fmaps: Float[Array, "b s h w c"],
            iterations: int | None = None, point_valid: Bool[Array, "b n"] | None = None):
    """Upstream ``BaseTrackerPredictor.forward``: tracks of every iteration [iterations, b, s, n, 2] (pixels),
    vis [b, s, n], conf [b, s, n]. Frame 0 of ``fmaps`` is the query frame."""
    fmaps = normalise_fmaps(p, fmaps)
    query = query_context(t, fmaps[:, 0], query_points)
    rest = fmaps[:, 1:] if fmaps.shape[1] > 1 else None
    return refine(p, t, query, rest, None, t.iterations if iterations is None else iterations, point_valid)


def track_head(p: dict, cfg: ModelConfig, level_tokens: list[Array], image_hw: tuple[int, int],
               query_points: Float[Array, "b n 2"], batch: int) -> dict:
    """Upstream ``TrackHead.forward`` on [batch * s] frames' level tokens: track [b, s, n, 2] (last iteration),
    track_vis, track_conf [b, s, n] and track_iterations [iterations, b, s, n, 2]."""
    fm = feature_maps(p["feature_extractor"], cfg, level_tokens, image_hw)
    fm = fm.reshape(batch, -1, *fm.shape[1:])
    coord_iters, vis, conf = tracker(p["tracker"], cfg.track, query_points, fm)
    return dict(track=coord_iters[-1], track_vis=vis, track_conf=conf, track_iterations=coord_iters)

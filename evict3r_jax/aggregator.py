"""The alternating frame/global attention aggregator (upstream ``models/aggregator.py``).

The ``depth`` frame/global block pairs run as one ``jax.lax.scan`` over stacked parameters, so a 24-layer
model compiles one layer body. How global attention sees other frames is a parameter (``GlobalAttention``): the
clip forward passes a frame-causal mask over all frames, the streaming step passes attention over the KV cache.
"""

from __future__ import annotations

from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from jaxtyping import Array, Float, Int

from evict3r_jax import dinov2, layers
from evict3r_jax.config import ModelConfig

RESNET_MEAN = (0.485, 0.456, 0.406)
RESNET_STD = (0.229, 0.224, 0.225)

# (q, k, v, layer index, state) -> (attention output, new state): how a global block attends.
GlobalAttention = Callable[[Array, Array, Array, Array, object], tuple[Array, object]]


class Aggregator(nnx.Module):
    def __init__(self, cfg: ModelConfig, *, rngs: nnx.Rngs):
        self.patch_embed = dinov2.patch_embed_params(cfg, rngs)
        blocks = lambda: layers.stacked_blocks(cfg.depth, cfg.embed_dim, cfg.num_heads, cfg.mlp_ratio,
                                               qk_norm=True, init_value=0.01, rngs=rngs)
        self.frame_blocks = blocks()
        self.global_blocks = blocks()
        # Index 0 of the special tokens is for the first frame of a sequence, index 1 for all later frames.
        self.camera_token = nnx.Param(1e-6 * jax.random.normal(rngs.params(), (1, 2, 1, cfg.embed_dim)))
        self.register_token = nnx.Param(
            1e-6 * jax.random.normal(rngs.params(), (1, 2, cfg.num_register_tokens, cfg.embed_dim)))


def token_positions(cfg: ModelConfig, height: int, width: int) -> Int[Array, "p 2"]:
    """(y, x) RoPE positions of one frame: specials at (0, 0), patches at (row + 1, col + 1), row-major."""
    h, w = height // cfg.patch_size, width // cfg.patch_size
    yy, xx = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    patches = np.stack([yy.ravel(), xx.ravel()], -1) + 1
    return jnp.asarray(np.concatenate([np.zeros((cfg.num_special_tokens, 2), np.int64), patches]), jnp.int32)


def patch_tokens(p: dict, cfg: ModelConfig, images: Float[Array, "n h w 3"]) -> Float[Array, "n q d"]:
    """The DINOv2 patch tokens of frames in [0, 1]: what depends on the image alone (a budget sweep computes them
    once for all its members)."""
    x = (images - jnp.asarray(RESNET_MEAN, images.dtype)) / jnp.asarray(RESNET_STD, images.dtype)
    return dinov2.embed_patches(p["patch_embed"], cfg, x)


def with_special_tokens(p: dict, patches: Float[Array, "n q d"], is_first_frame: Array) -> Float[Array, "n p d"]:
    """Tokens [camera, registers, patches] in float32; ``is_first_frame`` [n] picks special index 0.

    The residual stream between blocks is float32 in the bf16 mode too: upstream's concatenation with the float32
    special tokens promotes bf16 patch tokens under autocast, and every block's bf16 branch output is added to it
    in float32 (``layers.block``)."""
    patches = patches.astype(jnp.float32)
    special = jnp.concatenate([p["camera_token"], p["register_token"]], axis=2)[0].astype(jnp.float32)
    special = jnp.where(is_first_frame[:, None, None], special[0][None], special[1][None])
    return jnp.concatenate([special, patches], axis=1)


def embed_frames(p: dict, cfg: ModelConfig, images: Float[Array, "n h w 3"],
                 is_first_frame: Array) -> Float[Array, "n p d"]:
    """Tokens [camera, registers, patches] of frames in [0, 1]; ``is_first_frame`` [n] picks special index 0."""
    return with_special_tokens(p, patch_tokens(p, cfg, images), is_first_frame)


def frame_block(p: dict, cfg: ModelConfig, x: Float[Array, "b s p d"], pos: Int[Array, "p 2"]):
    """One frame block: attention within each frame."""
    b, s, n, d = x.shape
    x, _ = layers.block(p, x.reshape(b * s, n, d), num_heads=cfg.num_heads, eps=1e-5, core=layers.plain_core(),
                        pos=pos, rope_base=cfg.rope_freq)
    return x.reshape(b, s, n, d)


def global_block(p: dict, cfg: ModelConfig, x: Float[Array, "b s p d"], pos: Int[Array, "p 2"],
                 global_attention: GlobalAttention, layer, state):
    """One global block: attention across frames as ``global_attention`` provides it. Returns (x, state)."""
    b, s, n, d = x.shape
    core = lambda q, k, v: global_attention(q, k, v, layer, state)
    x, state = layers.block(p, x.reshape(b, s * n, d), num_heads=cfg.num_heads, eps=1e-5, core=core,
                            pos=jnp.tile(pos, (s, 1)), rope_base=cfg.rope_freq)
    return x.reshape(b, s, n, d), state


def run_blocks(p: dict, cfg: ModelConfig, tokens: Float[Array, "b s p d"], pos: Int[Array, "p 2"],
               global_attention: GlobalAttention, state, collect: Sequence[int]):
    """All frame/global block pairs. Returns (outputs [len(collect), b, s, p, 2d], final state).

    ``outputs[i]`` is upstream's ``output_list[collect[i]]``: frame-block output concatenated with the
    global-block output of that layer. Only the collected layers are kept, so memory does not grow with depth.
    """
    b, s, n, d = tokens.shape
    collect = tuple(collect)
    slot_of_layer = np.full(cfg.depth, len(collect), np.int32)  # uncollected layers write a scratch slot
    for i, layer in enumerate(collect):
        slot_of_layer[layer] = i
    out = jnp.zeros((len(collect) + 1, b, s, n, 2 * d), tokens.dtype)

    def body(carry, xs):
        x, state, out = carry
        frame_p, global_p, layer = xs
        with jax.named_scope("frame_block"):
            frame_out = frame_block(frame_p, cfg, x, pos)
        with jax.named_scope("global_block"):
            x, state = global_block(global_p, cfg, frame_out, pos, global_attention, layer, state)
        out = out.at[jnp.asarray(slot_of_layer)[layer]].set(jnp.concatenate([frame_out, x], axis=-1))
        return (x, state, out), None

    xs = (p["frame_blocks"], p["global_blocks"], jnp.arange(cfg.depth))
    (_, state, out), _ = jax.lax.scan(body, (tokens, state, out), xs)
    return out[: len(collect)], state


# (float32 logits [b, heads, s*p, s*p] of one global layer, layer index) -> a scalar summed over the layers.
AttentionTap = Callable[[Array, Array], Array]


def clip_global_attention(frames: int, tokens_per_frame: int, tap: AttentionTap | None = None) -> GlobalAttention:
    """Upstream's batch path: causal across frames, bidirectional within a frame. With ``tap``, the state is a
    running sum of ``tap(logits, layer)`` over the global layers, read from the logits the attention computes."""
    frame_of_token = jnp.arange(frames * tokens_per_frame) // tokens_per_frame
    allowed = layers.frame_causal_allowed(frame_of_token, frame_of_token)
    if tap is None:
        return lambda q, k, v, layer, state: (layers.attend(q, k, v, allowed), state)

    def tapped(q, k, v, layer, total):
        out, logits = layers.attention_and_logits(q, k, v, allowed)
        return out, total + tap(logits, layer)

    return tapped


def aggregate_clip(p: dict, cfg: ModelConfig, images: Float[Array, "b s h w 3"],
                   collect: Sequence[int] | None = None, attention_tap: AttentionTap | None = None):
    """Clip forward of the aggregator over all frames at once (upstream ``Aggregator.forward`` without cache):
    the collected layers [k, b, s, p, 2d]; with ``attention_tap``, (those, the tap's sum over global layers)."""
    b, s, h, w, _ = images.shape
    is_first = jnp.tile(jnp.arange(s) == 0, b)
    tokens = embed_frames(p, cfg, images.reshape(b * s, h, w, 3), is_first)
    tokens = tokens.reshape(b, s, *tokens.shape[1:])
    n = tokens.shape[2]
    collect = cfg.collected_layers if collect is None else collect
    state = None if attention_tap is None else jnp.zeros((), jnp.float32)
    out, state = run_blocks(p, cfg, tokens, token_positions(cfg, h, w), clip_global_attention(s, n, attention_tap),
                            state, collect)
    return out if attention_tap is None else (out, state)

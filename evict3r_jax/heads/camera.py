"""Camera head (upstream ``heads/camera_head.py``): iterative pose refinement with adaLN modulation.

How the trunk attends across frames is a parameter, as in the aggregator: the clip forward uses a frame-causal
mask over one token per frame; the streaming step uses the camera KV cache (``cache.camera_attention``).
"""

from __future__ import annotations

import functools
from typing import Callable

import jax
import jax.numpy as jnp
from flax import nnx
from jaxtyping import Array, Float

from evict3r_jax import layers
from evict3r_jax.config import ModelConfig

POSE_DIM = 9  # absT_quaR_FoV: translation (3), quaternion xyzw (4), fov_h, fov_w

# (q, k, v, trunk block index, iteration index, state) -> (attention output, new state)
TrunkAttention = Callable[[Array, Array, Array, Array, Array, object], tuple[Array, object]]


class CameraHead(nnx.Module):
    def __init__(self, cfg: ModelConfig, *, rngs: nnx.Rngs):
        dim = 2 * cfg.embed_dim
        # One parameter set per trunk block (not stacked for a scan, as the aggregator's are): the head runs every
        # block in each of its iterations on a single token, so it is bound by reading the weights, and a slice
        # a[j] of stacked weights is a copy XLA makes on every call (two mid blocks on one token: 24 ms from the
        # stacked tree, 2.6 ms from per-block arrays).
        self.trunk = nnx.List([layers.Block(dim, cfg.camera_num_heads, cfg.camera_mlp_ratio, qk_norm=False,
                                            init_value=0.01, rngs=rngs) for _ in range(cfg.camera_trunk_depth)])
        self.token_norm = nnx.LayerNorm(dim, rngs=rngs)
        self.trunk_norm = nnx.LayerNorm(dim, rngs=rngs)
        self.empty_pose_tokens = nnx.Param(jnp.zeros((1, 1, POSE_DIM)))
        self.embed_pose = nnx.Linear(POSE_DIM, dim, rngs=rngs)
        self.poseLN_modulation = nnx.Linear(dim, 3 * dim, rngs=rngs)  # upstream Sequential(SiLU, Linear).1
        self.pose_branch = layers.Mlp(dim, dim // 2, POSE_DIM, rngs=rngs)


def activate_pose(enc: Float[Array, "... 9"]) -> Float[Array, "... 9"]:
    """Translation and quaternion linear, field of view through relu (upstream defaults)."""
    return jnp.concatenate([enc[..., :7], jax.nn.relu(enc[..., 7:])], axis=-1)


def camera_head(p: dict, cfg: ModelConfig, last_layer_tokens: Float[Array, "... s p c"],
                trunk_attention: TrunkAttention, state):
    """Pose encodings of every refinement iteration, [iterations, ..., s, 9], and the final attention state."""
    pose_tokens = layers.layer_norm(p["token_norm"], last_layer_tokens[..., 0, :], 1e-5)
    heads = cfg.camera_num_heads
    # The trunk's blocks unrolled inside the iteration loop, each read from its own arrays (see CameraHead).
    blocks = [p["trunk"][j] for j in range(cfg.camera_trunk_depth)]

    def iteration(carry, it):
        enc, state = carry
        empty = jnp.broadcast_to(p["empty_pose_tokens"][0], enc.shape)
        module_input = layers.linear(p["embed_pose"], jnp.where(it == 0, empty, enc))
        shift, scale, gate = jnp.split(layers.linear(p["poseLN_modulation"], jax.nn.silu(module_input)), 3, -1)
        x = gate * (layers.layer_norm(None, pose_tokens, 1e-6) * (1 + scale) + shift) + pose_tokens
        for j, bp in enumerate(blocks):
            core = functools.partial(_trunk_core, trunk_attention, j, it, state)
            x, state = layers.block(bp, x, num_heads=heads, eps=1e-5, core=core)
        # enc starts at 0, so the first iteration's 0 + delta equals upstream's "enc = delta" exactly.
        enc = enc + layers.mlp(p["pose_branch"], layers.layer_norm(p["trunk_norm"], x, 1e-5))
        return (enc, state), activate_pose(enc)

    enc0 = jnp.zeros((*pose_tokens.shape[:-1], POSE_DIM), pose_tokens.dtype)
    (_, state), encs = jax.lax.scan(iteration, (enc0, state), jnp.arange(cfg.camera_iterations))
    return encs, state


def _trunk_core(trunk_attention: TrunkAttention, block: int, it, state, q, k, v):
    return trunk_attention(q, k, v, block, it, state)


def clip_trunk_attention(frames: int) -> TrunkAttention:
    """Upstream's batch path: one token per frame, causal across frames, iterations independent."""
    allowed = layers.frame_causal_allowed(jnp.arange(frames), jnp.arange(frames))
    return lambda q, k, v, j, it, state: (layers.attend(q, k, v, allowed), state)

"""StreamVGGT: parameter tree and the clip forward (all frames at once, frame-causal global attention).

    cfg = config.tiny()
    params = init_params(cfg, seed=0)          # a plain dict pytree
    out = forward(params, images, cfg=cfg)     # images [B, S, H, W, 3] in [0, 1]

The streaming step (``stream.step``) runs the same blocks and heads over a KV cache.
"""

from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from jaxtyping import Array, Float

from evict3r_jax import aggregator, geometry
from evict3r_jax.config import ModelConfig
from evict3r_jax.heads import camera, dpt, track


class StreamVGGT(nnx.Module):
    """Parameter container; names follow the upstream module tree (the track head when cfg.with_track_head)."""

    def __init__(self, cfg: ModelConfig, *, rngs: nnx.Rngs):
        self.aggregator = aggregator.Aggregator(cfg, rngs=rngs)
        self.camera_head = camera.CameraHead(cfg, rngs=rngs)
        self.depth_head = dpt.DPTHead(cfg, output_dim=2, rngs=rngs)
        self.point_head = dpt.DPTHead(cfg, output_dim=4, rngs=rngs)
        if cfg.with_track_head:
            self.track_head = track.TrackHead(cfg, rngs=rngs)


STACKED_GROUPS = ("aggregator/frame_blocks/", "aggregator/global_blocks/", "aggregator/patch_embed/blocks/",
                  *track.STACKED_GROUPS)
CAMERA_TRUNK = ("camera_head", "trunk")


def split_stacked_camera_trunk(flat: dict[tuple, object]) -> dict[tuple, object]:
    """Params stored before the camera trunk got one parameter set per block (``camera_head/trunk/attn/...``
    with the blocks on a leading axis) in today's layout (``camera_head/trunk/<block>/attn/...``). ``flat`` maps
    key tuples to arrays; anything else passes through, so a tree already in today's layout is unchanged."""
    out = {}
    for path, leaf in flat.items():
        if path[:2] == CAMERA_TRUNK and len(path) > 2 and not str(path[2]).isdigit():
            for j in range(leaf.shape[0]):
                out[(*CAMERA_TRUNK, j, *path[2:])] = leaf[j]
        else:
            out[path] = leaf
    return out


def stacked_camera_trunk_paths(flat: dict[tuple, object]) -> dict[tuple, object]:
    """The inverse for abstract leaves (``jax.ShapeDtypeStruct``): what a checkpoint in the stacked layout holds."""
    out, blocks = {}, {}
    for path, leaf in flat.items():
        if path[:2] == CAMERA_TRUNK and len(path) > 3:
            blocks.setdefault((*CAMERA_TRUNK, *path[3:]), []).append(leaf)
        else:
            out[path] = leaf
    for path, leaves in blocks.items():
        out[path] = jax.ShapeDtypeStruct((len(leaves), *leaves[0].shape), leaves[0].dtype,
                                         sharding=getattr(leaves[0], "sharding", None))
    return out


def init_params(cfg: ModelConfig, seed: int = 0) -> dict:
    """Random-init parameters as a plain nested dict of float32 arrays (results mean nothing without a checkpoint).

    The NNX modules give the tree (``abstract_params``); the values are drawn with numpy by role, which takes
    milliseconds where per-leaf XLA initialisers take tens of seconds on a small CPU: kernels N(0, 1/fan_in),
    biases 0, norm scales 1, LayerScale at upstream's init values, special tokens N(0, 1e-6).
    """
    rng = np.random.default_rng(seed)

    def draw(path, leaf):
        name = "/".join(str(getattr(k, "key", k)) for k in path)
        shape = tuple(leaf.shape)
        per_layer = shape[1:] if name.startswith(STACKED_GROUPS) else shape
        role = name.rsplit("/", 1)[-1]
        if role == "kernel":
            fan_in = int(np.prod(per_layer[:-1]))
            return (rng.standard_normal(shape) / np.sqrt(fan_in)).astype(np.float32)
        if role == "scale":
            return np.ones(shape, np.float32)
        if role == "gamma":
            return np.full(shape, 1.0 if "patch_embed" in name else 0.01, np.float32)
        if role == "bias":
            bias = np.zeros(shape, np.float32)
            if name == "camera_head/pose_branch/fc2/bias":
                bias[7:9] = 1.0  # a positive field of view, so random weights still give finite intrinsics
            return bias
        if role == "pos_embed":
            return (0.02 * rng.standard_normal(shape)).astype(np.float32)
        if role in ("cls_token", "mask_token", "empty_pose_tokens"):
            return np.zeros(shape, np.float32)
        return (1e-6 * rng.standard_normal(shape)).astype(np.float32)  # camera/register tokens

    return jax.tree_util.tree_map_with_path(draw, abstract_params(cfg))


def abstract_params(cfg: ModelConfig) -> dict:
    """The parameter tree as ``jax.ShapeDtypeStruct`` leaves, without allocating anything."""
    abstract = nnx.eval_shape(lambda: StreamVGGT(cfg, rngs=nnx.Rngs(0)))
    _, state = nnx.split(abstract)
    return nnx.to_pure_dict(state)


def cast_params(params: dict, dtype) -> dict:
    """The bf16 mode: aggregator matmul kernels in ``dtype``; norms, tokens and both heads stay float32, as
    under upstream's autocast (the heads run with autocast disabled)."""
    def cast(path, x):
        name = "/".join(str(getattr(k, "key", k)) for k in path)
        return x.astype(dtype) if name.startswith("aggregator/") and name.endswith("kernel") else x

    return jax.tree_util.tree_map_with_path(cast, params)


def count_params(tree) -> int:
    return sum(int(x.size) for x in jax.tree_util.tree_leaves(tree))


def dense_heads(p: dict, cfg: ModelConfig, collected: Float[Array, "k n p c2"], collect: Sequence[int],
                image_hw: tuple[int, int]) -> dict:
    """Depth and world points for n frames from the collected aggregator layers."""
    patch_tokens = [collected[tuple(collect).index(layer)][:, cfg.num_special_tokens:].astype(jnp.float32)
                    for layer in cfg.dpt_layers]
    depth, depth_conf = dpt.dpt_head(p["depth_head"], cfg, patch_tokens, image_hw, "exp")
    points, points_conf = dpt.dpt_head(p["point_head"], cfg, patch_tokens, image_hw, "inv_log")
    return dict(depth=depth[..., 0], depth_conf=depth_conf, world_points=points, world_points_conf=points_conf)


def camera_outputs(pose_enc: Float[Array, "... 9"], image_hw: tuple[int, int]) -> dict:
    extrinsic, intrinsic = geometry.pose_encoding_to_extri_intri(pose_enc, image_hw)
    return dict(pose_enc=pose_enc, extrinsic=extrinsic, intrinsic=intrinsic)


def clip_forward(params: dict, images: Float[Array, "b s h w 3"], query_points: Float[Array, "b q 2"] | None = None,
                 *, cfg: ModelConfig, collect: tuple[int, ...] | None = None,
                 attention_tap: aggregator.AttentionTap | None = None) -> dict:
    """Clip forward (upstream ``StreamVGGT.forward``). Outputs have leading [b, s] axes:

    depth [h, w], depth_conf [h, w], world_points [h, w, 3], world_points_conf [h, w], pose_enc [9],
    extrinsic [3, 4] (camera-from-world), intrinsic [3, 3]; plus ``pose_enc_iterations`` [iters, b, s, 9] and
    ``layers`` [len(collect), b, s, p, 2*embed] (the aggregator outputs of the collected layers).
    With ``query_points`` (pixel x, y in frame 0; needs cfg.with_track_head): ``track`` [b, s, q, 2],
    ``track_vis`` and ``track_conf`` [b, s, q], ``track_iterations`` [iters, b, s, q, 2].
    With ``attention_tap`` (``aggregator.aggregate_clip``; un-jitted callers such as a train step, whose tap
    closes over traced targets): ``attention_tap`` [], its sum over the global layers.
    """
    b, s, h, w, _ = images.shape
    collect = cfg.collected_layers if collect is None else tuple(collect)
    if not set(cfg.collected_layers) <= set(collect):
        raise ValueError(f"collect={collect} must include the layers the heads read: {cfg.collected_layers}")
    layer_out = aggregator.aggregate_clip(params["aggregator"], cfg, images, collect, attention_tap)
    tapped = {}
    if attention_tap is not None:
        layer_out, tapped = layer_out[0], {"attention_tap": layer_out[1]}
    last = layer_out[collect.index(cfg.depth - 1)].astype(jnp.float32)
    encs, _ = camera.camera_head(params["camera_head"], cfg, last, camera.clip_trunk_attention(s), None)
    flat = layer_out.reshape(len(collect), b * s, *layer_out.shape[3:])
    dense = {k: v.reshape(b, s, *v.shape[1:]) for k, v in dense_heads(params, cfg, flat, collect, (h, w)).items()}
    tracks = {}
    if query_points is not None:
        if not cfg.with_track_head:
            raise ValueError("query_points given but the config has no track head (with_track_head=False)")
        tracks = track.track_head(params["track_head"], cfg, track.level_tokens_from(flat, collect, cfg), (h, w),
                                  jnp.asarray(query_points, jnp.float32), b)
    return {**dense, **camera_outputs(encs[-1], (h, w)), "pose_enc_iterations": encs, "layers": layer_out,
            **tracks, **tapped}


forward = jax.jit(clip_forward, static_argnames=("cfg", "collect", "attention_tap"))

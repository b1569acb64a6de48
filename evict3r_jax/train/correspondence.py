"""Correspondence supervision for the global attention, from the scene generator's exact geometry.

    targets = correspondence_targets(seq, patch=14)      # seq: a scenes.Sequence (depths, cameras)
    targets.pairs [K, 2] (t, s), targets.index / targets.weight [K, P, 4], targets.visible [K, P]

For every frame t > 0 and every earlier frame s (the pairs (t, s), t > s), each patch centre of frame t is
followed to its surface point (frame t's exact depth there) and projected into frame s (``track_truth``): the
target is the patch of frame s it lands in, as bilinear weights over the 2x2 neighbouring patch centres (a soft
target, exact at sub-patch offsets), and it counts only where the point is visible in frame s (in front of the
camera, inside the image, not occluded: the track truth's relative depth test, 3%).

:func:`attention_tap` turns the targets into a loss on the clip forward's global attention
(``model.clip_forward(..., attention_tap=...)``): in the chosen layers and heads, the cross-entropy between the
attention of each frame-t patch query over frame s's patch keys (the softmax of the logits restricted to those
keys) and its target, averaged over visible points, heads and layers. It reads the logits the forward computes
anyway (``layers.attention_and_logits``), so it costs no second [heads, queries, keys] product.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from evict3r_jax import track_truth
from evict3r_jax.config import ModelConfig


CENTRE_NUDGE = 1e-3  # pixels added to the query centres' x and y (correspondence_targets)


@dataclass(frozen=True)
class CorrespondenceTargets:
    """Targets of one clip of S frames with P patches each, for the K = S (S - 1) / 2 pairs.

    pairs: int [K, 2] (t, s), t > s, in the order of :func:`frame_pairs`; xy: float32 [K, P, 2] pixel (x, y) in
    frame s of frame t's patch centres; visible: bool [K, P]; index: int32 [K, P, 4] row-major patch indices of
    frame s (the 2x2 patch centres around xy); weight: float32 [K, P, 4] their bilinear weights, summing to 1
    where visible and 0 elsewhere.
    """

    pairs: np.ndarray
    xy: np.ndarray
    visible: np.ndarray
    index: np.ndarray
    weight: np.ndarray


def frame_pairs(frames: int) -> np.ndarray:
    """int [K, 2]: (t, s) for every frame t > 0 and earlier frame s, t-major."""
    return np.array([(t, s) for t in range(1, frames) for s in range(t)], np.int64).reshape(-1, 2)


def patch_grid(image_hw: tuple[int, int], patch: int) -> tuple[int, int]:
    h, w = image_hw
    if h % patch or w % patch:
        raise ValueError(f"image size {h}x{w} (HxW) must be a multiple of the patch size {patch}")
    return h // patch, w // patch


def patch_centres(grid_hw: tuple[int, int], patch: int) -> np.ndarray:
    """float64 [P, 2]: pixel (x, y) of each patch's centre, row-major (the token order), with integer pixel
    centres (``geometry.pixel_rays``): patch column c spans pixels c*p .. c*p + p - 1."""
    rows, cols = np.meshgrid(np.arange(grid_hw[0]), np.arange(grid_hw[1]), indexing="ij")
    return np.stack([cols.ravel(), rows.ravel()], -1) * patch + (patch - 1) / 2


def soft_patch_target(xy: np.ndarray, grid_hw: tuple[int, int], patch: int):
    """Row-major patch indices int32 [N, 4] and bilinear weights float32 [N, 4] over the 2x2 patch centres
    around pixels (x, y) [N, 2] (clamped to the outermost centres): one patch with weight 1 at a centre."""
    uv = (np.asarray(xy, np.float64) + 0.5) / patch - 0.5   # patch coordinates: centre of patch c at c
    rows, cols, weights = track_truth._bilinear_setup(uv, grid_hw)
    return (rows * grid_hw[1] + cols).astype(np.int32), weights.astype(np.float32)


def correspondence_targets(seq, patch: int, *, tolerance: float = track_truth.DEFAULT_TOLERANCE
                           ) -> CorrespondenceTargets:
    """Targets of a clip with ``depths`` [S, H, W], ``extrinsics`` [S, 3, 4], ``intrinsics`` [S, 3, 3] (a
    ``scenes.Sequence`` or anything with those fields)."""
    depths = np.asarray(seq.depths)
    grid = patch_grid(depths.shape[1:], patch)
    # An even patch's centre lies between four pixels, where track_truth's nearest-pixel depth across a depth edge
    # is a tie that the float round trip of the projection breaks differently in each frame; a thousandth of a
    # pixel breaks it the same way everywhere.
    centres = patch_centres(grid, patch) + CENTRE_NUDGE
    pairs = frame_pairs(len(depths))
    xy, visible = [], []
    for t, s in pairs:
        # track_truth follows queries of its frame 0 (here t) into its other frames (here s).
        view = track_truth.SequenceCameras(depths=depths[[t, s]], extrinsics=np.asarray(seq.extrinsics)[[t, s]],
                               intrinsics=np.asarray(seq.intrinsics)[[t, s]])
        tracks = track_truth.ground_truth_tracks(view, centres, tolerance=tolerance)
        xy.append(tracks.tracks[1])
        visible.append(tracks.visible[1])
    p = len(centres)
    xy = np.asarray(xy, np.float32).reshape(len(pairs), p, 2)
    visible = np.asarray(visible, bool).reshape(len(pairs), p)
    index, weight = soft_patch_target(xy.reshape(-1, 2), grid, patch)
    weight = weight.reshape(len(pairs), p, 4) * visible[..., None]
    return CorrespondenceTargets(pairs=pairs, xy=xy, visible=visible, index=index.reshape(len(pairs), p, 4),
                                 weight=weight.astype(np.float32))


def rolled_copy(image_depth: np.ndarray, extrinsic: np.ndarray, intrinsic: np.ndarray, shift: int):
    """A two-frame clip's geometry (depths, extrinsics, intrinsics) where frame 1 is frame 0 rolled sideways by
    ``shift`` pixels (``np.roll``, positive: content moves right): the same camera with its principal point moved
    by ``shift``, so frame 1's pixel x sees frame 0's pixel x - shift; the columns that wrapped around have no
    such pixel in frame 0 and come out not visible."""
    moved = np.asarray(intrinsic, np.float64).copy()
    moved[0, 2] += shift
    return track_truth.SequenceCameras(depths=np.stack([image_depth, np.roll(image_depth, shift, axis=1)]),
                           extrinsics=np.stack([extrinsic, extrinsic]),
                           intrinsics=np.stack([np.asarray(intrinsic, np.float64), moved]))


def target_arrays(targets: CorrespondenceTargets) -> dict[str, np.ndarray]:
    """The arrays a train step takes: corr_index [K, P, 4], corr_weight [K, P, 4]."""
    return {"corr_index": targets.index, "corr_weight": targets.weight}


def target_shapes(frames: int, size: tuple[int, int], patch: int) -> dict[str, tuple[tuple[int, ...], object]]:
    """(shape, dtype) of :func:`target_arrays` for a clip of ``frames`` at ``size`` = (width, height)."""
    grid = patch_grid((size[1], size[0]), patch)
    shape = (len(frame_pairs(frames)), grid[0] * grid[1], 4)
    return {"corr_index": (shape, np.int32), "corr_weight": (shape, np.float32)}


def chosen_layers(cfg: ModelConfig, layers: Sequence[int] | None) -> tuple[int, ...]:
    """The global layers the loss supervises: ``layers`` (checked), or None for the middle one (depth // 2)."""
    chosen = (cfg.depth // 2,) if layers is None else tuple(int(i) for i in layers)
    if not chosen or any(not 0 <= i < cfg.depth for i in chosen) or len(set(chosen)) != len(chosen):
        raise ValueError(f"--corr-layers {list(chosen)}: distinct global layers in 0..{cfg.depth - 1} needed")
    return chosen


def chosen_heads(cfg: ModelConfig, heads: Sequence[int]) -> tuple[int, ...]:
    chosen = tuple(int(i) for i in heads)
    if not chosen or any(not 0 <= i < cfg.num_heads for i in chosen) or len(set(chosen)) != len(chosen):
        raise ValueError(f"--corr-heads {list(chosen)}: distinct heads in 0..{cfg.num_heads - 1} needed")
    return chosen


@dataclass(frozen=True)
class AttentionLoss:
    """The correspondence loss of a training run: its ``weight`` in the total, the global ``layers`` and
    ``heads`` it supervises (checked, see :func:`attention_loss`)."""

    weight: float
    layers: tuple[int, ...]
    heads: tuple[int, ...]


def attention_loss(cfg: ModelConfig, weight: float, layers: Sequence[int] | None = None,
                   heads: Sequence[int] | None = None) -> AttentionLoss:
    """The checked settings: a finite weight >= 0 (0: no loss), layers defaulting to the middle one, heads to
    all."""
    if not (np.isfinite(weight) and weight >= 0):
        raise ValueError(f"--corr-weight must be a finite number >= 0, got {weight}")
    return AttentionLoss(float(weight), chosen_layers(cfg, layers),
                         chosen_heads(cfg, range(cfg.num_heads) if heads is None else heads))


def attention_cross_entropy(logits: Float[Array, "b h m m"], index: Int[Array, "b k p 4"],
                            weight: Float[Array, "b k p 4"], frames: int, special: int,
                            heads: Sequence[int]) -> Float[Array, ""]:
    """Mean over visible (pair, query) points and ``heads`` of -sum_j weight_j log softmax_s(logits)[index_j],
    where softmax_s is over frame s's patch keys only; ``logits`` [b, heads, s*n, s*n] of a clip of ``frames``
    with n tokens per frame, the first ``special`` of them not patches."""
    b, h, m, _ = logits.shape
    n = m // frames
    pairs = frame_pairs(frames)
    x = logits.reshape(b, h, frames, n, frames, n)[:, np.asarray(heads)][:, :, :, special:, :, special:]
    x = x[:, :, pairs[:, 0], :, pairs[:, 1], :]          # [k, b, heads, p, p]: the pair axis moves to the front
    log_p = jax.nn.log_softmax(x, axis=-1)
    idx = jnp.moveaxis(index, 1, 0)[:, :, None]          # [k, b, 1, p, 4]
    picked = jnp.take_along_axis(log_p, jnp.broadcast_to(idx, (*log_p.shape[:-1], idx.shape[-1])), axis=-1)
    w = jnp.moveaxis(weight, 1, 0)[:, :, None]
    count = jnp.sum(weight) * len(heads)                 # each visible point's weights sum to 1
    return -jnp.sum(w * picked) / jnp.maximum(count, 1.0)


def attention_tap(index: Int[Array, "b k p 4"], weight: Float[Array, "b k p 4"], cfg: ModelConfig, frames: int,
                  layers: Sequence[int], heads: Sequence[int]):
    """An ``aggregator.AttentionTap``: :func:`attention_cross_entropy` in the chosen global ``layers`` (checked
    indices, see :func:`chosen_layers`), averaged over them; 0 in the others, whose loss is not computed."""
    selected = np.zeros(cfg.depth, bool)
    selected[list(layers)] = True
    selected = jnp.asarray(selected)

    def tap(logits, layer):
        loss = lambda x: attention_cross_entropy(x, index, weight, frames, cfg.num_special_tokens, heads)  # noqa: E731
        return jax.lax.cond(selected[layer], lambda x: loss(x) / len(layers),
                            lambda x: jnp.zeros((), jnp.float32), logits)

    return tap


def attention_offset_features(logits: Float[Array, "b h m m"], frames: int, special: int, heads: Sequence[int],
                              grid_hw: tuple[int, int]) -> Float[Array, "b 4"]:
    """Where frame 1's patch queries look in frame 0, as the circular mean of (key - query) patch offsets:
    [cos, sin] of 2 pi dx / columns and of 2 pi dy / rows, averaged over frame 1's patch queries, ``heads`` and the
    attention over frame 0's patch keys (softmax restricted to them). Circular, because a rolled copy's wrapped
    columns find their match k - columns away: on the torus every query agrees on the shift k, where a plain mean
    of the offsets cancels. One feature vector per clip of ``frames`` >= 2 frames; ``grid_hw`` the patch grid."""
    b, h, m, _ = logits.shape
    n = m // frames
    x = logits.reshape(b, h, frames, n, frames, n)[:, :, 1, special:, 0, special:][:, np.asarray(heads)]
    prob = jax.nn.softmax(x, axis=-1)                    # [b, heads, p (frame 1 queries), p (frame 0 keys)]
    rows, cols = np.meshgrid(np.arange(grid_hw[0]), np.arange(grid_hw[1]), indexing="ij")
    features = []
    for position, size in ((cols.ravel(), grid_hw[1]), (rows.ravel(), grid_hw[0])):
        phase = 2 * np.pi * (position[None, :] - position[:, None]) / size   # [query, key]
        for wave in (np.cos(phase), np.sin(phase)):
            features.append(jnp.einsum("bhqk,qk->b", prob, jnp.asarray(wave, prob.dtype)) / (len(heads) * x.shape[2]))
    return jnp.stack(features, -1)

"""StreamVGGT's training losses (upstream ``DistillLoss`` without its track term), in JAX.

Upstream trains StreamVGGT by distillation: the targets are a frozen VGGT teacher's outputs on the same views.
Here the targets are a scene generator's exact ground truth, brought to the scale a VGGT-style model predicts in
(:func:`normalise_targets`: world points, depth and camera translations divided by the mean distance of the
sequence's valid world points from the first camera). The terms, as upstream defines them:

* camera: Huber (delta 0.1, mean over entries) on the pose encoding's translation, quaternion and field of view,
  weighted 1, 1, 0.5; the prediction is the last refinement iteration.
* depth and point map (one definition, per frame, then averaged over frames): both maps are divided by their
  mean norm over valid pixels (per batch element), the prediction is fitted to the target by a closed-form
  least-squares scale and shift (over the whole batch, every pixel), and the loss is
  ``mean_valid(conf * |fitted - target|) + gradient term - alpha * mean_valid(log conf)`` with alpha 0.1; the
  gradient term is an L1 on finite differences for depth, and ``1 - cos`` between the four cross-product normals
  of the point maps at three scales for points.
* total: ``20 * camera + 20 * depth + 10 * points``.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

CAMERA_WEIGHTS = (1.0, 1.0, 0.5)  # translation, rotation, field of view
HUBER_DELTA = 0.1
CONF_ALPHA = 0.1
GRADIENT_SCALES = 3
TERM_WEIGHTS = {"camera": 20.0, "depth": 20.0, "points": 10.0}


def _norm(x, axis=-1, keepdims=False):
    """Euclidean norm with a zero (not NaN) gradient at the origin, as torch's norm backward."""
    return jnp.sqrt(jnp.maximum(jnp.sum(x * x, axis=axis, keepdims=keepdims), 1e-30))


def huber(pred, target, delta: float = HUBER_DELTA):
    err = jnp.abs(pred - target)
    return jnp.mean(jnp.where(err <= delta, 0.5 * err**2 / delta, err - 0.5 * delta))


def camera_loss(pred_enc: Float[Array, "... 9"], gt_enc: Float[Array, "... 9"]) -> Float[Array, ""]:
    wt, wr, wf = CAMERA_WEIGHTS
    return (wt * huber(pred_enc[..., :3], gt_enc[..., :3]) + wr * huber(pred_enc[..., 3:7], gt_enc[..., 3:7])
            + wf * huber(pred_enc[..., 7:], gt_enc[..., 7:]))


def _masked_mean(x, mask):
    mask = jnp.broadcast_to(mask, x.shape).astype(x.dtype)
    return jnp.sum(x * mask) / jnp.maximum(jnp.sum(mask), 1.0)


def normalise_by_mean_norm(maps: Float[Array, "b h w c"], valid: Bool[Array, "b h w"], eps: float = 1e-3):
    """Divide each batch element's map by the mean norm of its valid pixels (clamped to [eps, 1e3])."""
    norm = _norm(maps)
    mean = jnp.sum(norm * valid, axis=(1, 2)) / (jnp.sum(valid, axis=(1, 2)) + eps)
    mean = jnp.clip(mean, eps, 1e3)
    return maps / mean[:, None, None, None]


def fit_scale_shift(pred: Float[Array, "b h w c"], gt: Float[Array, "b h w c"]):
    """Least-squares scale and shift taking ``pred`` to ``gt`` over every pixel of the batch (no mask, as
    upstream): one scale and shift per channel for depth (c = 1), one scale and a per-channel shift for points."""
    p = pred.reshape(-1, pred.shape[-1])
    g = gt.reshape(-1, gt.shape[-1])
    pc, gc = p - p.mean(0), g - g.mean(0)
    if pred.shape[-1] == 1:
        scale = jnp.sum(pc * gc, 0) / jnp.maximum(jnp.sum(pc * pc, 0), 1e-6)
    else:
        scale = jnp.sum(pc * gc) / jnp.maximum(jnp.sum(pc * pc), 1e-6)
    return scale, g.mean(0) - scale * p.mean(0)


def image_gradient_loss(pred: Float[Array, "b h w 1"], gt: Float[Array, "b h w 1"], valid: Bool[Array, "b h w"]):
    """L1 between masked finite differences along x and y (both cropped to [h-1, w-1]); means over all
    entries, masked ones included, as upstream's ``F.l1_loss`` of masked products."""
    def diffs(x, axis):
        d = jnp.diff(x, axis=axis)
        return d[:, : x.shape[1] - 1, : x.shape[2] - 1]

    vx = (valid[:, :, 1:] & valid[:, :, :-1])[:, :-1, :, None]
    vy = (valid[:, 1:, :] & valid[:, :-1, :])[:, :, :-1, None]
    loss_x = jnp.mean(jnp.abs(diffs(pred, 2) * vx - diffs(gt, 2) * vx))
    loss_y = jnp.mean(jnp.abs(diffs(pred, 1) * vy - diffs(gt, 1) * vy))
    return (loss_x + loss_y) / 2


def point_map_normals(points: Float[Array, "b h w 3"], eps: float = 1e-6) -> Float[Array, "4 b h w 3"]:
    """Unit normals from the four neighbour pairs (up x left, left x down, down x right, right x up), with the
    map padded by zero points (so border normals use the origin as a neighbour, as upstream)."""
    padded = jnp.pad(points, ((0, 0), (1, 1), (1, 1), (0, 0)))
    centre = padded[:, 1:-1, 1:-1]
    up, down = padded[:, :-2, 1:-1] - centre, padded[:, 2:, 1:-1] - centre
    left, right = padded[:, 1:-1, :-2] - centre, padded[:, 1:-1, 2:] - centre
    normals = jnp.stack([jnp.cross(up, left), jnp.cross(left, down), jnp.cross(down, right), jnp.cross(right, up)])
    return normals / jnp.maximum(_norm(normals, keepdims=True), eps)


def _cosine(a, b, eps: float = 1e-8):
    na = jnp.maximum(_norm(a), eps)
    nb = jnp.maximum(_norm(b), eps)
    return jnp.sum(a * b, -1) / (na * nb)


def normal_loss_multi_scale(pred: Float[Array, "b h w 3"], gt: Float[Array, "b h w 3"]):
    """Mean over three strides (1, 2, 4) of ``1 - mean cos(normal_pred, normal_gt)`` over every pixel."""
    total = 0.0
    for s in range(GRADIENT_SCALES):
        step = 2**s
        total += 1.0 - jnp.mean(_cosine(point_map_normals(pred[:, ::step, ::step]),
                                        point_map_normals(gt[:, ::step, ::step])))
    return total / GRADIENT_SCALES


def dense_loss(pred: Float[Array, "b h w c"], gt: Float[Array, "b h w c"], conf: Float[Array, "b h w"],
               valid: Bool[Array, "b h w"], alpha: float = CONF_ALPHA, fit: bool = True) -> Float[Array, ""]:
    """Upstream ``DepthOrPmapLoss`` (training mode) for one frame: c = 1 is depth, c = 3 a point map.

    fit=False compares the prediction with the (already normalised) target as it is, the VGGT paper's
    regression, instead of normalising both and fitting a scale and shift first (see streamvggt_loss)."""
    if fit:
        gt_n = normalise_by_mean_norm(gt, valid)
        scale, shift = fit_scale_shift(normalise_by_mean_norm(pred, valid), gt_n)
        fitted = normalise_by_mean_norm(pred, valid) * scale + shift
    else:
        fitted, gt_n = pred, gt
    conf = jnp.maximum(conf, 1e-6)
    main = _masked_mean(conf[..., None] * jnp.abs(fitted - gt_n), valid[..., None])
    if pred.shape[-1] == 1:
        gradient = image_gradient_loss(fitted, gt_n, valid)
    else:
        gradient = normal_loss_multi_scale(fitted, gt_n)
    reg = -alpha * _masked_mean(jnp.log(conf), valid)
    return main + gradient + reg


def _per_frame_mean(pred, gt, conf, valid, fit=True):
    """dense_loss of each frame s (all batch elements together), averaged over frames; inputs [b, s, ...]."""
    terms = [dense_loss(pred[:, s], gt[:, s], conf[:, s], valid[:, s], fit=fit) for s in range(pred.shape[1])]
    return jnp.mean(jnp.stack(terms))


def scale_anchor_loss(pred: Float[Array, "b s h w c"], gt: Float[Array, "b s h w c"],
                      valid: Bool[Array, "b s h w"]) -> Float[Array, ""]:
    """Mean over frames of log(mean norm of pred / mean norm of gt)^2 over valid pixels: zero when each
    predicted map has its target's scale."""
    def mean_norm(x):
        return jnp.sum(_norm(x) * valid, axis=(2, 3)) / jnp.maximum(jnp.sum(valid, axis=(2, 3)), 1)

    ratio = mean_norm(pred) / jnp.maximum(mean_norm(gt), 1e-12)
    return jnp.mean(jnp.log(jnp.maximum(ratio, 1e-12)) ** 2)


def streamvggt_loss(pred: dict, target: dict, scale_anchor: float = 0.0, fit: bool = True,
                    camera_weight: float = TERM_WEIGHTS["camera"]) -> tuple[Float[Array, ""], dict]:
    """Total loss and its weighted terms.

    pred: the clip forward's outputs (depth [b, s, h, w], depth_conf, world_points [b, s, h, w, 3],
    world_points_conf, pose_enc [b, s, 9]); target: depth, world_points, pose_enc, valid [b, s, h, w] (bool),
    already normalised (:func:`normalise_targets`).

    scale_anchor: weight of :func:`scale_anchor_loss` on the predicted depth and points (0, upstream's loss,
    by default). Upstream fine-tunes from a teacher whose outputs already have the normalised scale; its dense
    terms divide the prediction by its own mean norm, so nothing holds the scale of a model trained from
    scratch, whose depth and point pre-activations then drift until ``exp`` overflows. The anchor pins the
    scale without changing the scale-invariant terms.

    fit: upstream's per-frame normalisation and closed-form scale and shift of the dense terms (default). The fit
    admits a negative scale, so a model trained from scratch may learn depth whose structure is inverted (it
    fits as well); fit=False regresses the normalised targets directly, as the VGGT paper's loss.

    camera_weight: the camera term's weight (upstream's 20 by default): a larger one gives the only cross-frame
    signal more of the shared layers' gradient (for the shipped small model, 50 and 100 did not make its poses
    depend on the images; README, Training).
    """
    valid = target["valid"]
    # Upstream falls back to every pixel when a frame has no valid pixel in the whole batch.
    valid = jnp.where(jnp.any(valid, axis=(0, 2, 3), keepdims=True), valid, True)
    terms = {
        "camera": camera_loss(pred["pose_enc"], target["pose_enc"]),
        "depth": _per_frame_mean(pred["depth"][..., None], target["depth"][..., None], pred["depth_conf"], valid,
                                 fit),
        "points": _per_frame_mean(pred["world_points"], target["world_points"], pred["world_points_conf"], valid,
                                  fit),
    }
    weights = {**TERM_WEIGHTS, "camera": camera_weight}
    weighted = {name: weights[name] * value for name, value in terms.items()}
    if scale_anchor:
        weighted["scale"] = scale_anchor * (
            scale_anchor_loss(pred["depth"][..., None], target["depth"][..., None], valid)
            + scale_anchor_loss(pred["world_points"], target["world_points"], valid))
    return sum(weighted.values()), weighted


def normalise_targets(depth, world_points, pose_enc, valid):
    """Ground truth in the model's scale: depth, world points and translations over the mean distance of the
    sequence's valid world points from the origin (the first camera), per batch element; inputs [b, s, ...]."""
    norm = jnp.linalg.norm(world_points, axis=-1)
    scale = jnp.sum(norm * valid, axis=(1, 2, 3)) / jnp.maximum(jnp.sum(valid, axis=(1, 2, 3)), 1)
    scale = jnp.maximum(scale, 1e-6)
    pose_enc = jnp.concatenate([pose_enc[..., :3] / scale[:, None, None], pose_enc[..., 3:]], -1)
    return dict(depth=depth / scale[:, None, None, None], world_points=world_points / scale[:, None, None, None, None],
                pose_enc=pose_enc, valid=valid)

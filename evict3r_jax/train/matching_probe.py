"""Can a preset learn to compare two frames? The easiest relative-pose task, trained from random weights.

    python -m evict3r_jax.train.matching_probe --preset small_dino --steps 3000 --batch 8 --lr 3e-4

Each example is a clip of two frames: frame 0 is the first frame of a fresh generated scene, frame 1 the same image
rolled sideways by k whole patches (k uniform in -shift..shift), so every patch of frame 1 has an exact copy in
frame 0 at a known offset. The camera target of frame 1 is a turn about the camera's vertical axis of
k x ``--degrees`` (frame 0 the identity; translation zero; the field of view frame 0's). Only the camera loss is
trained. A model that compares the two frames drives the held-out rotation loss towards 0; one that ignores the
images cannot beat the best constant prediction, which the probe prints beside it (``constant``), measured on the
same held-out pairs. ``image_dependence`` is how far frame 1's predicted rotation moves when frame 1 is replaced by
frame 0 (the no-turn answer).

Why it exists: the shipped ``small`` model never learned poses (README, Training), and this task separates "cannot
find cross-frame correspondences" from everything realistic rendering adds (sub-patch motion, parallax, light).
Training seeds and held-out seeds are disjoint; the batch of step i depends only on i. Prints JSON lines.

``--corr-weight W`` adds the correspondence loss on the global attention (``train.correspondence``: the rolled
copy's exact matches); ``--readout`` trains, beside the model, a relative-position read-out of frame 1's rotation
from where its patches attend in frame 0, which tells "the attention holds the turn" from "the camera head reads it"
(docs/training.md has the numbers).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jaxtyping import Array, Float

from evict3r_jax import config, geometry, model, scenes
from evict3r_jax.train import correspondence, losses
from evict3r_jax.train.cli import ints, pair

TRAIN_SEEDS = 7_000_000     # scene seeds of training pairs: this + step * batch + index
HELD_OUT_SEEDS = 3_000_000  # of held-out pairs: this + k * batch + index, below every training seed


def rolled_pair(seed: int, shift: int, size: tuple[int, int], patch: int, degrees: float):
    """(images [2, h, w, 3], pose_enc [2, 9]) of one example: a scene's first frame and its copy rolled by
    ``shift`` patches (positive: content moves right), with frame 1's target a turn of shift x degrees."""
    images, pose_enc, _ = rolled_pair_with_correspondence(seed, shift, size, patch, degrees)
    return images, pose_enc


def rolled_pair_with_correspondence(seed: int, shift: int, size: tuple[int, int], patch: int, degrees: float):
    """``rolled_pair`` and the pair's correspondence targets (``correspondence.target_arrays``: frame 1's patch x
    is frame 0's patch x - shift; the wrapped-around columns have none)."""
    seq = scenes.random_sequence(seed, 1, size)
    image = seq.images[0]
    images = np.stack([image, np.roll(image, shift * patch, axis=1)])
    angle = np.deg2rad(shift * degrees)
    turn = np.array([[np.cos(angle), 0.0, np.sin(angle)], [0.0, 1.0, 0.0], [-np.sin(angle), 0.0, np.cos(angle)]])
    extrinsics = np.zeros((2, 3, 4))
    extrinsics[0, :, :3] = np.eye(3)
    extrinsics[1, :, :3] = turn
    intrinsics = np.repeat(seq.intrinsics[:1].astype(np.float64), 2, axis=0)
    pose_enc = geometry.extri_intri_to_pose_encoding(extrinsics, intrinsics, image.shape[:2])
    view = correspondence.rolled_copy(seq.depths[0], np.eye(4)[:3], seq.intrinsics[0], shift * patch)
    targets = correspondence.target_arrays(correspondence.correspondence_targets(view, patch))
    return images.astype(np.float32), pose_enc.astype(np.float32), targets


def probe_batch(step: int, batch: int, size, patch: int, max_shift: int, degrees: float, held_out: bool = False,
                with_correspondence: bool = False):
    """Images [b, 2, h, w, 3] and targets [b, 2, 9] of one step (or of held-out batch ``step``); with
    ``with_correspondence`` also {corr_index, corr_weight} [b, 1, P, 4]."""
    base = HELD_OUT_SEEDS if held_out else TRAIN_SEEDS
    rng = np.random.default_rng([base, step])
    shifts = rng.integers(-max_shift, max_shift + 1, batch)
    pairs = [rolled_pair_with_correspondence(base + step * batch + i, int(k), size, patch, degrees)
             for i, k in enumerate(shifts)]
    images, targets = np.stack([p[0] for p in pairs]), np.stack([p[1] for p in pairs])
    if not with_correspondence:
        return images, targets
    return images, targets, {key: np.stack([p[2][key] for p in pairs]) for key in pairs[0][2]}


def rotation_loss(pred: Float[Array, "b 2 9"], target: Float[Array, "b 2 9"]) -> Float[Array, ""]:
    """The camera loss's rotation term on frame 1 (frame 0 is the identity by construction)."""
    return losses.huber(pred[:, 1:, 3:7], target[:, 1:, 3:7])


def readout_init(seed: int, hidden: int = 32) -> dict:
    """The relative-position read-out's parameters: a one-hidden-layer MLP from the four offset features
    (``correspondence.attention_offset_features``) to frame 1's rotation quaternion; its output starts at 0."""
    w1 = np.random.default_rng([seed, 1]).normal(0.0, 1.0, (4, hidden)).astype(np.float32)
    return {"w1": jnp.asarray(w1), "b1": jnp.zeros(hidden), "w2": jnp.zeros((hidden, 4)), "b2": jnp.zeros(4)}


def readout_rotation(r: dict, features: Float[Array, "b 4"]) -> Float[Array, "b 4"]:
    return jax.nn.gelu(features @ r["w1"] + r["b1"]) @ r["w2"] + r["b2"]


def readout_tap(r: dict, target: Float[Array, "b 2 9"], cfg, layer: int, heads: Sequence[int], grid_hw):
    """An ``aggregator.AttentionTap``: in global ``layer``, the rotation loss of the read-out of frame 1's
    attention offsets over frame 0 (frame 1's rotation predicted from where its patches look); 0 elsewhere."""
    def loss(logits):
        features = correspondence.attention_offset_features(logits, 2, cfg.num_special_tokens, heads, grid_hw)
        return losses.huber(readout_rotation(r, features), target[:, 1, 3:7])

    return lambda logits, l: jax.lax.cond(l == layer, loss, lambda x: jnp.zeros((), jnp.float32), logits)


def run(preset: str, steps: int, batch: int, lr: float, size: tuple[int, int], max_shift: int, degrees: float,
        held_out_batches: int, every: int, seed: int = 0, out=None, corr_weight: float = 0.0,
        corr_layers: Sequence[int] | None = None, corr_heads: Sequence[int] | None = None,
        readout: bool = False) -> list[dict]:
    """Train ``preset`` from random weights on the probe's task; one record (also printed to ``out``, default
    stdout) at the start and every ``every`` steps. ``corr_weight`` > 0 adds the correspondence loss on the
    global attention (``train.correspondence``) in ``corr_layers`` (default the middle one) and ``corr_heads``
    (default all); the records then carry its held-out value (``held_out_correspondence``) whatever the weight.
    ``readout`` adds the relative-position read-out (:func:`readout_tap`, in the first of ``corr_layers``, over
    ``corr_heads``) and its rotation loss to the trained loss; the records carry ``held_out_readout_rotation``."""
    out = sys.stdout if out is None else out
    cfg = config.preset(preset)
    patch = cfg.patch_size
    if size[0] % patch or size[1] % patch:
        raise ValueError(f"--size must be a multiple of the patch size {patch}, got {size[0]}x{size[1]}")
    if not 1 <= max_shift < size[0] // patch:
        raise ValueError(f"--shift must be between 1 and {size[0] // patch - 1} patches at width {size[0]}")
    settings = correspondence.attention_loss(cfg, corr_weight, corr_layers, corr_heads)   # checked
    layers, heads = settings.layers, settings.heads
    grid_hw = (size[1] // patch, size[0] // patch)
    params = (jax.tree_util.tree_map(jnp.asarray, model.init_params(cfg, seed=seed)), readout_init(seed))
    optimizer = optax.chain(optax.clip_by_global_norm(1.0), optax.adamw(lr, b1=0.9, b2=0.95, weight_decay=0.0))
    opt_state = optimizer.init(params)
    forward = jax.jit(lambda p, x: model.forward(p[0], x, cfg=cfg)["pose_enc"])

    def corr_tap(corr):
        return correspondence.attention_tap(corr["corr_index"], corr["corr_weight"], cfg, 2, layers, heads)

    def tapped(p, images, tap):
        return model.clip_forward(p[0], images, cfg=cfg, attention_tap=tap)

    def loss(p, images, target, corr):
        taps = ([(corr_weight, corr_tap(corr))] if corr_weight > 0 else []) + (
            [(1.0, readout_tap(p[1], target, cfg, layers[0], heads, grid_hw))] if readout else [])
        if not taps:  # the camera loss alone: no tap in the trained forward
            return losses.camera_loss(model.clip_forward(p[0], images, cfg=cfg)["pose_enc"], target)
        out = tapped(p, images, lambda logits, l: sum(w * tap(logits, l) for w, tap in taps))
        return losses.camera_loss(out["pose_enc"], target) + out["attention_tap"]

    @jax.jit
    def train_step(p, state, images, target, corr):
        value, grads = jax.value_and_grad(loss)(p, images, target, corr)
        updates, state = optimizer.update(grads, state, p)
        return optax.apply_updates(p, updates), state, value

    held_corr = jax.jit(lambda p, images, corr: tapped(p, images, corr_tap(corr))["attention_tap"])
    held_readout = jax.jit(lambda p, images, target: tapped(
        p, images, readout_tap(p[1], target, cfg, layers[0], heads, grid_hw))["attention_tap"])
    held = [probe_batch(k, batch, size, patch, max_shift, degrees, held_out=True, with_correspondence=True)
            for k in range(held_out_batches)]
    targets = np.concatenate([t for _, t, _ in held])
    best_constant = np.median(targets[:, 1:, 3:7], axis=0, keepdims=True)   # the L1-optimal constant, near Huber's
    constant = float(losses.huber(jnp.broadcast_to(best_constant, targets[:, 1:, 3:7].shape), targets[:, 1:, 3:7]))

    def measure(step: int, train_loss: float | None, seconds: float) -> dict:
        rot = np.mean([float(rotation_loss(forward(params, x), t)) for x, t, _ in held])
        corr = np.mean([float(held_corr(params, x, c)) for x, _, c in held])
        images = jnp.asarray(held[0][0])
        still = images.at[:, 1].set(images[:, 0])
        moved = float(jnp.abs(forward(params, images)[:, 1, 3:7] - forward(params, still)[:, 1, 3:7]).mean())
        record = dict(step=step, train_loss=train_loss, held_out_rotation=float(rot), constant=constant,
                      image_dependence=moved, held_out_correspondence=float(corr), corr_weight=corr_weight)
        if readout:
            record["held_out_readout_rotation"] = float(np.mean([float(held_readout(params, x, t))
                                                                 for x, t, _ in held]))
        record["seconds"] = round(seconds, 1)
        print(json.dumps(record), file=out, flush=True)
        return record

    start = time.perf_counter()
    records = [measure(0, None, 0.0)]
    for step in range(steps):
        images, target, corr = probe_batch(step, batch, size, patch, max_shift, degrees, with_correspondence=True)
        params, opt_state, value = train_step(params, opt_state, images, target, corr)
        if (step + 1) % every == 0 or step + 1 == steps:
            records.append(measure(step + 1, float(value), time.perf_counter() - start))
    return records


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m evict3r_jax.train.matching_probe", description=__doc__.split("\n")[0])
    ap.add_argument("--preset", default="small_dino", help="model preset, from random weights (small_dino)")
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--lr", type=float, default=3e-4, help="AdamW learning rate, constant (3e-4)")
    ap.add_argument("--size", type=pair(int), default=(112, 84), help="W,H, multiples of the patch size (112,84)")
    ap.add_argument("--shift", type=int, default=3, help="largest roll in patches (3)")
    ap.add_argument("--degrees", type=float, default=8.0, help="target turn per patch of roll (8)")
    ap.add_argument("--held-out", type=int, default=8, help="held-out batches (8)")
    ap.add_argument("--every", type=int, default=250, help="measure every N steps (250)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the random weights (0)")
    ap.add_argument("--corr-weight", type=float, default=0.0, help="weight of the correspondence loss on the "
                    "global attention (train.correspondence; default 0: camera loss only)")
    ap.add_argument("--corr-layers", type=ints, default=None, help="global layers it supervises, comma-separated "
                    "(default the middle one)")
    ap.add_argument("--corr-heads", type=ints, default=None, help="heads it supervises (default all)")
    ap.add_argument("--readout", action="store_true", help="also train a relative-position read-out: frame 1's "
                    "rotation from where its patches attend in frame 0 (first --corr-layers layer, --corr-heads)")
    a = ap.parse_args(argv)
    if a.steps < 1 or a.batch < 1 or a.held_out < 1 or a.every < 1:
        ap.error("--steps, --batch, --held-out and --every must be positive")
    try:
        run(a.preset, a.steps, a.batch, a.lr, a.size, a.shift, a.degrees, a.held_out, a.every, a.seed,
            corr_weight=a.corr_weight, corr_layers=a.corr_layers, corr_heads=a.corr_heads,
            readout=a.readout)
    except ValueError as error:
        ap.error(str(error))
    return 0


if __name__ == "__main__":
    sys.exit(main())

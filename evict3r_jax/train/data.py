"""Training and held-out batches from the scene generator (numpy, deterministic in the step).

Seeds below :data:`TRAIN_SEED_BASE` are held out: training never draws them, so ``held_out_sequence(k)`` for
small k is a scene no training step has seen.
"""

from __future__ import annotations

import numpy as np

from evict3r_jax import geometry, scenes
from evict3r_jax.train import correspondence

TRAIN_SEED_BASE = 1_000_000
SEEDS_PER_RUN = 10_000_000


def training_seed(run_seed: int, step: int, index: int, batch: int) -> int:
    return TRAIN_SEED_BASE + run_seed * SEEDS_PER_RUN + step * batch + index


def sequence_arrays(seq) -> dict[str, np.ndarray]:
    """The arrays a train step takes, for one sequence: images, depth, world_points, valid, pose_enc [s, 9]."""
    h, w = seq.depths.shape[1:]
    pose_enc = geometry.extri_intri_to_pose_encoding(seq.extrinsics.astype(np.float64),
                                                     seq.intrinsics.astype(np.float64), (h, w))
    return dict(images=seq.images, depth=seq.depths, world_points=seq.world_points, valid=seq.valid,
                pose_enc=pose_enc.astype(np.float32))


def clip_rng(seed: int) -> np.random.Generator:
    """The generator of a training clip's own draws (its span first), from the clip's seed."""
    return np.random.default_rng([seed, 11])


def clip_span(rng: np.random.Generator, span: tuple[float, float] | None) -> float | None:
    """The part of the camera path a training clip covers: drawn log-uniformly from ``span`` = (min, max) (short
    spans: slow motion, long: fast), or None (nothing drawn) for the generator's own draw (0.2 to 0.6)."""
    if span is None:
        return None
    low, high = span
    return float(np.exp(rng.uniform(np.log(low), np.log(high))))


def training_batch(run_seed: int, step: int, batch: int, frames: int, size: tuple[int, int],
                   span: tuple[float, float] | None = None, patch: int | None = None) -> dict[str, np.ndarray]:
    """Batch of ``batch`` random sequences of ``frames`` frames at ``size`` = (width, height) for one step; with
    ``patch``, also each clip's correspondence targets (``correspondence.target_arrays``) at that patch size."""
    seeds = [training_seed(run_seed, step, i, batch) for i in range(batch)]
    sequences = [scenes.random_sequence(seed, frames, size, span=clip_span(clip_rng(seed), span)) for seed in seeds]
    items = [sequence_arrays(seq) for seq in sequences]
    if patch is not None:
        for item, seq in zip(items, sequences):
            item.update(correspondence.target_arrays(correspondence.correspondence_targets(seq, patch)))
    return {key: np.stack([item[key] for item in items]) for key in items[0]}


def held_out_sequence(index: int, frames: int, size: tuple[int, int], span: float | None = None):
    if not 0 <= index < TRAIN_SEED_BASE:
        raise ValueError(f"held-out indices are 0..{TRAIN_SEED_BASE - 1}")
    return scenes.random_sequence(index, frames, size, span=span)

"""Accuracy of a model on sequences with ground truth: the example room and held-out generated scenes.

    python -m evict3r_jax.train.evaluate --params runs/small/final.npz --preset small --size 112,84

Per sequence, from the clip forward (frame-causal, equal to streaming): depth Abs Rel and delta < 1.25 after one
L1-optimal scale for the whole sequence (the video-depth protocol, ``eval.depth_metrics``), and ATE after a
Sim(3) alignment of the camera centres (``eval.pose_metrics``), also as a percentage of the ground-truth path
length (for paths that move; a pan has none).
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Sequence

import jax
import numpy as np

from evict3r_jax import config, example, geometry, model
from evict3r_jax.eval import depth_metrics, pose_metrics
from evict3r_jax.train import data


def path_length(extrinsics: np.ndarray) -> float:
    centres = geometry.camera_to_world(np.asarray(extrinsics, np.float64))[:, :3, 3]
    return float(np.linalg.norm(np.diff(centres, axis=0), axis=-1).sum())


def sequence_metrics(pred_depth: np.ndarray, pred_extrinsic: np.ndarray, gt_depth: np.ndarray,
                     gt_extrinsic: np.ndarray) -> dict[str, float]:
    """abs_rel, delta_1.25, ate, path_length and ate_pct_path of one sequence (arrays [s, h, w], [s, 3, 4])."""
    mask = np.isfinite(gt_depth) & (gt_depth > 0)
    pred, gt = np.asarray(pred_depth, np.float64)[mask], np.asarray(gt_depth, np.float64)[mask]
    scale = depth_metrics.l1_scale(pred, gt)
    depth = depth_metrics.depth_metrics(scale * pred, gt)
    est = geometry.camera_to_world(np.asarray(pred_extrinsic, np.float64))
    ref = geometry.camera_to_world(np.asarray(gt_extrinsic, np.float64))
    length = path_length(gt_extrinsic)
    try:
        ate = pose_metrics.evaluate_trajectory(est, ref)["ate"]
    except pose_metrics.DegenerateAlignmentError:
        ate = float("nan")
    return {"abs_rel": depth["abs_rel"], "delta_1.25": depth["delta_1.25"], "ate": ate, "path_length": length,
            "ate_pct_path": 100 * ate / length if length > 1e-6 else float("nan")}


def predict(params, cfg, images: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    out = model.forward(params, jax.numpy.asarray(images[None]), cfg=cfg)
    return np.asarray(out["depth"][0]), np.asarray(out["extrinsic"][0])


def evaluate_example(params, cfg, size=(112, 84), n_frames: int = 16) -> dict[str, float]:
    seq = example.make_example(n_frames, size)
    return sequence_metrics(*predict(params, cfg, seq.images), seq.depths, seq.extrinsics)


def evaluate_held_out(params, cfg, size=(112, 84), n_frames: int = 16, count: int = 8,
                      span: float | None = 0.4) -> dict:
    """Metrics on held-out seeds 0..count-1 (no training step draws them): per sequence and the mean."""
    rows = []
    for index in range(count):
        seq = data.held_out_sequence(index, n_frames, size, span=span)
        rows.append({"seed": index, "path": seq.path,
                     **sequence_metrics(*predict(params, cfg, seq.images), seq.depths, seq.extrinsics)})
    keys = ("abs_rel", "delta_1.25", "ate", "ate_pct_path")
    mean = {k: float(np.nanmean([r[k] for r in rows])) for k in keys}
    return {"sequences": rows, "mean": mean}


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m evict3r_jax.train.evaluate", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--params", default=None, help=".npz params (default: the shipped weights; 'random' for random)")
    p.add_argument("--preset", default="small")
    p.add_argument("--size", default="112,84")
    p.add_argument("--frames", type=int, default=16)
    p.add_argument("--count", type=int, default=8, help="held-out sequences")
    p.add_argument("--seed", type=int, default=0, help="random-weight seed")
    args = p.parse_args(argv)
    from evict3r_jax import pretrained

    size = tuple(int(v) for v in args.size.split(","))
    cfg = config.preset(args.preset)
    if args.params is None:
        cfg, params = pretrained.load_pretrained()
    elif args.params == "random":
        params = model.init_params(cfg, seed=args.seed)
    else:
        params = pretrained.load_params(args.params, cfg)
    result = {"example": evaluate_example(params, cfg, size, args.frames),
              "held_out": evaluate_held_out(params, cfg, size, args.frames, args.count)}
    json.dump(result, sys.stdout, indent=1)
    print()
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Track quality on held-out generated sequences: pixel error over visible points and visibility accuracy, for the
clip forward, the two streaming modes and the zero-motion baseline.

    python -m evict3r_jax.train.track_eval --weights small_scenes_track --sequences 8 --frames 32 \\
        --out evict3r_jax/weights/small_scenes_track/track_eval.json

Each held-out sequence (``data.held_out_sequence(k)``, k = 0..sequences-1: seeds no training step draws) is
rendered at the weights' size with an ``grid`` x ``grid`` grid of query points on frame 0 and its ground-truth
tracks (``track_truth``). Methods:

* ``clip``: ``model.forward(params, images, query_points)`` over all frames at once (upstream ``TrackHead`` on the
  whole clip, tracks initialised at the query);
* ``stream_upstream``: ``track_stream`` mode "upstream" (upstream ``inference()``: the track stays the query);
* ``stream_query``: ``track_stream`` mode "query" (each frame against the query frame's kept context, initialised
  at the last track);
* ``zero_motion``: the track is the query point on every frame, every point visible.

Metrics over frames 1.. (frame 0 is the query for every method): ``median_px`` and ``mean_px`` of the Euclidean
error over ground-truth-visible points, ``within_{1,2,4,8}px`` (the share of those within that distance) and
``delta_avg`` (their mean, TAP-Vid's position accuracy at these thresholds), ``vis_acc`` (``track_vis >= 0.5``
against the ground-truth visibility over every point), ``visible_share`` (how many are visible). Pooled over all
sequences' points and frames (``all``) and per sequence.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from evict3r_jax import model, pretrained, stream, track_stream, track_truth
from evict3r_jax.train import data

METHODS = ("clip", "stream_upstream", "stream_query", "zero_motion")
THRESHOLDS = (1, 2, 4, 8)
VISIBLE = 0.5


def clip_tracks(params, cfg, images: np.ndarray, queries: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(tracks [S, Q, 2], vis [S, Q]) of the clip forward over all frames."""
    out = model.forward(params, jnp.asarray(images)[None], jnp.asarray(queries)[None], cfg=cfg)
    return np.asarray(out["track"][0]), np.asarray(out["track_vis"][0])


_STREAM_STEPS: dict = {}


def stream_tracks(params, cfg, images: np.ndarray, queries: np.ndarray, mode: str):
    """(tracks [S, Q, 2], vis [S, Q]) of the streaming model (full cache) and ``track_stream`` in ``mode``."""
    s, h, w, _ = images.shape
    key = (cfg, (h, w), mode)
    if key not in _STREAM_STEPS:
        _STREAM_STEPS[key] = (stream.make_step(cfg, collect=cfg.collected_layers),
                              track_stream.make_step(cfg, (h, w), mode=mode))
    step, track_step = _STREAM_STEPS[key]
    state = stream.init_state(cfg, (h, w), capacity_frames=s)
    tstate = track_stream.init_state(cfg, (h, w), num_slots=len(queries))
    tracks, vis = [], []
    for t in range(s):
        out, state = step(params, state, jnp.asarray(images[t]))
        pts, add, drop = track_stream.queries(len(queries), queries if t == 0 else None)
        tout, tstate = track_step(params, tstate, out["layers"], pts, add, drop)
        tracks.append(np.asarray(tout["track"]))
        vis.append(np.asarray(tout["track_vis"]))
    return np.stack(tracks), np.stack(vis)


def predictions(params, cfg, images: np.ndarray, queries: np.ndarray, methods=METHODS) -> dict:
    """{method: (tracks [S, Q, 2], vis [S, Q])}."""
    s = len(images)
    out = {}
    for method in methods:
        if method == "clip":
            out[method] = clip_tracks(params, cfg, images, queries)
        elif method == "stream_upstream":
            out[method] = stream_tracks(params, cfg, images, queries, "upstream")
        elif method == "stream_query":
            out[method] = stream_tracks(params, cfg, images, queries, "query")
        elif method == "zero_motion":
            out[method] = (np.broadcast_to(queries, (s, *queries.shape)).copy(), np.ones((s, len(queries))))
        else:
            raise ValueError(f"unknown method {method!r}; choose from {METHODS}")
    return out


def errors(tracks, vis, truth: track_truth.Tracks) -> tuple[np.ndarray, np.ndarray]:
    """(Euclidean errors of the ground-truth-visible points of frames 1.. [n], visibility hits [m] of every point
    of frames 1..)."""
    visible = truth.visible[1:]
    err = np.linalg.norm(np.asarray(tracks, np.float64)[1:] - truth.tracks[1:], axis=-1)
    hits = (np.asarray(vis)[1:] >= VISIBLE) == visible
    return err[visible], hits.ravel()


def summarise(err: np.ndarray, hits: np.ndarray) -> dict:
    within = {f"within_{t}px": float(np.mean(err < t)) if len(err) else float("nan") for t in THRESHOLDS}
    return {"median_px": float(np.median(err)) if len(err) else float("nan"),
            "mean_px": float(np.mean(err)) if len(err) else float("nan"),
            **within, "delta_avg": float(np.mean(list(within.values()))),
            "vis_acc": float(np.mean(hits)), "visible_points": int(len(err)),
            "visible_share": float(len(err) / max(len(hits), 1))}


def evaluate(params, cfg, size: tuple[int, int], sequences: int = 8, frames: int = 32, grid: int = 8,
             methods=METHODS, first: int = 0) -> dict:
    """Metrics per method, pooled (``all``) and per held-out sequence ``first .. first + sequences - 1``."""
    width, height = size
    queries = track_truth.grid_queries((height, width), grid)
    pooled = {m: ([], []) for m in methods}
    per_sequence = []
    for index in range(first, first + sequences):
        seq = data.held_out_sequence(index, frames, (width, height))
        truth = track_truth.ground_truth_tracks(seq, queries)
        preds = predictions(params, cfg, seq.images, queries, methods)
        entry = {"seed": index, "path": seq.path,
                 "mean_motion_px": float(np.linalg.norm(truth.tracks[1:] - truth.tracks[0], axis=-1)[
                     truth.visible[1:]].mean())}
        for method, (tracks, vis) in preds.items():
            err, hits = errors(tracks, vis, truth)
            pooled[method][0].append(err)
            pooled[method][1].append(hits)
            entry[method] = summarise(err, hits)
        per_sequence.append(entry)
    total = {m: summarise(np.concatenate(e), np.concatenate(h)) for m, (e, h) in pooled.items()}
    return {"sequences": sequences, "frames": frames, "size": [width, height], "queries": grid * grid,
            "query_grid": grid, "held_out_seeds": list(range(first, first + sequences)), "all": total,
            "per_sequence": per_sequence}


def table(result: dict) -> str:
    """The pooled numbers as a markdown table."""
    names = {"clip": "clip forward (all frames at once)", "stream_upstream": "streaming, mode upstream",
             "stream_query": "streaming, mode query", "zero_motion": "zero motion (track = query, all visible)"}
    lines = ["| method | median px | mean px | <1 px | <2 px | <4 px | <8 px | visibility acc. |",
             "|---|---|---|---|---|---|---|---|"]
    for method, m in result["all"].items():
        lines.append(f"| {names.get(method, method)} | {m['median_px']:.2f} | {m['mean_px']:.2f} | "
                     + " | ".join(f"{100 * m[f'within_{t}px']:.0f}%" for t in THRESHOLDS)
                     + f" | {100 * m['vis_acc']:.1f}% |")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m evict3r_jax.train.track_eval", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--weights", default="small_scenes_track", help="shipped weights with a track head")
    p.add_argument("--run", type=Path, default=None, help="a track_train run directory instead of --weights")
    p.add_argument("--sequences", type=int, default=8)
    p.add_argument("--frames", type=int, default=32)
    p.add_argument("--grid", type=int, default=8, help="query points: a GRID x GRID grid on frame 0")
    p.add_argument("--methods", default=",".join(METHODS))
    p.add_argument("--out", type=Path, default=None, help="write the JSON here")
    args = p.parse_args(argv)
    if args.run is not None:
        from evict3r_jax.train import track_train

        cfg, params, step = track_train.trained_params(args.run)
        size, source = track_train.options_of(args.run).size, f"run {args.run} step {step}"
    else:
        cfg, params = pretrained.load_pretrained(args.weights)
        size, source = pretrained.image_size(args.weights), f"shipped weights {args.weights}"
    params = jax.tree_util.tree_map(jnp.asarray, params)
    t0 = time.perf_counter()
    result = evaluate(params, cfg, tuple(size), args.sequences, args.frames, args.grid,
                      tuple(m for m in args.methods.split(",") if m))
    result = {"weights": source, **result, "seconds": round(time.perf_counter() - t0, 1)}
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=1))
    print(table(result))
    print(json.dumps(result["all"], indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

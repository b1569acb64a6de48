"""Train the track head alone on generated scenes, the rest of the model frozen (the shipped weights).

    python -m evict3r_jax.train.track_train --out runs/small_track --steps 1300 --frames 8 --queries 48 --time-limit 2350
    python -m evict3r_jax.train.track_train --out runs/small_track --export small_scenes_track   # ship it

Every step draws ``batch`` random training sequences (``scenes.random_sequence``, seeds from
``data.training_seed``, never a held-out one) of ``frames`` frames, ``queries`` query pixels uniform on frame 0
and their ground-truth tracks (``track_truth``). The frozen aggregator runs forward only; the loss is on the track
head's clip forward (upstream ``TrackHead``, query frame 0, tracks initialised at the query):

* track: over the refinement iterations i = 0..n-1 weighted ``gamma^(n-1-i)`` (normalised to sum 1), the mean
  over visible points of frames 1.. of the L1 distance |dx| + |dy| in pixels (VGGT's and CoTracker's sequence
  loss; the coordinates are detached between iterations, as upstream's tracker does);
* visibility: binary cross-entropy of ``track_vis`` against the ground-truth visibility, every frame and point;
* confidence: binary cross-entropy of ``track_conf`` against "visible and within ``conf_pixels`` of the truth"
  (CoTracker3's confidence target).

total = track + vis_weight * visibility + conf_weight * confidence, on the clip forward and (weight ``pair_weight``)
on the pairs [frame 0, frame t] of the same clip, each started at the truth of frame t - 1 plus N(0, ``pair_noise``)
pixels: what the streaming tracker's mode "query" runs (``track_stream``).

Upstream's distillation (src/train.py, ``DistillLoss`` and ``TrackLoss`` in src/dust3r/losses.py) has a track term:
64 query points drawn from frame 0's valid mask, the student's last-iteration track against the VGGT teacher's by
the L2 pixel distance, plus ``BCEWithLogits`` of the student's visibility (already a sigmoid) against the teacher's,
both weighted by the student's predicted track confidence, with no regulariser, at weight 0.05 * 10. Here the
targets are exact ground truth instead of a teacher; the position term is the VGGT paper's (L1 over every
refinement iteration), visibility a BCE on the predicted probability, and the confidence gets its own target rather
than weighting the loss (without a regulariser that weighting lets the confidence fall to zero).

Only the track head's parameters and their AdamW state are trained and checkpointed (orbax, every
``checkpoint_every`` steps and at the end); the batch of step i depends only on (seed, i), so a run stopped by
``--time-limit`` or ``--stop-at`` and started again with the same command goes on where it stopped.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import logging
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax
import orbax.checkpoint as ocp

from evict3r_jax import aggregator, config, model, pretrained, scenes, track_truth
from evict3r_jax.heads import track
from evict3r_jax.train import data, trainer
from evict3r_jax.train.cli import pair

logger = logging.getLogger(__name__)

TRACK_PREFIX = "track_head"


@dataclass(frozen=True)
class TrackTrainOptions:
    """One track-head training run.

    Attributes:
      preset: a preset with a track head; base: where the other parameters come from: shipped weights by name
        (``evict3r_jax/weights/<name>``), an .npz of a preset without (or with) the track head, or None for random
        (tests); seed: the track head's init and the data.
      steps, batch, frames, queries, size: schedule and batch shape (size = (width, height)); span: the range the
        part of the camera path a clip covers is drawn from, log-uniformly (short spans: slow motion, long: fast).
      lr, min_lr_ratio, warmup, weight_decay, b1, b2, clip_norm: AdamW (decay on kernels only), linear warmup,
        cosine decay, global-norm clipping, as the main trainer.
      gamma, vis_weight, conf_weight, conf_pixels: the loss (module docstring).
      pair_weight, pair_noise: weight of the same loss on the pairs [frame 0, frame t] started at the truth of
        frame t - 1 plus N(0, pair_noise) pixels (the streaming tracker's mode "query"); 0: the clip loss only.
      out, checkpoint_every, keep, log_every, progress, stop_at, time_limit: cadence; time_limit (seconds) ends
        the invocation with a checkpoint once that much wall time is spent.
    """

    preset: str = "small_track"
    base: str | None = "small_scenes"
    steps: int = 4000
    batch: int = 1
    frames: int = 8
    queries: int = 48
    size: tuple[int, int] = (112, 84)
    span: tuple[float, float] = (0.03, 0.6)
    lr: float = 5e-4
    min_lr_ratio: float = 0.05
    warmup: int = 100
    weight_decay: float = 0.05
    b1: float = 0.9
    b2: float = 0.95
    clip_norm: float = 1.0
    gamma: float = 0.8
    vis_weight: float = 1.0
    conf_weight: float = 1.0
    conf_pixels: float = 3.0
    pair_weight: float = 1.0
    pair_noise: float = 1.5
    seed: int = 0
    out: str = "runs/track"
    checkpoint_every: int = 100
    keep: int = 2
    log_every: int = 10
    progress: bool = True
    stop_at: int | None = None
    time_limit: float | None = None

    def to_json(self) -> dict:
        return dataclasses.asdict(self)


CADENCE_FIELDS = frozenset({"out", "checkpoint_every", "keep", "log_every", "progress", "stop_at", "time_limit"})


# ------------------------------------------------------------------------------------------------ data
def clip(seed: int, frames: int, size: tuple[int, int], queries: int, span: tuple[float, float],
         pair_noise: float = 0.0) -> dict:
    """One training clip: images [s, h, w, 3], query_points [q, 2], tracks [s, q, 2], visible [s, q] and
    pair_init [s - 1, q, 2] (frame t's start of the pair loss: the truth at frame t - 1 plus N(0, pair_noise) px)."""
    rng = data.clip_rng(seed)
    seq = scenes.random_sequence(seed, frames, size, span=data.clip_span(rng, span))
    h, w = seq.depths.shape[1:]
    points = track_truth.random_queries(rng, (h, w), queries)
    truth = track_truth.ground_truth_tracks(seq, points)
    previous = truth.tracks[:-1].astype(np.float64)
    previous[1:] += rng.normal(0.0, pair_noise, previous[1:].shape)  # frame 1 starts at the query itself
    bound = np.array([w - 1, h - 1])
    pair_init = np.clip(np.nan_to_num(previous, nan=0.0), -0.5 * bound, 1.5 * bound).astype(np.float32)
    return dict(images=seq.images, query_points=truth.query_points, tracks=truth.tracks, visible=truth.visible,
                pair_init=pair_init)


def training_batch(opts: TrackTrainOptions, step: int) -> dict:
    items = [clip(data.training_seed(opts.seed, step, i, opts.batch), opts.frames, opts.size, opts.queries,
                  opts.span, opts.pair_noise) for i in range(opts.batch)]
    return {key: np.stack([item[key] for item in items]) for key in items[0]}


# ------------------------------------------------------------------------------------------------ loss
def _bce(p, target):
    p = jnp.clip(p, 1e-6, 1 - 1e-6)
    return -(target * jnp.log(p) + (1 - target) * jnp.log1p(-p))


def track_loss(out: dict, tracks, visible, *, gamma: float = 0.8, vis_weight: float = 1.0, conf_weight: float = 1.0,
               conf_pixels: float = 3.0):
    """(total, terms) of the track head's outputs (track_iterations [n, b, s, q, 2], track_vis, track_conf
    [b, s, q]) against ground truth tracks [b, s, q, 2] and visible [b, s, q] (module docstring)."""
    iters = out["track_iterations"]
    n = iters.shape[0]
    visible = visible.astype(jnp.float32)
    mask = visible[:, 1:]
    count = jnp.maximum(mask.sum(), 1.0)
    weights = np.array([gamma ** (n - 1 - i) for i in range(n)], np.float32)
    weights /= weights.sum()
    l1 = jnp.abs(iters[:, :, 1:] - tracks[None, :, 1:]).sum(-1)                      # [n, b, s-1, q]
    per_iter = (l1 * mask).sum((1, 2, 3)) / count
    track_term = jnp.sum(weights * per_iter)
    error = jnp.linalg.norm(jax.lax.stop_gradient(iters[-1]) - tracks, axis=-1)       # [b, s, q]
    vis_term = _bce(out["track_vis"], visible).mean()
    conf_target = visible * (error < conf_pixels)
    conf_term = _bce(out["track_conf"], conf_target).mean()
    total = track_term + vis_weight * vis_term + conf_weight * conf_term
    metrics = {"track": track_term, "vis": vis_term, "conf": conf_term,
               "err_px": (error[:, 1:] * mask).sum() / count,
               "zero_motion_px": (jnp.linalg.norm(tracks[:, 1:] - tracks[:, :1], axis=-1) * mask).sum() / count,
               "vis_acc": ((out["track_vis"] >= 0.5) == (visible > 0.5)).mean()}
    return total, metrics


def feature_maps(track_params: dict, frozen: dict, cfg: config.ModelConfig, images):
    """The tracker's normalised feature maps [b, s, h/2, w/2, c] from the frozen aggregator's layers (forward only:
    no gradient flows into the aggregator)."""
    b, s, h, w, _ = images.shape
    collect = cfg.collected_layers
    layers = jax.lax.stop_gradient(aggregator.aggregate_clip(frozen["aggregator"], cfg, images, collect))
    flat = layers.reshape(len(collect), b * s, *layers.shape[3:])
    fm = track.feature_maps(track_params["feature_extractor"], cfg, track.level_tokens_from(flat, collect, cfg),
                            (h, w))
    return track.normalise_fmaps(track_params["tracker"], fm.reshape(b, s, *fm.shape[1:]))


def head_outputs(track_params: dict, frozen: dict, cfg: config.ModelConfig, images, query_points,
                 pair_init=None) -> dict:
    """The track head on a clip: ``clip`` = upstream's clip forward (every frame at once, started at the query:
    track_iterations [n, b, s, q, 2], track_vis, track_conf [b, s, q]); with ``pair_init`` [b, s - 1, q, 2] also
    ``pair`` = each frame t >= 1 alone against frame 0, started at pair_init[:, t - 1], as the streaming tracker's
    mode "query" runs it (the same fields, frame 0 being the query)."""
    t = cfg.track
    p = track_params["tracker"]
    fmaps = feature_maps(track_params, frozen, cfg, images)
    b, s = fmaps.shape[:2]
    query = track.query_context(t, fmaps[:, 0], query_points)
    coords, vis, conf = track.refine(p, t, query, fmaps[:, 1:], None, t.iterations)
    out = {"clip": dict(track_iterations=coords, track_vis=vis, track_conf=conf)}
    if pair_init is not None:
        rep = lambda x: jnp.repeat(x, s - 1, axis=0)  # noqa: E731  [b * (s - 1), ...], frame-major per clip
        pair_query = jax.tree_util.tree_map(rep, query)
        rest = fmaps[:, 1:].reshape(b * (s - 1), 1, *fmaps.shape[2:])
        init = pair_init.reshape(b * (s - 1), 1, *pair_init.shape[2:])
        coords, vis, conf = track.refine(p, t, pair_query, rest, init, t.iterations)
        n, q = coords.shape[0], coords.shape[3]
        # Back to [.., b, s, q]: frame 0 from the first pair (pinned, as every pair's), frame t from pair t.
        c = coords.reshape(n, b, s - 1, 2, q, 2)
        v = vis.reshape(b, s - 1, 2, q)
        f = conf.reshape(b, s - 1, 2, q)
        out["pair"] = dict(track_iterations=jnp.concatenate([c[:, :, :1, 0], c[:, :, :, 1]], axis=2),
                           track_vis=jnp.concatenate([v[:, :1, 0], v[:, :, 1]], axis=1),
                           track_conf=jnp.concatenate([f[:, :1, 0], f[:, :, 1]], axis=1))
    return out


# ------------------------------------------------------------------------------------------------ optimizer, step
# The schedule (warmup + cosine) and the parameter naming of the main trainer: the same fields of the options.
learning_rate = trainer.learning_rate
_path_name = trainer._path_name


def make_optimizer(opts: TrackTrainOptions, track_params: dict) -> optax.GradientTransformation:
    decay_mask = jax.tree_util.tree_map_with_path(lambda path, _: _path_name(path).endswith("kernel"), track_params)
    return optax.apply_if_finite(optax.chain(
        optax.clip_by_global_norm(opts.clip_norm),
        optax.adamw(learning_rate(opts), b1=opts.b1, b2=opts.b2, weight_decay=opts.weight_decay, mask=decay_mask),
    ), max_consecutive_errors=50)


def make_train_step(cfg: config.ModelConfig, opts: TrackTrainOptions, optimizer):
    """jit ``(track_params, opt_state, frozen, batch) -> (track_params, opt_state, metrics)``."""
    loss_kw = dict(gamma=opts.gamma, vis_weight=opts.vis_weight, conf_weight=opts.conf_weight,
                   conf_pixels=opts.conf_pixels)

    def loss_fn(track_params, frozen, batch):
        out = head_outputs(track_params, frozen, cfg, batch["images"], batch["query_points"],
                           batch["pair_init"] if opts.pair_weight else None)
        total, terms = track_loss(out["clip"], batch["tracks"], batch["visible"], **loss_kw)
        if opts.pair_weight:
            pair_total, pair_terms = track_loss(out["pair"], batch["tracks"], batch["visible"], **loss_kw)
            total = total + opts.pair_weight * pair_total
            terms = {**terms, **{f"pair_{k}": v for k, v in pair_terms.items() if k != "zero_motion_px"}}
        return total, terms

    def step(track_params, opt_state, frozen, batch):
        (loss, terms), grads = jax.value_and_grad(loss_fn, has_aux=True)(track_params, frozen, batch)
        updates, opt_state = optimizer.update(grads, opt_state, track_params)
        track_params = optax.apply_updates(track_params, updates)
        return track_params, opt_state, {"loss": loss, **terms, "grad_norm": optax.tree.norm(grads),
                                         "skipped_steps": opt_state.total_notfinite}

    return jax.jit(step, donate_argnums=(0, 1))


@functools.lru_cache(maxsize=4)
def _compiled(cfg: config.ModelConfig, opts: TrackTrainOptions):
    optimizer = make_optimizer(opts, model.abstract_params(cfg)[TRACK_PREFIX])
    return optimizer, make_train_step(cfg, opts, optimizer)


def compiled_step(cfg: config.ModelConfig, opts: TrackTrainOptions):
    """(optimizer, jitted step), shared by runs that differ only in cadence (a resumed run compiles once)."""
    defaults = {f: TrackTrainOptions.__dataclass_fields__[f].default for f in CADENCE_FIELDS}
    return _compiled(cfg, dataclasses.replace(opts, **defaults))


# ------------------------------------------------------------------------------------------------ params
def base_params(base: str | None, cfg: config.ModelConfig, seed: int = 0) -> dict:
    """Every parameter of ``cfg``: the track head random (seed), the rest from ``base`` (shipped weights by name or
    an .npz; None: random too)."""
    params = model.init_params(cfg, seed=seed)
    if base is None:
        return params
    if (pretrained.WEIGHTS_DIR / base / pretrained.PARAMS_FILE).exists():
        _, loaded = pretrained.load_pretrained(base)
    else:
        without = cfg.replace(with_track_head=False)
        try:
            loaded = pretrained.load_params_npz(base, without)
        except ValueError:
            loaded = pretrained.load_params_npz(base, cfg)
    loaded = {k: v for k, v in loaded.items() if k != TRACK_PREFIX}
    ours = {k: v for k, v in params.items() if k != TRACK_PREFIX}
    if jax.tree_util.tree_structure(loaded) != jax.tree_util.tree_structure(ours) or any(
            a.shape != b.shape for a, b in zip(jax.tree_util.tree_leaves(loaded), jax.tree_util.tree_leaves(ours))):
        raise ValueError(f"{base} is not the architecture of preset {cfg} without its track head")
    return {**loaded, TRACK_PREFIX: params[TRACK_PREFIX]}


def _manager(out: Path, keep: int) -> ocp.CheckpointManager:
    return ocp.CheckpointManager(out.absolute() / "checkpoints",
                                 options=ocp.CheckpointManagerOptions(max_to_keep=keep, create=True))


def options_of(run: Path) -> TrackTrainOptions:
    saved = json.loads((Path(run) / "options.json").read_text())
    saved["size"] = tuple(saved["size"])
    saved["span"] = tuple(saved["span"])
    return TrackTrainOptions(**saved)


def restore(opts: TrackTrainOptions, cfg, optimizer, manager):
    """(frozen params, track params, opt state, step) from the latest checkpoint or a fresh start."""
    params = base_params(opts.base, cfg, opts.seed)
    frozen = {k: jax.tree_util.tree_map(jnp.asarray, v) for k, v in params.items() if k != TRACK_PREFIX}
    track_params = jax.tree_util.tree_map(jnp.asarray, params[TRACK_PREFIX])
    opt_state = optimizer.init(track_params)
    latest = manager.latest_step()
    if latest is None:
        return frozen, track_params, opt_state, 0
    abstract = jax.tree_util.tree_map(ocp.utils.to_shape_dtype_struct, {"track": track_params, "opt_state": opt_state})
    restored = manager.restore(latest, args=ocp.args.StandardRestore(abstract))
    restored = jax.tree_util.tree_map(lambda x: jnp.asarray(np.asarray(x)), restored)
    logger.info("resumed %s at step %d", opts.out, latest)
    return frozen, restored["track"], restored["opt_state"], latest


def trained_params(run: str | Path) -> tuple[config.ModelConfig, dict, int]:
    """(cfg, every parameter as numpy, step) of a run's latest checkpoint."""
    opts = options_of(Path(run))
    cfg = config.preset(opts.preset)
    optimizer = make_optimizer(opts, model.abstract_params(cfg)[TRACK_PREFIX])
    with _manager(Path(run), opts.keep) as manager:
        if manager.latest_step() is None:
            raise FileNotFoundError(f"{run} has no checkpoint")
        frozen, track_params, _, step = restore(opts, cfg, optimizer, manager)
    params = {**frozen, TRACK_PREFIX: track_params}
    return cfg, jax.tree_util.tree_map(np.asarray, params), step


def train(opts: TrackTrainOptions) -> dict:
    """Run (or resume) to ``opts.steps`` (or ``stop_at`` / ``time_limit``); returns the params (numpy), the last
    logged metrics, the config, the step reached and the wall seconds of this invocation."""
    cfg = config.preset(opts.preset)
    if not cfg.with_track_head:
        raise ValueError(f"preset {opts.preset} has no track head")
    out = Path(opts.out)
    trainer.check_options(opts, out, CADENCE_FIELDS)
    optimizer, step_fn = compiled_step(cfg, opts)
    manager = _manager(out, opts.keep)
    frozen, track_params, opt_state, start = restore(opts, cfg, optimizer, manager)
    log_path = out / "metrics.jsonl"
    kept_last = trainer.trim_log(log_path, start)
    previous = kept_last.get("elapsed_s", 0.0) if kept_last else 0.0  # elapsed_s counts every invocation
    end = opts.steps if opts.stop_at is None else min(opts.steps, opts.stop_at)
    schedule = learning_rate(opts)
    from tqdm import tqdm

    bar = tqdm(total=opts.steps, initial=start, disable=not opts.progress, desc="track", dynamic_ncols=True)
    t0 = time.perf_counter()
    last, done = {}, start
    with log_path.open("a") as log:
        for step in range(start, end):
            batch = training_batch(opts, step)
            track_params, opt_state, metrics = step_fn(track_params, opt_state, frozen, batch)
            done = step + 1
            out_of_time = opts.time_limit is not None and time.perf_counter() - t0 >= opts.time_limit
            if done % opts.log_every == 0 or done == end or done == start + 1 or out_of_time:
                last = {k: float(v) for k, v in metrics.items()}
                record = {"step": done, **last, "lr": float(schedule(step)),
                          "elapsed_s": round(previous + time.perf_counter() - t0, 2)}
                log.write(json.dumps(record) + "\n")
                log.flush()
                bar.set_postfix(loss=f"{last['loss']:.3f}", err=f"{last['err_px']:.2f}", refresh=False)
            bar.update(1)
            if done % opts.checkpoint_every == 0 or done == end or out_of_time:
                manager.save(done, args=ocp.args.StandardSave({"track": track_params, "opt_state": opt_state}),
                             force=True)
            if out_of_time:
                break
    bar.close()
    manager.wait_until_finished()
    manager.close()
    params = {**frozen, TRACK_PREFIX: track_params}
    return {"params": jax.tree_util.tree_map(np.asarray, params), "metrics": last, "cfg": cfg, "step": done,
            "seconds": time.perf_counter() - t0}


# ------------------------------------------------------------------------------------------------ export
def export(run: str | Path, name: str, command: str = "", metrics: dict | None = None) -> Path:
    """Ship a run's track head as ``evict3r_jax/weights/<name>``: params.npz holds the track head only, info.json
    names the shipped weights of the rest (``base``) and records the run."""
    opts = options_of(Path(run))
    cfg, params, step = trained_params(run)
    if opts.base is None or not (pretrained.WEIGHTS_DIR / opts.base / pretrained.PARAMS_FILE).exists():
        raise ValueError(f"export needs a run whose frozen part is shipped weights (base={opts.base!r})")
    folder = pretrained.WEIGHTS_DIR / name
    pretrained.save_params_npz(folder / pretrained.PARAMS_FILE, {TRACK_PREFIX: params[TRACK_PREFIX]})
    log = [json.loads(line) for line in (Path(run) / "metrics.jsonl").read_text().splitlines() if line.strip()]
    info = {"preset": opts.preset, "size": list(opts.size), "trained_on": pretrained.TRAINED_ON, "base": opts.base,
            "trained": "the track head only; every other parameter is the base weights', frozen",
            "steps": step, "options": opts.to_json(), "command": command,
            "training_seconds": log[-1]["elapsed_s"] if log else None,
            "parameters": model.count_params(params), "track_head_parameters": model.count_params(params[TRACK_PREFIX]),
            "last_logged_mean": ({k: float(np.mean([row[k] for row in log[-10:]])) for k in log[-1]
                                  if k not in ("step", "elapsed_s")} if log else None),
            "last_logged_steps": [log[-10:][0]["step"], log[-1]["step"]] if log else None,
            "metrics": metrics or {}}
    (folder / pretrained.INFO_FILE).write_text(json.dumps(info, indent=1))
    return folder


# ------------------------------------------------------------------------------------------------ command line
def build_parser() -> argparse.ArgumentParser:
    d = TrackTrainOptions()
    p = argparse.ArgumentParser(prog="python -m evict3r_jax.train.track_train", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default=d.preset)
    p.add_argument("--base", default=d.base, help="shipped weights name or .npz for the frozen part; 'none': random")
    p.add_argument("--out", default=d.out)
    p.add_argument("--steps", type=int, default=d.steps)
    p.add_argument("--batch", type=int, default=d.batch)
    p.add_argument("--frames", type=int, default=d.frames)
    p.add_argument("--queries", type=int, default=d.queries)
    p.add_argument("--size", type=pair(int), default=d.size, help="WIDTH,HEIGHT")
    p.add_argument("--span", type=pair(float), default=d.span, help="MIN,MAX part of the camera path per clip")
    p.add_argument("--lr", type=float, default=d.lr)
    p.add_argument("--warmup", type=int, default=d.warmup)
    p.add_argument("--pair-weight", type=float, default=d.pair_weight,
                   help="weight of the two-frame (streaming) loss; 0: clip loss only")
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--checkpoint-every", type=int, default=d.checkpoint_every)
    p.add_argument("--log-every", type=int, default=d.log_every)
    p.add_argument("--stop-at", type=int, default=None)
    p.add_argument("--time-limit", type=float, default=None, help="seconds of wall time for this invocation")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--export", metavar="NAME", default=None,
                   help="instead of training: ship the run's track head as evict3r_jax/weights/NAME")
    p.add_argument("--command", default="", help="with --export: the training command, recorded in info.json")
    p.add_argument("--metrics", type=Path, default=None, help="with --export: a JSON file of measured metrics")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s: %(message)s")
    if args.export:
        metrics = json.loads(args.metrics.read_text()) if args.metrics else None
        print(export(args.out, args.export, args.command, metrics))
        return 0
    opts = TrackTrainOptions(
        preset=args.preset, base=None if args.base in (None, "none") else args.base, steps=args.steps,
        batch=args.batch, frames=args.frames, queries=args.queries, size=args.size, span=args.span, lr=args.lr,
        pair_weight=args.pair_weight, warmup=args.warmup, seed=args.seed, out=str(args.out), checkpoint_every=args.checkpoint_every,
        log_every=args.log_every, progress=not args.no_progress, stop_at=args.stop_at, time_limit=args.time_limit)
    try:
        result = train(opts)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    last = result["metrics"]
    print(f"done: step {result['step']} of {opts.steps} in {result['seconds']:.0f} s, last loss "
          f"{last.get('loss', float('nan')):.4f}, err {last.get('err_px', float('nan')):.2f} px")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The optax train step, orbax checkpoints and the training loop.

    opts = TrainOptions(preset="small", steps=6000, out="runs/small")
    train(opts)                         # resumes from out/checkpoints when it holds one

The loss is computed on the clip forward (``model.forward``: global attention is frame-causal, so it equals the
streaming model frame by frame). The batch of step i depends only on (seed, i), and a checkpoint holds params,
optimizer state and the step, so a run killed after checkpoint k and resumed computes the same step k + 1 as an
uninterrupted run. ``out/metrics.jsonl`` gets one JSON line per logged step (lines past the resumed step are
dropped on resume, so the log reads as one run).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
import orbax.checkpoint as ocp

from evict3r_jax import config, model
from evict3r_jax.trees import tree_bytes
from evict3r_jax.train import correspondence, data, losses

logger = logging.getLogger(__name__)

# Named parameter groups for --freeze (prefixes of the params tree); any other value is taken as a prefix.
FREEZE_GROUPS = {
    "encoder": ("aggregator/patch_embed/",),
    "tokens": ("aggregator/camera_token", "aggregator/register_token"),
    "aggregator": ("aggregator/",),
    "camera_head": ("camera_head/",),
    "depth_head": ("depth_head/",),
    "point_head": ("point_head/",),
}


@dataclass(frozen=True)
class TrainOptions:
    """One training run.

    Attributes:
      preset: model preset (config.PRESETS); init: a converted checkpoint directory or an .npz params file to
        start from (fine-tuning) instead of random weights (seed ``seed``).
      steps, batch, frames, size: schedule length and batch shape (size = (width, height), multiples of 14).
      span: (min, max) part of the camera path a clip covers, drawn log-uniformly per clip (data.clip_span);
        None: the generator's own draw (0.2 to 0.6).
      lr, min_lr_ratio, warmup, weight_decay, b1, b2, clip_norm: AdamW with linear warmup to ``lr``, cosine
        decay to ``lr * min_lr_ratio``, gradient clipping by global norm (upstream: betas 0.9/0.95, wd 0.05, clip
        1.0); weight decay applies to kernels only (not biases, norms, tokens), as upstream's param groups.
      scale_anchor: weight of losses.scale_anchor_loss (0 gives upstream's loss exactly; from scratch the
        prediction's scale must be held, see losses.streamvggt_loss).
      fit: upstream's scale-and-shift fit in the dense terms (False: direct regression, see losses).
      camera_weight: weight of the camera term (upstream's 20; see losses.streamvggt_loss).
      corr_weight, corr_layers, corr_heads: the correspondence loss on the global attention
        (``train.correspondence``, from the generator's exact geometry): its weight (0: none), the global layers
        (None: the middle one) and heads (None: all) it supervises.
      freeze: parameter groups (FREEZE_GROUPS keys or tree prefixes) that get no update.
      out: run directory (checkpoints/, metrics.jsonl, options.json); checkpoint_every, keep: orbax cadence.
      stop_at: end this invocation after that step, with a checkpoint (run the same command again to go on):
        training in time slices on a shared machine.
    """

    preset: str = "small"
    init: str | None = None
    steps: int = 6000
    batch: int = 2
    frames: int = 6
    size: tuple[int, int] = (112, 84)
    span: tuple[float, float] | None = None
    lr: float = 5e-4
    min_lr_ratio: float = 0.02
    warmup: int = 200
    weight_decay: float = 0.05
    b1: float = 0.9
    b2: float = 0.95
    clip_norm: float = 1.0
    scale_anchor: float = 1.0
    fit: bool = True
    camera_weight: float = losses.TERM_WEIGHTS["camera"]
    corr_weight: float = 0.0
    corr_layers: tuple[int, ...] | None = None
    corr_heads: tuple[int, ...] | None = None
    freeze: tuple[str, ...] = ()
    seed: int = 0
    out: str = "runs/train"
    checkpoint_every: int = 200
    keep: int = 2
    log_every: int = 10
    progress: bool = True
    stop_at: int | None = None

    def to_json(self) -> dict:
        return dataclasses.asdict(self)


# Options that change neither the state nor the data of a run (a resumed run may change them).
CADENCE_FIELDS = frozenset({"out", "checkpoint_every", "keep", "log_every", "progress", "stop_at"})


def _path_name(path) -> str:
    return "/".join(str(getattr(k, "key", k)) for k in path)


def freeze_prefixes(freeze) -> tuple[str, ...]:
    return tuple(p for name in freeze for p in FREEZE_GROUPS.get(name, (name,)))


def param_labels(params: dict, freeze) -> dict:
    """'frozen' or 'train' per leaf; a freeze entry matching no parameter is an error."""
    prefixes = freeze_prefixes(freeze)
    names = [_path_name(p) for p, _ in jax.tree_util.tree_flatten_with_path(params)[0]]
    unmatched = [p for p in prefixes if not any(n.startswith(p) for n in names)]
    if unmatched:
        raise ValueError(f"--freeze {unmatched} match no parameter (groups: {sorted(FREEZE_GROUPS)})")
    return jax.tree_util.tree_map_with_path(
        lambda path, _: "frozen" if _path_name(path).startswith(prefixes) else "train", params)


def learning_rate(opts: TrainOptions) -> optax.Schedule:
    return optax.warmup_cosine_decay_schedule(
        init_value=0.0, peak_value=opts.lr, warmup_steps=opts.warmup,
        decay_steps=max(opts.steps, opts.warmup + 1), end_value=opts.lr * opts.min_lr_ratio)


def make_optimizer(opts: TrainOptions, params: dict) -> optax.GradientTransformation:
    decay_mask = jax.tree_util.tree_map_with_path(lambda path, _: _path_name(path).endswith("kernel"), params)
    trainable = optax.chain(
        optax.clip_by_global_norm(opts.clip_norm),
        optax.adamw(learning_rate(opts), b1=opts.b1, b2=opts.b2, weight_decay=opts.weight_decay, mask=decay_mask),
    )
    labelled = optax.multi_transform({"train": trainable, "frozen": optax.set_to_zero()},
                                     param_labels(params, opts.freeze))
    # A step whose gradients are not finite is skipped (counted in the metrics), as upstream's loss scaler does.
    return optax.apply_if_finite(labelled, max_consecutive_errors=50)


def attention_loss(opts: TrainOptions, cfg: config.ModelConfig) -> correspondence.AttentionLoss | None:
    """The run's checked correspondence-loss settings, or None when its weight is 0 (no loss, no targets)."""
    settings = correspondence.attention_loss(cfg, opts.corr_weight, opts.corr_layers, opts.corr_heads)
    return settings if settings.weight > 0 else None


def loss_fn(params: dict, batch: dict, cfg: config.ModelConfig, scale_anchor: float = 0.0, fit: bool = True,
            camera_weight: float = losses.TERM_WEIGHTS["camera"], corr: correspondence.AttentionLoss | None = None):
    """The total loss and its terms; with ``corr``, the correspondence term (weighted) read from the clip
    forward's global attention logits (the batch then carries corr_index, corr_weight)."""
    target = losses.normalise_targets(batch["depth"], batch["world_points"], batch["pose_enc"], batch["valid"])
    if corr is None:
        return losses.streamvggt_loss(model.forward(params, batch["images"], cfg=cfg), target, scale_anchor, fit,
                                      camera_weight)
    tap = correspondence.attention_tap(batch["corr_index"], batch["corr_weight"], cfg, batch["images"].shape[1],
                                       corr.layers, corr.heads)
    pred = model.clip_forward(params, batch["images"], cfg=cfg, attention_tap=tap)
    loss, terms = losses.streamvggt_loss(pred, target, scale_anchor, fit, camera_weight)
    term = corr.weight * pred["attention_tap"]
    return loss + term, {**terms, "correspondence": term}


def make_train_step(cfg: config.ModelConfig, optimizer: optax.GradientTransformation, scale_anchor: float = 0.0,
                    fit: bool = True, freeze=(), camera_weight: float = losses.TERM_WEIGHTS["camera"],
                    corr: correspondence.AttentionLoss | None = None):
    """jit-compiled ``(params, opt_state, batch) -> (params, opt_state, metrics)``; params and state donated.
    The ``freeze`` groups (as for make_optimizer) enter the loss through ``stop_gradient``: no backward pass runs
    into them and their gradients are zeros, so a frozen encoder keeps neither activations nor gradients for
    it (``grad_norm`` is the norm of the trained parameters' gradients)."""
    prefixes = freeze_prefixes(freeze)

    def frozen_loss(params, batch):
        if prefixes:
            params = jax.tree_util.tree_map_with_path(
                lambda path, x: jax.lax.stop_gradient(x) if _path_name(path).startswith(prefixes) else x, params)
        return loss_fn(params, batch, cfg, scale_anchor, fit, camera_weight, corr)

    def step(params, opt_state, batch):
        (loss, terms), grads = jax.value_and_grad(frozen_loss, has_aux=True)(params, batch)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        params = optax.apply_updates(params, updates)
        return params, opt_state, {"loss": loss, **terms, "grad_norm": optax.global_norm(grads),
                                   "skipped_steps": opt_state.total_notfinite}

    return jax.jit(step, donate_argnums=(0, 1))


@functools.lru_cache(maxsize=8)
def _compiled_step(cfg: config.ModelConfig, opts: TrainOptions):
    optimizer = make_optimizer(opts, model.abstract_params(cfg))
    return optimizer, make_train_step(cfg, optimizer, opts.scale_anchor, opts.fit, opts.freeze, opts.camera_weight,
                                      attention_loss(opts, cfg))


def compiled_step(cfg: config.ModelConfig, opts: TrainOptions):
    """(optimizer, jitted step) for this model and these options, shared by runs that differ only in cadence
    (so a resumed or repeated run in one process compiles once)."""
    return _compiled_step(cfg, dataclasses.replace(opts, **{f: TrainOptions.__dataclass_fields__[f].default
                                                            for f in CADENCE_FIELDS}))


def step_memory(opts: TrainOptions) -> dict[str, int]:
    """What XLA's compiled train step of these options needs, without allocating anything: bytes of the
    arguments (params, optimizer state, batch), outputs, and temporaries (activations kept for the backward
    pass), from ``memory_analysis()`` of the compiled step on the default backend. ``alias_bytes``: outputs that
    reuse a donated argument's buffer (params and optimizer state); ``peak_bytes`` = arguments + outputs - aliased +
    temporaries, what the step holds at once. Also the shares of the arguments: params, optimizer state, batch."""
    cfg = config.preset(opts.preset)
    abstract = model.abstract_params(cfg)
    optimizer = make_optimizer(opts, abstract)
    width, height = opts.size
    b, s = opts.batch, opts.frames
    batch = {"images": jax.ShapeDtypeStruct((b, s, height, width, 3), jnp.float32),
             "depth": jax.ShapeDtypeStruct((b, s, height, width), jnp.float32),
             "world_points": jax.ShapeDtypeStruct((b, s, height, width, 3), jnp.float32),
             "valid": jax.ShapeDtypeStruct((b, s, height, width), jnp.bool_),
             "pose_enc": jax.ShapeDtypeStruct((b, s, 9), jnp.float32)}
    corr = attention_loss(opts, cfg)
    if corr is not None:
        batch.update({k: jax.ShapeDtypeStruct((b, *shape), dtype) for k, (shape, dtype)
                      in correspondence.target_shapes(s, opts.size, cfg.patch_size).items()})
    step = make_train_step(cfg, optimizer, opts.scale_anchor, opts.fit, opts.freeze, opts.camera_weight, corr)
    opt_state = jax.eval_shape(optimizer.init, abstract)
    compiled = step.lower(abstract, opt_state, batch).compile()
    stats = compiled.memory_analysis()
    labels = jax.tree_util.tree_leaves(param_labels(abstract, opts.freeze))
    trainable = sum(int(np.prod(x.shape)) for x, label in zip(jax.tree_util.tree_leaves(abstract), labels)
                    if label == "train")
    out = {"argument_bytes": int(stats.argument_size_in_bytes), "output_bytes": int(stats.output_size_in_bytes),
           "alias_bytes": int(stats.alias_size_in_bytes), "temp_bytes": int(stats.temp_size_in_bytes),
           "parameters": model.count_params(abstract), "trainable_parameters": trainable,
           "params_bytes": tree_bytes(abstract), "opt_state_bytes": tree_bytes(opt_state),
           "batch_bytes": tree_bytes(batch)}
    out["peak_bytes"] = out["argument_bytes"] + out["output_bytes"] - out["alias_bytes"] + out["temp_bytes"]
    return out


def initial_params(opts: TrainOptions, cfg: config.ModelConfig) -> dict:
    if opts.init is None:
        return model.init_params(cfg, seed=opts.seed)
    from evict3r_jax import pretrained

    return pretrained.load_params(opts.init, cfg)


def _manager(opts: TrainOptions) -> ocp.CheckpointManager:
    return ocp.CheckpointManager(
        Path(opts.out).absolute() / "checkpoints",
        options=ocp.CheckpointManagerOptions(max_to_keep=opts.keep, save_interval_steps=1, create=True))


def check_options(opts, out: Path, cadence: frozenset = CADENCE_FIELDS) -> None:
    """A resumed run must have the options that shaped its state and data (everything but the ``cadence``
    fields), the total steps included. Writes ``out/options.json``."""
    saved_path = out / "options.json"
    current = opts.to_json()
    if saved_path.exists():
        saved = json.loads(saved_path.read_text())
        # An option the saved run predates had its default value there.
        defaults = {f.name: f.default for f in dataclasses.fields(opts)}
        saved = {k: saved.get(k, json.loads(json.dumps(defaults.get(k)))) for k in current}
        differ = {k: (saved.get(k), v) for k, v in current.items()
                  if k not in cadence | {"steps"} and json.loads(json.dumps(v)) != saved.get(k)}
        if differ:
            raise ValueError(f"{out} holds a run with other options (saved, now): {differ}")
        if saved.get("steps") != opts.steps:
            # The schedule depends on the total length: a longer resumed run would change the learning rate.
            raise ValueError(f"{out} was started for {saved.get('steps')} steps, not {opts.steps}")
    out.mkdir(parents=True, exist_ok=True)
    saved_path.write_text(json.dumps(current, indent=1))


def trim_log(log_path: Path, start_step: int) -> dict | None:
    """Drop the metrics lines past ``start_step`` (a resumed run logs them again); the last line kept, if any."""
    if not log_path.exists():
        return None
    kept = [line for line in log_path.read_text().splitlines()
            if line.strip() and json.loads(line).get("step", 0) <= start_step]
    log_path.write_text("".join(line + "\n" for line in kept))
    return json.loads(kept[-1]) if kept else None


def restore_or_init(opts: TrainOptions, cfg, optimizer, manager):
    params = jax.tree_util.tree_map(jnp.asarray, initial_params(opts, cfg))
    opt_state = optimizer.init(params)
    latest = manager.latest_step()
    if latest is None:
        return params, opt_state, 0
    abstract = jax.tree_util.tree_map(ocp.utils.to_shape_dtype_struct, {"params": params, "opt_state": opt_state})
    restored = manager.restore(latest, args=ocp.args.StandardRestore(abstract))
    # Through host memory, so the arrays look like fresh ones (uncommitted) and the compiled step is reused.
    restored = jax.tree_util.tree_map(lambda x: jnp.asarray(np.asarray(x)), restored)
    logger.info("resumed %s at step %d", opts.out, latest)
    return restored["params"], restored["opt_state"], latest


def train(opts: TrainOptions) -> dict:
    """Run (or resume) training to ``opts.steps`` (or ``opts.stop_at``); returns the final params (numpy), the
    last logged metrics, the config and the step reached."""
    cfg = config.preset(opts.preset)
    out = Path(opts.out)
    patch = None if attention_loss(opts, cfg) is None else cfg.patch_size   # checked before anything is written
    check_options(opts, out)
    manager = _manager(opts)
    optimizer, step_fn = compiled_step(cfg, opts)
    params, opt_state, start = restore_or_init(opts, cfg, optimizer, manager)
    log_path = out / "metrics.jsonl"
    trim_log(log_path, start)
    end = opts.steps if opts.stop_at is None else min(opts.steps, opts.stop_at)
    schedule = learning_rate(opts)
    last = {}
    from tqdm import tqdm

    bar = tqdm(total=opts.steps, initial=start, disable=not opts.progress, desc="train", dynamic_ncols=True)
    t0 = time.perf_counter()
    with log_path.open("a") as log:
        for step in range(start, end):
            batch = data.training_batch(opts.seed, step, opts.batch, opts.frames, opts.size, opts.span, patch)
            params, opt_state, metrics = step_fn(params, opt_state, batch)
            done = step + 1
            if done % opts.log_every == 0 or done == opts.steps or done == start + 1:
                last = {k: float(v) for k, v in metrics.items()}
                record = {"step": done, **last, "lr": float(schedule(step)),
                          "elapsed_s": round(time.perf_counter() - t0, 2)}
                log.write(json.dumps(record) + "\n")
                log.flush()
                bar.set_postfix(loss=f"{last['loss']:.3f}", refresh=False)
            bar.update(1)
            if done % opts.checkpoint_every == 0 or done == end:
                manager.save(done, args=ocp.args.StandardSave({"params": params, "opt_state": opt_state}))
    bar.close()
    manager.wait_until_finished()
    manager.close()
    return {"params": jax.tree_util.tree_map(np.asarray, params), "metrics": last, "cfg": cfg,
            "step": max(start, end)}

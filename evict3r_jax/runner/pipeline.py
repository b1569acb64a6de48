"""A run as four named steps, each callable on its own (a notebook can stop after any of them):

    run = set_up(input, out_dir, RunOptions(...))   # open the input, plan the cache, load the model, start summary
    result = stream(run)                            # frames through the jitted step, each written as it comes
    summary = finish(run, result)                   # point cloud, trajectory, intrinsics, summary.json

``run_stream_to_dir`` is the three in a row; ``resume_stream`` continues a killed run from its last resume point.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import logging
import os
import platform
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from evict3r_jax import config as config_lib
from evict3r_jax import hardware
from evict3r_jax import io as eio
from evict3r_jax.runner import outputs as out
from evict3r_jax.runner import resume as resume_lib
from evict3r_jax.runner.models import LoadedModel, load_model, resolve_config, shipped_weights
from evict3r_jax.runner.options import (OUTPUT_ONLY_OPTIONS, RunError, RunOptions, check_options, point_filter,
                                        resolve_options)
from evict3r_jax.runner.plan import (CachePlan, OpenedInput, cache_bytes_by_part, describe_cache, open_input,
                                     plan_cache, tree_bytes)

logger = logging.getLogger("evict3r_jax.runner")

_STEP_FUNCTIONS: dict = {}


def jitted_step(cfg: config_lib.ModelConfig, camera_mode: str = "upstream", policy: str = "none",
                collect: tuple[int, ...] | None = None):
    """``stream.make_step(cfg, policy=..., camera_mode=..., collect=...)``, memoised per process: a second run of
    the same config and image size (a notebook, the tests) reuses the compiled program instead of compiling it
    again. ``collect``: also return the collected layers (``out["layers"]``, what the tracker reads)."""
    from evict3r_jax import stream as stream_lib

    key = (cfg, camera_mode, policy, stream_lib.make_step, collect)  # a replaced make_step gets its own entry
    if key not in _STEP_FUNCTIONS:
        kwargs = {} if collect is None else {"collect": collect}
        _STEP_FUNCTIONS[key] = stream_lib.make_step(cfg, policy=policy, camera_mode=camera_mode, **kwargs)
    return _STEP_FUNCTIONS[key]


@dataclass
class Run:
    """A run set up and ready to stream: nothing is allocated on the device yet."""

    out_dir: Path
    opened: OpenedInput
    plan: CachePlan
    abstract_state: Any            # the stream state's ShapeDtypeStructs
    loaded: LoadedModel
    summary: dict                  # summary.json as it stands
    started_at: float
    example: dict | None = None    # run_example's record of the generated input
    track_points: Any = None       # [Q, 2] query points of frame 0 (run --track), else None

    def identity(self) -> dict:
        """What a resumed run must share with this one besides its options: the input's files and the model."""
        model = {"config_name": self.loaded.config_name,
                 "config": json.loads(json.dumps(dataclasses.asdict(self.loaded.cfg)))}
        if self.loaded.pretrained is not None:  # absent otherwise, as in the points of earlier versions
            model["pretrained"] = self.loaded.pretrained
        return {"input": self.opened.fingerprint(), "model": model}


@dataclass
class StreamStart:
    """Where a stream starts: frame 0 of a fresh state, or a resume point's state and progress."""

    state: Any = None
    done: list = field(default_factory=list)           # FrameRecords of the frames already written
    latencies: list = field(default_factory=list)
    read_ms: list = field(default_factory=list)
    totals: out.StatsTotals = field(default_factory=out.StatsTotals)


@dataclass
class StreamResult:
    done: list                     # FrameRecords of the frames written, a prefix of the stream
    latencies: list
    read_ms: list
    totals: out.StatsTotals
    compile_s: float | None
    error: BaseException | None    # what stopped the stream early, re-raised by finish()


def set_up(input: str | os.PathLike, out_dir: str | os.PathLike, options: RunOptions,
           model: LoadedModel | None = None, example: dict | None = None, expect: dict | None = None,
           overwrite: bool = False) -> Run:
    """Check the options, open the input, plan the cache, load the model; then create ``out_dir`` and write
    summary.json with ``"completed": false``. ``expect``: a resume point's identity, refused (before anything
    is written) when the input or the model differs. An ``out_dir`` holding another run's outputs is refused
    unless ``overwrite``, which removes them once everything else is checked (never when resuming)."""
    started_at = time.time()
    check_options(options)
    options = resolve_options(options)
    out_dir = Path(out_dir).expanduser()
    if out_dir.exists() and not out_dir.is_dir():
        raise RunError(f"option --out: {out_dir} exists and is not a directory")
    earlier = [] if expect is not None else out.refuse_earlier_run(out_dir, overwrite)
    opened = open_input(input, options)
    cfg, cfg_name = ((model.cfg, model.config_name) if model is not None
                     else resolve_config(options.checkpoint, options.preset, options.random_weights,
                                         track=options.track is not None))
    track_points = None
    if options.track is not None:
        from evict3r_jax.runner import tracking

        tracking.check_model(cfg, cfg_name)
        track_points = tracking.query_points(options.track, opened.image_size)
    plan, abstract_state = plan_cache(opened, options, cfg)
    if plan.memory is not None:  # the plan before streaming: parameters, cache, temporaries, total, the limit
        print(plan.memory.describe(), file=sys.stderr, flush=True)
    loaded = model if model is not None else load_model(options.checkpoint, options.preset, options.cache_dir,
                                                        options.seed, options.random_weights,
                                                        track=options.track is not None)
    _hint_trained_size(loaded, opened.image_size)
    run = Run(out_dir, opened, plan, abstract_state, loaded, {}, started_at, example, track_points)
    if expect is not None:
        _refuse_other_identity(out_dir, expect, run.identity())
    if earlier:
        logger.warning("--overwrite: removing the earlier run's outputs in %s", out_dir)
        out.clear_outputs(earlier)
    (out_dir / out.FRAMES_DIR).mkdir(parents=True, exist_ok=True)
    (out_dir / out.DEPTH_DIR).mkdir(parents=True, exist_ok=True)
    run.summary = start_summary(run)
    eio.write_json(out_dir / out.SUMMARY_JSON, run.summary)  # a run killed outright still says "completed": false
    width, height = opened.image_size
    logger.info("streaming %s frames of %dx%d from %s into %s (preset %s, %s)",
                "?" if opened.n_frames is None else opened.n_frames, width, height, opened.source.description,
                out_dir, loaded.config_name, describe_cache(plan, abstract_state))
    return run


def _hint_trained_size(loaded: LoadedModel, image_size) -> None:
    if loaded.pretrained is None:
        return
    from evict3r_jax import pretrained

    trained = tuple(pretrained.image_size(loaded.pretrained))
    if tuple(image_size) != trained:
        logger.info("the shipped weights were trained on %dx%d frames of generated scenes; these are %dx%d "
                    "(--size %d gives frames of their width)", *trained, *image_size, trained[0])


def start_summary(run: Run) -> dict:
    import jax

    from evict3r_jax import doctor

    o, opened, loaded, cfg = run.plan.options, run.opened, run.loaded, run.loaded.cfg
    width, height = opened.image_size
    device = jax.devices()[0]
    return {
        "completed": False,
        "stopped_at": None,
        "error": None,
        "status": "running",
        "frames": 0,
        "frames_expected": opened.n_frames,
        "random_weights": loaded.random_weights,
        "pretrained": loaded.pretrained,
        "warnings": [loaded.warning] if loaded.random_weights else [],
        "notes": [loaded.note] if loaded.pretrained is not None else [],
        "input": {
            "path": str(opened.source.description), "kind": opened.source.kind,
            "source_files": len(opened.source.paths) if opened.source.kind == "images" else 1,
            "original_size": list(opened.original_size), "mode": o.mode, "size": o.size, "stride": o.stride,
            "max_frames": o.max_frames, "image_width": width, "image_height": height,
            **({"example": run.example} if run.example else {}),
        },
        "model": {
            "config_name": loaded.config_name, "checkpoint": loaded.checkpoint,
            "converted_checkpoint_dir": loaded.converted_dir, "random_weights": loaded.random_weights,
            "pretrained": loaded.pretrained, "random_reason": loaded.random_reason,
            "seed": o.seed if loaded.random_weights else None, "dtype": o.dtype, "camera_mode": o.camera_mode,
            "policy": run.plan.policy, "budget": o.budget, "temp": o.temp, "window": o.window,
            "headroom": o.headroom,
            "parameters": int(sum(int(np.prod(x.shape)) for x in jax.tree_util.tree_leaves(loaded.params))),
            "parameter_bytes": tree_bytes(loaded.params), "conversion": loaded.conversion, "hub": loaded.hub,
            "config": dataclasses.asdict(cfg),
        },
        "cache": {
            "capacity_frames": run.plan.capacity_frames, "camera_capacity_frames": o.camera_capacity_frames,
            "tokens_per_frame": cfg.tokens_per_frame(height, width),
            "capacity_tokens_per_layer": int(run.abstract_state.kv.valid.shape[-1]),
            "bytes": cache_bytes_by_part(run.abstract_state),
        },
        **({"memory_plan": run.plan.memory.as_dict()} if run.plan.memory is not None else {}),
        **({"track": _track_summary(o, run.track_points)} if run.track_points is not None else {}),
        "device": {"platform": device.platform, "name": str(device), "kind": getattr(device, "device_kind", None)},
        "attention": doctor.run_entry(o.dtype),  # the kernel of each use, and those that fell back to XLA
        "versions": {"python": platform.python_version(), "jax": jax.__version__, "numpy": np.__version__},
        "started_at": time.strftime("%Y-%m-%dT%H:%M:%S%z", time.localtime(run.started_at)),
    }


def _track_summary(options: RunOptions, points) -> dict:
    from evict3r_jax.runner import tracking

    return tracking.summary_entry(options.track, options.track_mode, points)


def _device_params(loaded: LoadedModel, dtype: str, device):
    import jax
    import jax.numpy as jnp

    from evict3r_jax import model as model_lib

    params = jax.device_put(loaded.params, device)
    return model_lib.cast_params(params, jnp.bfloat16) if dtype == "bfloat16" else params


def _allocate(run: Run, make_state, device, cache_bytes: int | None = None):
    """The parameters on the device and ``make_state()`` (the stream state, or several inputs' states); MemoryError
    saying how large the cache is (``cache_bytes``, default the run's) when either does not fit (the message a
    user acts on: a smaller budget or capacity)."""
    try:
        params = _device_params(run.loaded, run.plan.options.dtype, device)
        return params, make_state()
    except Exception as error:  # noqa: BLE001 - XLA reports an allocation failure as RESOURCE_EXHAUSTED
        if not isinstance(error, MemoryError) and "RESOURCE_EXHAUSTED" not in str(error):
            raise
        cache_mib = (tree_bytes(run.abstract_state) if cache_bytes is None else cache_bytes) / 2**20
        raise MemoryError(f"out of memory allocating the model and the stream state on {device} (the cache "
                          f"alone is {cache_mib:.0f} MiB): pass a smaller --budget or --capacity-frames "
                          f"({type(error).__name__}: {str(error).splitlines()[0] if str(error) else ''})") from error


def _progress_bar(total, initial: int, enabled: bool):
    if not enabled:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, initial=initial, unit="frame", file=sys.stderr, dynamic_ncols=True, desc="streaming",
                leave=True)


def _frame_name(frame, used: set) -> str:
    """The frame's own name, or with its index when an earlier frame took it (two folders' frame_0001)."""
    name = frame.name if frame.name not in used else f"{frame.name}_{frame.index:06d}"
    used.add(name)
    return name


def stream(run: Run, start: StreamStart | None = None, progress: bool = True,
           checkpoint_every: int | None = None, on_frame=None) -> StreamResult:
    """Stream the frames from ``start`` (default: frame 0 of a fresh state), writing each as it is produced and,
    every ``checkpoint_every`` frames, a resume point. Never raises: what stopped it is in the result.
    on_frame: called as ``on_frame(k, frame, outputs, stats, latency_ms)`` once each frame's outputs are on the
    host (``viewer.LiveView``, the live view of ``run --rerun``)."""
    import jax
    import jax.numpy as jnp

    start = start or StreamStart()
    o, plan, cfg = run.plan.options, run.plan, run.loaded.cfg
    writer = out.Writer(done=list(start.done))
    latencies, read_ms, totals = list(start.latencies), list(start.read_ms), start.totals
    used_names = {record.name for record in start.done}
    first = len(start.done)
    capacity_tokens = run.summary["cache"]["capacity_tokens_per_layer"]
    compile_s, error, frames = None, None, None
    bar = _progress_bar(run.opened.n_frames, first, progress)
    try:
        device = jax.devices()[0]
        params, state = _allocate(run, lambda: start.state if start.state is not None else run.plan.make_state(),
                                  device)
        run.summary["cache"]["bytes"] = cache_bytes_by_part(state)
        run.summary["cache"]["camera_capacity_frames"] = int(state.camera.valid.shape[-1]) // cfg.camera_iterations
        tracker = None
        if run.track_points is not None:
            from evict3r_jax.runner import tracking

            if first != 0:
                raise RunError("option --track: a tracked run cannot continue from a resume point")
            tracker = tracking.Tracker.start(params, cfg, run.opened.image_size, run.track_points, o.track_mode)
        step_fn = jitted_step(cfg, o.camera_mode, plan.policy,  # collect only when tracking (tests patch this)
                              **({"collect": cfg.collected_layers} if tracker is not None else {}))
        # Read ahead on a thread: the next frame is decoded while this one steps (read_ms: the wait for it).
        frames = eio.read_ahead(eio.iter_frames(run.opened.source, mode=o.mode, target=o.size, stride=o.stride,
                                                max_frames=o.max_frames, start=first))
        for k in itertools.count(first):
            read_start = time.perf_counter()
            frame = next(frames, None)
            if frame is None:
                break
            if plan.policy == "none" and k >= plan.capacity_frames:
                raise RunError(f"option --capacity-frames {plan.capacity_frames}: frame {k} of "
                               f"{run.opened.source.description} does not fit the cache (nothing is evicted yet); "
                               f"pass --max-frames {plan.capacity_frames} or a larger --capacity-frames")
            pixels = jnp.asarray(frame.image, jnp.float32)
            read_ms.append((time.perf_counter() - read_start) * 1e3)
            if k == first and hasattr(step_fn, "lower"):
                compile_start = time.perf_counter()
                step_fn = step_fn.lower(params, state, pixels).compile()
                compile_s = time.perf_counter() - compile_start
                hardware.release_free_heap()  # the compiler's freed memory, before the stream's buffers grow
                logger.info("compiled the step in %.1f s", compile_s)
            step_start = time.perf_counter()
            outputs, state = step_fn(params, state, pixels)
            if tracker is not None:  # the tracker reads only the step's collected layers
                outputs.update(tracker(outputs.pop("layers"), k == 0))
            outputs = jax.device_get(outputs)
            latencies.append((time.perf_counter() - step_start) * 1e3)
            last_stats = out.stats_to_host(outputs.pop("stats", {}))
            totals.add(last_stats)
            writer.submit(out.write_frame, run.out_dir, _frame_name(frame, used_names), frame, outputs)
            if on_frame is not None:
                on_frame(k, frame, outputs, last_stats, latencies[-1])
            if checkpoint_every and (k + 1) % checkpoint_every == 0:
                writer.flush()  # a point counts only frames that are on disk
                resume_lib.save_point(run.out_dir, state, progress_record(run, writer.done, latencies, read_ms,
                                                                          totals, checkpoint_every))
            if bar is not None:
                valid = int(np.max(last_stats["valid_tokens"])) if "valid_tokens" in last_stats else 0
                bar.set_postfix_str(f"{latencies[-1]:.0f} ms/frame, cache {valid}/{capacity_tokens} tokens "
                                    f"({100 * valid / capacity_tokens:.0f}%)", refresh=False)
                bar.update(1)
    except BaseException as caught:  # noqa: BLE001 - includes KeyboardInterrupt; re-raised by finish()
        error = caught
    finally:
        if frames is not None:
            frames.close()  # stops the reader thread (an error or Ctrl-C can end the loop early)
        if bar is not None:
            bar.close()
        try:
            writer.drain(raise_error=False)
        except BaseException as caught:  # noqa: BLE001 - a second Ctrl-C while draining
            error = error or caught
        if writer.failed is not None and error is None:
            error = writer.failed
    return StreamResult(writer.done, latencies, read_ms, totals, compile_s, error)


def progress_record(run: Run, done: list, latencies, read_ms, totals: out.StatsTotals,
                    checkpoint_every: int) -> dict:
    """A resume point's record: the run's options and identity, and what the stream has done."""
    n = len(done)
    return {
        "frames_done": n, "checkpoint_every": checkpoint_every,
        "next_source_index": done[-1].source_index + run.plan.options.stride if done else 0,
        "options": run.plan.options.as_dict(), "example": run.example, **run.identity(),
        "done": [record.as_dict() for record in done], "latencies": latencies[:n], "read_ms": read_ms[:n],
        "totals": totals.as_dict(),
    }


def finish(run: Run, result: StreamResult) -> dict:
    """Write the files made from all frames written and the final summary; re-raise what stopped the stream
    (with the summary attached as ``error.summary``)."""
    import jax

    summary, done, error = run.summary, result.done, result.error
    completed = error is None
    summary.update(completed=completed, stopped_at=None if completed else len(done), frames=len(done),
                   status="completed" if completed else "stopped")
    if error is not None:
        summary["error"] = _error_text(error)
        logger.error("the stream stopped at frame %d: %s; keeping the %d frames before it", len(done),
                     summary["error"], len(done))
        point = resume_lib.latest_point(run.out_dir)
        if point is not None:
            frames = resume_lib.read_record(point)["frames_done"]
            summary["resume"] = {"point": str(point), "frames": frames,
                                 "command": f"evict3r-jax run --resume {run.out_dir}"}
            logger.error("continue from frame %d with: evict3r-jax run --resume %s", frames, run.out_dir)
    elif resume_lib.latest_point(run.out_dir) is not None:
        resume_lib.remove_points(run.out_dir)
    conf_percentile, conf_threshold = point_filter(run.plan.options)
    o = run.plan.options
    folder_gone = not (run.out_dir / out.FRAMES_DIR).is_dir()  # writing the finals would make a new, empty one
    if folder_gone:
        logger.error("the output folder %s was removed during the run: nothing more is written", run.out_dir)
        summary["outputs"] = {}
    else:
        out.write_finals(run.out_dir, done, summary, run.opened.image_size, conf_percentile, conf_threshold,
                         o.max_points, o.glb)
    if run.track_points is not None and done and not folder_gone:
        from evict3r_jax.runner import tracking

        try:
            summary["outputs"].update(tracking.write_tracks(run.out_dir, done, run.track_points))
        except Exception as failure:  # noqa: BLE001 - as the other finals: reported, never losing the rest
            logger.error("could not write %s: %s", tracking.TRACKS_NPZ, failure)
            summary.setdefault("output_errors", []).append(f"{tracking.TRACKS_NPZ}: {type(failure).__name__}: "
                                                           f"{failure}")
    if run.example is not None and done:
        try:
            summary["example_metrics"] = example_metrics(run.example, done)
            if run.track_points is not None and "tracks_npz" in summary.get("outputs", {}):
                summary["example_metrics"]["tracks"] = example_track_metrics(
                    run.example, done, run.out_dir / summary["outputs"]["tracks_npz"])
        except Exception as failure:  # noqa: BLE001 - a report, never a reason to lose the run's files
            logger.error("could not score the example against its ground truth: %s", failure)
            summary.setdefault("output_errors", []).append(f"example_metrics: {type(failure).__name__}: {failure}")
    out.finish_summary(summary, done, result.latencies, result.read_ms, result.totals, result.compile_s,
                       jax.devices()[0], run.started_at, run.out_dir)
    try:  # atomic: a full disk keeps the summary written at the start ("completed": false), never half a file
        if not folder_gone:
            eio.write_json(run.out_dir / out.SUMMARY_JSON, summary)
    except OSError as failure:
        logger.error("could not write %s: %s", run.out_dir / out.SUMMARY_JSON, failure.strerror or failure)
        summary["outputs"].pop("summary", None)  # what the CLI's last line lists as kept
        error = error or failure
    if error is not None:
        error.summary = summary
        raise error
    return summary


def _error_text(error: BaseException) -> str:
    if isinstance(error, KeyboardInterrupt):
        return "interrupted (KeyboardInterrupt)"
    text = str(error)
    return f"{type(error).__name__}: {text}" if not isinstance(error, eio.InputError) else text


def run_stream_to_dir(input: str | os.PathLike, out_dir: str | os.PathLike, *, model: LoadedModel | None = None,
                      progress: bool = True, checkpoint_every: int | None = None, example: dict | None = None,
                      on_frame=None, overwrite: bool = False, **options) -> dict:
    """Stream ``input`` (a folder of images, a glob, an image or a video) into ``out_dir``; returns the summary.

    options: the fields of ``RunOptions`` (checkpoint, preset, size, policy, budget, ...).
    model: an already loaded ``LoadedModel`` (e.g. from ``load_model``) instead of options' checkpoint/preset.
    checkpoint_every: save a resume point every this many frames (``resume_stream`` continues from it).
    example: for ``run_example``: what to record about the generated input.
    on_frame: a per-frame hook, as ``stream``'s (e.g. ``viewer.LiveView("scene.rrd")``).
    overwrite: replace the outputs of an earlier run in ``out_dir`` (without it such a folder is refused).
    See the package docstring for what is written and what happens when the stream stops early.
    """
    if checkpoint_every is not None and (int(checkpoint_every) != checkpoint_every or checkpoint_every < 1):
        raise RunError(f"option --checkpoint-every {checkpoint_every}: must be an integer >= 1")
    if checkpoint_every is not None and options.get("track") is not None:
        raise RunError("option --track: resume points do not hold the tracker's state yet; leave out "
                       "--checkpoint-every to track")
    run = set_up(input, out_dir, RunOptions(**options), model, example, overwrite=overwrite)
    return finish(run, stream(run, progress=progress, checkpoint_every=checkpoint_every, on_frame=on_frame))


def _completed(out_dir: Path) -> bool:
    """Whether ``out_dir`` holds a finished run (its summary.json, readable, says "completed": true)."""
    try:
        return bool(eio.read_json(out_dir / out.SUMMARY_JSON).get("completed"))
    except (OSError, ValueError, AttributeError):
        return False


def resume_stream(out_dir: str | os.PathLike, *, input: str | os.PathLike | None = None,
                  model: LoadedModel | None = None, progress: bool = True, checkpoint_every: int | None = None,
                  on_frame=None, **given) -> dict:
    """Continue the run in ``out_dir`` from its last resume point; the result equals an uninterrupted run's.

    given: options the caller states (the CLI passes those on its command line); one that decides the results
    (model, policy, budget, input, ...) with another value than the saved run's is refused, listing every
    difference; output-only ones (the point-cloud filter, --glb) may change.
    """
    out_dir = Path(out_dir).expanduser()
    point = resume_lib.latest_point(out_dir)
    if point is None:
        if _completed(out_dir):  # a finished run's resume points are removed
            raise RunError(f"option --resume {out_dir}: that run is complete (summary.json says so); nothing to "
                           "continue")
        raise RunError(f"option --resume {out_dir}: no resume point in {resume_lib.resume_dir(out_dir)} (a run "
                       "saves them with --checkpoint-every K)")
    record = resume_lib.read_record(point)
    saved = RunOptions(**record["options"])
    differences = resume_lib.option_differences(saved, given)
    if input is not None and str(Path(input).expanduser().resolve()) != record["input"]["path"]:
        differences.append(f"input: saved {record['input']['path']!r}, given {str(input)!r}")
    if differences:
        raise RunError(_refusal(out_dir, differences))
    options = dataclasses.replace(saved, **{k: v for k, v in given.items() if k in OUTPUT_ONLY_OPTIONS})
    run = set_up(record["input"]["path"], out_dir, options, model, record["example"],
                 expect={"input": record["input"], "model": record["model"]})
    start = StreamStart(resume_lib.load_state(point, run.abstract_state),
                        [out.FrameRecord.read_back(out_dir, saved_frame) for saved_frame in record["done"]],
                        record["latencies"], record["read_ms"], out.StatsTotals.from_dict(record["totals"]))
    out.remove_partial_writes(out_dir)
    run.summary["resumed"] = {"from_frame": record["frames_done"], "point": str(point)}
    logger.info("resuming at frame %d from %s", record["frames_done"], point)
    every = checkpoint_every if checkpoint_every is not None else record["checkpoint_every"]
    return finish(run, stream(run, start, progress, every, on_frame))


def _refusal(out_dir: Path, differences: list[str]) -> str:
    return (f"option --resume {out_dir}: the saved run differs from this one; leave these out or give the saved "
            "values:\n  " + "\n  ".join(differences))


def _refuse_other_identity(out_dir: Path, expect: dict, now: dict) -> None:
    differences = (resume_lib.identity_differences(expect["input"], now["input"], "input")
                   + resume_lib.identity_differences(expect["model"], now["model"], "model"))
    if differences:
        raise RunError(_refusal(out_dir, differences))


# ----------------------------------------------------------------------------------------------------
# The built-in example
# ----------------------------------------------------------------------------------------------------


def example_size(size: int = eio.DEFAULT_TARGET_SIZE) -> tuple[int, int]:
    """(width, height) of the example at a model input width: 4:3 like 518x392, so crop mode keeps it as is."""
    return size, max(14, eio.round_to_patch_multiple(size * 392 / 518))


def default_run_size(model: LoadedModel | None = None, checkpoint=None, preset: str | None = None,
                     random_weights: bool = False, track: bool = False) -> int:
    """The model input width without --size: the shipped weights' training width (112) when they are used (they
    are worse on frames of another size), else upstream's 518."""
    from evict3r_jax import pretrained

    if model is not None:
        name = model.pretrained
    else:
        name = shipped_weights(checkpoint, preset, random_weights, track)
    return pretrained.image_size(name)[0] if name is not None else eio.DEFAULT_TARGET_SIZE


EXAMPLE_METRICS_PROTOCOL = (
    "the streamed depth and extrinsics against the example's ground truth, as evict3r_jax.train.evaluate: depth "
    "Abs Rel and delta<1.25 after one L1-optimal scale for the whole sequence; ATE after a Sim(3) alignment of the "
    "camera centres (room units, metres), also as % of the ground-truth path length (null when undefined)")


def example_metrics(example_info: dict, done: list) -> dict:
    """Depth and pose accuracy of the frames ``done`` against the example's ground truth (``prepare_example``'s
    record): abs_rel, delta_1.25, ate, path_length, ate_pct_path (None where not a number) and the frames scored.

    Reads each frame's depth and extrinsic back from its npz (the ground truth's frame of each is its source
    index), so nothing of the stream is kept in memory for it."""
    from evict3r_jax.train.evaluate import sequence_metrics

    truth = eio.read_frame_npz(example_info["ground_truth"]["npz"])
    indices = [record.source_index for record in done]
    depths, extrinsics = [], []
    for record in done:
        with np.load(record.npz) as data:
            depths.append(np.asarray(data["depth"], np.float32).reshape(data["depth"].shape[:2]))
            extrinsics.append(np.asarray(data["extrinsic"], np.float64))
    gt_depth = truth["depth"][indices]
    if depths[0].shape != gt_depth.shape[1:]:
        raise RunError(f"the model's frames are {depths[0].shape[1]}x{depths[0].shape[0]}, the example's "
                       f"{gt_depth.shape[2]}x{gt_depth.shape[1]} (--mode pad?)")
    metrics = sequence_metrics(np.stack(depths), np.stack(extrinsics), gt_depth, truth["extrinsic"][indices])
    metrics = {key: (float(value) if np.isfinite(value) else None) for key, value in metrics.items()}
    return {**metrics, "frames": len(done), "protocol": EXAMPLE_METRICS_PROTOCOL}


def example_track_metrics(example_info: dict, done: list, tracks_npz: Path) -> dict:
    """The written tracks against the example's ground-truth tracks (``track_truth``, from its depth and
    cameras), scored as ``train.track_eval`` scores them: pixel errors of the visible points of frames 1..,
    the share within 1/2/4/8 px, and the visibility accuracy."""
    from evict3r_jax import track_truth
    from evict3r_jax.train import track_eval

    truth = eio.read_frame_npz(example_info["ground_truth"]["npz"])
    indices = [record.source_index for record in done]
    seq = track_truth.SequenceCameras(depths=truth["depth"][indices], extrinsics=truth["extrinsic"][indices],
                                      intrinsics=truth["intrinsic"][indices])
    with np.load(tracks_npz) as written:
        tracks, vis, queries = written["tracks"], written["vis"], written["query_points"]
    gt = track_truth.ground_truth_tracks(seq, queries)
    scores = track_eval.summarise(*track_eval.errors(tracks, vis, gt))
    return {key: (value if np.isfinite(value) else None) for key, value in scores.items()}  # JSON: no NaN


def prepare_example(out_dir: str | os.PathLike, n_frames: int = 16, size: int = eio.DEFAULT_TARGET_SIZE) -> dict:
    """Write the built-in synthetic sequence (frames and ground truth) into ``out_dir/input``."""
    from evict3r_jax import example

    if int(n_frames) != n_frames or n_frames < 1:
        raise RunError(f"option --example-frames {n_frames}: must be an integer >= 1")
    if int(size) != size or size < 14 or size % 14:
        raise RunError(f"option --size {size}: must be a positive multiple of 14 (the patch size)")
    folder = Path(out_dir).expanduser() / out.EXAMPLE_INPUT_DIR
    files = example.write_example(folder, n_frames, example_size(size))
    return {
        "generator": "evict3r_jax.example", "n_frames": n_frames, "size": list(example_size(size)),
        "folder": str(folder),
        "ground_truth": {"npz": str(files.ground_truth_npz), "json": str(files.ground_truth_json),
                         "trajectory_tum": str(files.trajectory_tum)},
    }


def run_example(out_dir: str | os.PathLike, n_frames: int = 16, size: int | None = None, overwrite: bool = False,
                **kwargs) -> dict:
    """Write the example into ``out_dir/input`` and stream it into ``out_dir`` (kwargs as run_stream_to_dir); the
    summary's ``example_metrics`` scores the run against the example's ground truth.

    size: the model input width the example is rendered at (4:3, ``example_size``); default: 112 (112x84, what
    they were trained on) with the shipped weights, 518 with a checkpoint or random weights.
    """
    out_dir = Path(out_dir).expanduser()
    if out_dir.exists() and not out_dir.is_dir():
        raise RunError(f"option --out: {out_dir} exists and is not a directory")
    if size is None:
        size = default_run_size(kwargs.get("model"), kwargs.get("checkpoint"), kwargs.get("preset"),
                                bool(kwargs.get("random_weights")), kwargs.get("track") is not None)
    fields = {f.name for f in dataclasses.fields(RunOptions)}
    check_options(RunOptions(**{k: v for k, v in kwargs.items() if k in fields}, size=size))  # before writing
    if kwargs.get("model") is None:  # the weights' options too (a preset without shipped weights, a bad hf: name)
        resolve_config(kwargs.get("checkpoint"), kwargs.get("preset"), bool(kwargs.get("random_weights")),
                       track=kwargs.get("track") is not None)
    earlier = out.refuse_earlier_run(out_dir, overwrite, (*out.RUN_OUTPUTS, out.EXAMPLE_INPUT_DIR))
    out.clear_outputs(earlier)
    info = prepare_example(out_dir, n_frames, size)
    return run_stream_to_dir(info["folder"], out_dir, size=size, example=info, **kwargs)

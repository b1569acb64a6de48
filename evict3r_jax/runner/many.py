"""Several inputs of one frame size streamed together: ``evict3r-jax run IN1 IN2 ... --out DIR``.

    summaries = run_many(["a/", "b.mp4"], "out", budget="0.3")   # out/a/, out/b/: each as `run IN --out` writes it

Each input is a member of one compiled program (``sweep.make_sweep_step`` with independent frames, the members
layout: every member keeps its own cache plan, so inputs of different lengths keep their own fractional budgets);
one step advances every member by its next frame. A member whose input has ended is fed its last frame again and
its outputs are dropped, so shorter inputs finish early and the others go on. Each member's folder holds what a
run of that input alone writes (frames, depth, point cloud, trajectory, summary).
"""

from __future__ import annotations

import itertools
import logging
import sys
import time
from pathlib import Path
from typing import Sequence

from evict3r_jax import io as eio
from evict3r_jax.runner import outputs as out
from evict3r_jax.runner.models import load_model
from evict3r_jax.runner.options import RunError, RunOptions, check_options, resolve_options
from evict3r_jax.runner.pipeline import Run, StreamResult, _allocate, _frame_name, finish, set_up
from evict3r_jax.runner.plan import cache_bytes_by_part, open_input
from evict3r_jax.trees import tree_bytes

logger = logging.getLogger("evict3r_jax.runner")

UNSUPPORTED = {"track": "--track", "resume": "--resume", "checkpoint_every": "--checkpoint-every",
               "rerun": "--rerun"}


def read_input_list(path: str | Path) -> list[str]:
    """The inputs of ``--inputs FILE``: one per line; blank lines and ``#`` comments skipped."""
    try:
        lines = Path(path).expanduser().read_text(encoding="utf-8").splitlines()
    except OSError as error:
        raise RunError(f"option --inputs {path}: cannot read it ({error.strerror or error})") from None
    inputs = [line.strip() for line in lines if line.strip() and not line.strip().startswith("#")]
    if not inputs:
        raise RunError(f"option --inputs {path}: the file names no input")
    return inputs


def member_folders(inputs: Sequence[str], out_dir: str | Path) -> list[Path]:
    """OUT/<name of each input> (a folder's name, a video's or image's stem), made unique with _2, _3, ..."""
    used: dict[str, int] = {}
    folders = []
    for text in inputs:
        path = Path(str(text).rstrip("/"))
        name = (path.name if path.is_dir() else path.stem) or "input"
        used[name] = used.get(name, 0) + 1
        folders.append(Path(out_dir).expanduser() / (name if used[name] == 1 else f"{name}_{used[name]}"))
    return folders


def run_many(inputs: Sequence[str], out_dir: str | Path, *, progress: bool = True, overwrite: bool = False,
             **options) -> list[dict]:
    """Stream every input into its own folder under ``out_dir`` as members of one program; returns the
    summaries in input order. RunError (before anything is written) for inputs of different frame sizes."""
    if len(inputs) < 2:
        raise RunError("run_many streams two or more inputs; for one, use run_stream_to_dir")
    for key, flag in UNSUPPORTED.items():
        if options.pop(key, None):
            raise RunError(f"option {flag}: not with several inputs; run each input alone for it")
    run_options = RunOptions(**options)
    check_options(run_options)
    loaded = load_model(run_options.checkpoint, run_options.preset, run_options.cache_dir, run_options.seed,
                        run_options.random_weights)
    folders = member_folders(inputs, out_dir)
    resolved = resolve_options(run_options)
    sizes = {text: open_input(text, resolved).image_size for text in inputs}  # every input before any folder
    if len(set(sizes.values())) > 1:
        listed = ", ".join(f"{text} {w}x{h}" for text, (w, h) in sizes.items())
        raise RunError(f"several inputs stream as one program only at one frame size: {listed}; run the others "
                       "separately or pass --size")
    runs = [set_up(text, folder, run_options, loaded, overwrite=overwrite) for text, folder in zip(inputs, folders)]
    results = stream_many(runs, progress)
    summaries, failure = [], None
    for run, result in zip(runs, results):
        try:
            summaries.append(finish(run, result))
        except BaseException as error:  # noqa: BLE001 - every member's finals first, the first error after
            summaries.append(getattr(error, "summary", None))
            failure = failure or error
    if failure is not None:
        raise failure
    return summaries


def stream_many(runs: list[Run], progress: bool = True) -> list[StreamResult]:
    """Stream ``runs`` (set up on one model and frame size) in lockstep through one compiled program."""
    import jax
    import jax.numpy as jnp

    from evict3r_jax import hardware, sweep

    first = runs[0]
    o, cfg = first.plan.options, first.loaded.cfg
    writers = [out.Writer() for _ in runs]
    latencies = [[] for _ in runs]
    read_ms = [[] for _ in runs]
    totals = [out.StatsTotals() for _ in runs]
    used_names = [set() for _ in runs]
    compile_s, error = None, None
    sources = []
    bar = None
    try:
        device = jax.devices()[0]
        stacked = _stacking(runs)   # None: members layout; else (mesh, capacity tokens, camera capacity frames)
        make = ((lambda run: run.plan.make_state()) if stacked is None else
                (lambda run: run.plan.make_state(capacity_tokens=stacked[1], camera_capacity_frames=stacked[2])))
        # One model: its parameters once for all; every member's state inside the out-of-memory message's reach.
        params, states = _allocate(runs[0], lambda: tuple(make(run) for run in runs), device,
                                   cache_bytes=sum(tree_bytes(run.abstract_state) for run in runs))
        for run, state in zip(runs, states):
            run.summary["cache"]["bytes"] = cache_bytes_by_part(state)
        if stacked is not None:
            mesh = stacked[0]
            states, params = sweep.shard_sweep(sweep.stack(states), mesh), sweep.replicate(params, mesh)
        step_fn = sweep.make_sweep_step(cfg, first.plan.policy, camera_mode=o.camera_mode, independent_frames=True)
        sources = [eio.read_ahead(eio.iter_frames(run.opened.source, mode=o.mode, target=o.size, stride=o.stride,
                                                  max_frames=o.max_frames)) for run in runs]
        if progress:
            from tqdm.auto import tqdm

            total = sum(run.opened.n_frames or 0 for run in runs) or None
            bar = tqdm(total=total, unit="frame", file=sys.stderr, dynamic_ncols=True, desc="streaming")
        ended = [False] * len(runs)
        held = [None] * len(runs)   # each member's last frame: what it is fed once its input has ended
        for k in itertools.count():
            read_start = time.perf_counter()
            frames = [None if ended[i] else next(source, None) for i, source in enumerate(sources)]
            if k == 0 and any(frame is None for frame in frames):
                raise RunError("an input yielded no frame")
            ended = [frame is None for frame in frames]
            if all(ended):
                break
            for i, frame in enumerate(frames):
                if frame is None:
                    continue
                held[i] = frame
                read_ms[i].append((time.perf_counter() - read_start) * 1e3)
                if runs[i].plan.policy == "none" and k >= runs[i].plan.capacity_frames:
                    raise RunError(f"option --capacity-frames {runs[i].plan.capacity_frames}: frame {k} of "
                                   f"{runs[i].opened.source.description} does not fit the cache (nothing is "
                                   "evicted yet); pass a larger --capacity-frames or --max-frames")
            pixels = jnp.stack([jnp.asarray(frame.image, jnp.float32) for frame in held])
            if k == 0:
                compile_start = time.perf_counter()
                step_fn = step_fn.lower(params, states, pixels).compile()
                compile_s = time.perf_counter() - compile_start
                hardware.release_free_heap()
                logger.info("compiled the step of %d inputs in %.1f s", len(runs), compile_s)
            step_start = time.perf_counter()
            outputs, states = step_fn(params, states, pixels)
            outputs = jax.device_get(outputs)
            latency = (time.perf_counter() - step_start) * 1e3
            for i, frame in enumerate(frames):
                if frame is None:  # this input has ended: its member's outputs are dropped
                    continue
                member = jax.tree_util.tree_map(lambda x: x[i], outputs)
                latencies[i].append(latency)
                stats = out.stats_to_host(member.pop("stats", {}))
                totals[i].add(stats)
                writers[i].submit(out.write_frame, runs[i].out_dir, _frame_name(frame, used_names[i]), frame,
                                  member)
            if bar is not None:
                bar.update(sum(not e for e in ended))
    except BaseException as caught:  # noqa: BLE001 - re-raised by finish()
        error = caught
    finally:
        for source in sources:
            source.close()
        if bar is not None:
            bar.close()
        for writer in writers:
            try:
                writer.drain(raise_error=False)
            except BaseException as caught:  # noqa: BLE001 - a second Ctrl-C while draining
                error = error or caught
    return [StreamResult(writer.done, latencies[i], read_ms[i], totals[i], compile_s,
                         error or writer.failed) for i, writer in enumerate(writers)]


def _stacking(runs: list[Run]):
    """None for the members layout (one device); with several devices (mesh, capacity, camera capacity): the
    members stacked at the largest cache and camera-cache capacities (extra slots are masked: the outputs stay
    the same) over as many devices as divide the member count. Members whose states then still differ in shape
    stay in the members layout. Decided from the states' shapes alone: nothing is allocated here."""
    import jax

    from evict3r_jax import sweep

    devices = jax.devices()
    count = max(d for d in range(1, min(len(devices), len(runs)) + 1) if len(runs) % d == 0)
    if count == 1:
        return None
    capacity = max(int(run.abstract_state.kv.valid.shape[-1]) for run in runs)
    iterations = runs[0].loaded.cfg.camera_iterations
    camera = max(int(run.abstract_state.camera.valid.shape[-1]) // iterations for run in runs)
    shapes = {tuple(leaf.shape for leaf in jax.tree_util.tree_leaves(jax.eval_shape(
        lambda run=run: run.plan.make_state(capacity_tokens=capacity, camera_capacity_frames=camera))))
        for run in runs}
    if len(shapes) != 1:
        logger.info("several inputs: their states differ beyond the capacities; members layout on one device")
        return None
    logger.info("several inputs: stacked at %d tokens per layer over %d devices", capacity, count)
    return sweep.sweep_mesh(devices[:count]), capacity, camera


__all__ = ["member_folders", "read_input_list", "run_many", "stream_many"]

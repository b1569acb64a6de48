"""The paper's benchmarks end to end: datasets -> streamed model -> metrics -> paper-style tables.

    evict3r-jax eval video-depth --data ROOT --checkpoint CKPT --policy evict3r --budgets 0.5,0.3,0.1 --out DIR
    evict3r-jax eval recon --data ROOT --checkpoint CKPT --densities 8x,10x --out DIR
    evict3r-jax eval pose --fake-data --out DIR            # a generated fake tree, random tiny weights

or from Python::

    from evict3r_jax.eval import runner
    results = runner.run_eval("video-depth", "data/eval", params=params, cfg=cfg, budgets=[0.5, 0.3], out_dir="out")

Tasks, datasets (folders under the data root: ``datasets.DATASET_DIRS``) and what each streams:

=============  ================  ==============================================  ===========================
task           datasets          model input (the readers' loaders)              metric (module)
=============  ================  ==============================================  ===========================
video-depth    sintel, kitti     every frame, long side 518, *resized* to x14    depth head -> depth_metrics
recon          7scenes, nrgbd    frames ``[::kf_every]`` per density, 518x392    world_points -> recon_metrics
pose           sintel, tum       every frame, long side 518, *centre-cropped*    pose_enc -> pose_metrics
=============  ================  ==============================================  ===========================

For every sequence the runner streams the frames once with the full cache (policy ``"none"``, capacity = the
sequence length T) and once through ONE batched sweep of every budget of the policy (``sweep.init_sweep`` +
``sweep.make_sweep_step``: one compiled step, a leading budget axis in its outputs; on the CPU its members
are stepped one after another at their own capacities, elsewhere vmapped at the largest, see ``sweep.py``). A
budget is a fraction P of the sequence's full cache (the paper's semantics, ``Budget.fraction(P, T)`` with this
sequence's T), a token budget ("2000tok", per layer on average) or a byte budget ("512MB", the whole KV cache). The camera-trunk cache holds
all T frames in every run (upstream never evicts it). Per-sequence metrics are averaged per dataset as upstream
does: pixel-weighted for video depth, unweighted means for reconstruction and pose. Pose sequences whose
trajectory cannot be aligned (``pose_metrics.DegenerateAlignmentError``) are skipped, per method, and counted.

Also measured, per method and dataset: KV-cache bytes allocated (the method's own plan, and the sweep's shared
capacity, from ``cache.cache_bytes`` of one un-stacked state), bytes actually used (the most slots held at once,
the incoming frame included, times bytes per slot), the mean and median wall time per frame until its outputs are
ready (the first, compiling step of every stream excluded; in a sweep, one step serves every budget; with
``timing="separate"`` every budget is also streamed alone, on its own plan, for its own latency), and the process
peak RSS after each run. Tables are written by :mod:`evict3r_jax.eval.tables`.

A fractional budget below frame 0's tokens (never evicted by ``evict3r``; the set-up refuses such a budget) is
raised to exactly frame 0's tokens for that sequence and counted ("clamped"): at 1x reconstruction densities
(2-5 frames) P=0.1 is less than one frame.
"""

from __future__ import annotations

import argparse
import json
import logging
import platform
import resource
import sys
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import jax
import numpy as np

from evict3r_jax import cache, stream, sweep
from evict3r_jax import io as eio
from evict3r_jax.budgets import Budget, bytes_per_slot, plan_cache
from evict3r_jax.eval import datasets as ds
from evict3r_jax.eval import depth_metrics, distributed, pose_metrics, recon_metrics, records, tables
from evict3r_jax.eviction import POLICIES, get_policy

logger = logging.getLogger(__name__)

PROG = "evict3r-jax eval"
EXIT_OK, EXIT_ERROR, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130
FULL_CACHE = "full cache"
DEFAULT_BUDGETS = (0.5, 0.3, 0.1)
DEFAULT_TEMP = 1.5
DEFAULT_POLICY = "evict3r"
TIMINGS = ("sweep", "separate")
FAKE_DATA_DIR = "fake_data"

TASK_DATASETS = {
    "video-depth": ("sintel", "kitti"),
    "recon": ("7scenes", "nrgbd"),
    "pose": ("sintel", "tum"),
}
# What each task reads from the step's outputs.
TASK_OUTPUT = {"video-depth": "depth", "recon": "world_points", "pose": "pose_enc"}


class EvalError(ValueError):
    """A problem with the evaluation's options (budgets, datasets, densities); the message names it."""


# ----------------------------------------------------------------------------------------------------
# What to evaluate: datasets, densities and sequences
# ----------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Group:
    """The sequences of one dataset (at one density, for reconstruction) under the data root."""

    task: str
    dataset: str
    density: str | None
    root: Path
    sequences: tuple[str, ...]

    @property
    def label(self) -> str:
        return self.dataset if self.density is None else f"{self.dataset}@{self.density}"


def _check_task(task: str) -> None:
    if task not in TASK_DATASETS:
        raise EvalError(f"unknown task {task!r}; choose one of {', '.join(TASK_DATASETS)}")


def _datasets_for(task: str, datasets: Sequence[str] | None) -> list[str]:
    if datasets is None:
        return list(TASK_DATASETS[task])
    chosen = [name.strip().lower() for name in datasets if name.strip()]
    unknown = [name for name in chosen if name not in TASK_DATASETS[task]]
    if unknown or not chosen:
        raise EvalError(f"option --datasets: {', '.join(unknown) or '(none)'} not part of task {task}; "
                        f"choose from {', '.join(TASK_DATASETS[task])}")
    return list(dict.fromkeys(chosen))


def _densities_for(dataset: str, densities) -> list[str]:
    """Density names of a reconstruction dataset: all (by decreasing stride) or those requested that apply."""
    strides = ds.RECON_KEYFRAME_STRIDES[dataset]
    if densities is None:
        return sorted(strides, key=lambda name: -strides[name])
    wanted = densities.get(dataset, []) if isinstance(densities, dict) else list(densities)
    return [name for name in wanted if name in strides]


def _list_sequences(task: str, dataset: str, root: Path) -> list[str]:
    if task == "recon":
        return ds.list_recon_sequences(dataset, root)
    if dataset == "sintel":
        return ds.list_sintel_sequences(root, "video_depth" if task == "video-depth" else "pose")
    if dataset == "kitti":
        return ds.list_kitti_sequences(root)
    if dataset == "tum":
        return ds.list_tum_sequences(root)
    raise EvalError(f"no reader for dataset {dataset!r} in task {task}")  # pragma: no cover


def plan_eval(task: str, data_root: str | Path, datasets: Sequence[str] | None = None, densities=None,
              max_sequences: int | None = None) -> list[Group]:
    """The (dataset, density) groups of a task and their sequences, checking every dataset's layout first.

    Args:
        datasets: subset of the task's datasets (default: all of them).
        densities: reconstruction densities: a list of names, each used by the datasets that have it
            ("1x" both, "2x"/"8x" 7-Scenes, "2.5x"/"10x" NRGBD), or {dataset: [names]}; default all.
        max_sequences: keep the first N sequences of each dataset (sorted as the readers list them).
    Raises:
        datasets.DatasetLayoutError: naming the missing folder or file (the reader's message).
        EvalError: unknown dataset or density.
    """
    _check_task(task)
    data_root = Path(data_root).expanduser()
    if not data_root.is_dir():
        raise ds.DatasetLayoutError(f"data root {data_root} does not exist or is not a folder")
    if max_sequences is not None and max_sequences < 1:
        raise EvalError(f"option --max-sequences must be >= 1, got {max_sequences}")
    groups = []
    requested_densities: set[str] = set()
    used_densities: set[str] = set()
    if densities is not None and not isinstance(densities, dict):
        requested_densities = set(densities)
    for dataset in _datasets_for(task, datasets):
        root = data_root / ds.DATASET_DIRS[dataset]
        sequences = _list_sequences(task, dataset, root)
        if max_sequences is not None:
            sequences = sequences[:max_sequences]
        if task != "recon":
            groups.append(Group(task, dataset, None, root, tuple(sequences)))
            continue
        names = _densities_for(dataset, densities)
        if not names:
            raise EvalError(f"option --densities: none of {sorted(requested_densities) or densities} applies to "
                            f"{dataset}; its densities are {', '.join(ds.RECON_KEYFRAME_STRIDES[dataset])}")
        used_densities |= set(names)
        groups += [Group(task, dataset, name, root, tuple(sequences)) for name in names]
    unused = requested_densities - used_densities
    if unused and task == "recon":
        raise EvalError(f"option --densities: {', '.join(sorted(unused))} is no density of the chosen datasets "
                        f"({', '.join(f'{d}: ' + '/'.join(s) for d, s in ds.RECON_KEYFRAME_STRIDES.items())})")
    return groups


@dataclass
class LoadedSequence:
    name: str
    images: np.ndarray          # (T, H, W, 3) float32 in [0, 1]
    data: Any                   # the reader's sequence object


def load_sequence(group: Group, name: str) -> LoadedSequence:
    """A sequence with its model inputs, prepared exactly as the upstream harness prepares them."""
    if group.task == "recon":
        sequence = ds.load_recon_sequence(group.dataset, group.root, name, group.density)
        return LoadedSequence(name, sequence.images, sequence)
    if group.dataset == "sintel":
        loader = ds.load_sintel_depth_sequence if group.task == "video-depth" else ds.load_sintel_pose_sequence
    elif group.dataset == "kitti":
        loader = ds.load_kitti_depth_sequence
    else:
        loader = ds.load_tum_pose_sequence
    sequence = loader(group.root, name)
    return LoadedSequence(name, sequence.images(), sequence)


def evaluate_sequence(group: Group, sequence: LoadedSequence, prediction: np.ndarray) -> dict[str, float]:
    """The task's per-sequence metrics of one method's stacked predictions (T, ...)."""
    data = sequence.data
    if group.task == "video-depth":
        return depth_metrics.evaluate_depth_sequence(prediction, data.gt_depth,
                                                     depth_metrics.DEPTH_PROTOCOLS[group.dataset])
    if group.task == "recon":
        return recon_metrics.evaluate_reconstruction(prediction, data.gt_world_points, data.gt_valid,
                                                     data.cam_to_world[0])
    estimate = pose_metrics.cam_to_world_from_pose_encoding(prediction)
    return pose_metrics.evaluate_trajectory(estimate, data.gt_cam_to_world)


def average_metrics(task: str, per_sequence: list[dict[str, float]]) -> dict[str, float] | None:
    """Upstream's per-dataset average, or None when no sequence was evaluated."""
    if not per_sequence:
        return None
    if task == "video-depth":
        return depth_metrics.average_depth_metrics(per_sequence)
    if task == "recon":
        return recon_metrics.average_recon_metrics(per_sequence)
    return pose_metrics.average_pose_metrics(per_sequence)


# ----------------------------------------------------------------------------------------------------
# Budgets
# ----------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class BudgetSpec:
    """A budget as the user gave it; fractions are resolved per sequence (P of that sequence's T frames)."""

    label: str
    kind: str
    value: float

    def resolve(self, horizon_frames: int) -> Budget:
        if self.kind == "fraction":
            return Budget.fraction(self.value, horizon_frames)
        return Budget(self.kind, self.value)


def budget_label(budget: Budget) -> str:
    if budget.kind == "fraction":
        return f"{budget.value:g}"
    if budget.kind == "tokens":
        return f"{budget.value:g}tok"
    return f"{int(budget.value)}B"


def parse_budgets(budgets) -> list[BudgetSpec]:
    """Budgets from floats (fractions), strings (``Budget.parse``: "0.3", "2000tok", "512MB") or Budgets.

    A ``Budget.fraction`` keeps its P and is re-resolved against each sequence's length.
    """
    if isinstance(budgets, str):
        budgets = [text for text in budgets.split(",") if text.strip()]
    specs = []
    for item in budgets:
        try:
            if isinstance(item, Budget):
                budget = item
                label = budget_label(item)
            elif isinstance(item, (int, float)) and not isinstance(item, bool):
                budget = Budget.fraction(float(item), 1)
                label = f"{float(item):g}"
            else:
                text = str(item).strip()
                budget = Budget.parse(text, horizon_frames=1)
                label = text
        except ValueError as error:
            raise EvalError(f"option --budgets: {item!r}: {error}") from None
        specs.append(BudgetSpec(label, budget.kind, budget.value))
    labels = [spec.label for spec in specs]
    if len(set(labels)) != len(labels):
        raise EvalError(f"option --budgets: repeated budget in {labels}")
    return specs


# ----------------------------------------------------------------------------------------------------
# Streaming
# ----------------------------------------------------------------------------------------------------

_STEP_CACHE: dict[tuple, Callable] = {}


def _step_function(cfg, policy: str, camera_mode: str, sweep_step: bool) -> Callable:
    """The jitted step, made once per (config, policy, camera mode): compiled programs are reused across
    sequences, datasets and tasks of one process whenever the shapes repeat."""
    key = (cfg, policy, camera_mode, sweep_step)
    if key not in _STEP_CACHE:
        _STEP_CACHE[key] = (sweep.make_sweep_step(cfg, policy, camera_mode=camera_mode) if sweep_step
                            else stream.make_step(cfg, policy=policy, camera_mode=camera_mode))
    return _STEP_CACHE[key]


def peak_rss_mib() -> float:
    """Peak resident set size of this process so far (Linux ru_maxrss is KiB; macOS bytes)."""
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / 2**20 if platform.system() == "Darwin" else peak / 1024.0


def _abstract_bytes(abstract_state) -> dict[str, int]:
    """``cache.cache_bytes`` of a state known only by shapes (zero-stride numpy views carry the nbytes)."""
    concrete = jax.tree_util.tree_map(lambda leaf: np.broadcast_to(np.zeros((), leaf.dtype), leaf.shape),
                                      abstract_state)
    return cache.cache_bytes(concrete)


def _kv_bytes(parts: dict[str, int]) -> int:
    return parts["kv_keys_values"] + parts["kv_metadata"] + parts["eviction_scores"]


@dataclass
class StreamRun:
    """One stream of a sequence (a single state, or a sweep with a leading budget axis)."""

    prediction: np.ndarray            # (T, ...) or (B, T, ...)
    valid_before: np.ndarray          # (T, L) or (B, T, L): slots held during each step
    evicted: np.ndarray               # (T, L) or (B, T, L); zeros for the full cache
    frame_ms: list[float]             # per frame, the first (compiling) step excluded


def _stream(step_fn, params, state, images: np.ndarray, output_key: str) -> StreamRun:
    predictions, valid_before, evicted, frame_ms = [], [], [], []
    for index in range(len(images)):
        frame = jax.device_put(images[index])
        start = time.perf_counter()
        out, state = step_fn(params, state, frame)
        out = jax.block_until_ready(out)
        elapsed_ms = 1e3 * (time.perf_counter() - start)
        if index > 0:
            frame_ms.append(elapsed_ms)
        stats = out["stats"]
        predictions.append(np.asarray(out[output_key]))
        valid_before.append(np.asarray(stats["valid_before_eviction"]))
        evicted.append(np.asarray(stats["evicted"]) if "evicted" in stats
                       else np.zeros_like(valid_before[-1]))
    return StreamRun(np.stack(predictions), np.stack(valid_before), np.stack(evicted), frame_ms)


def _budget_axis_first(run: StreamRun) -> StreamRun:
    """A sweep's arrays come out (T, B, ...): move the budget axis first."""
    return StreamRun(np.moveaxis(run.prediction, 1, 0), np.moveaxis(run.valid_before, 1, 0),
                     np.moveaxis(run.evicted, 1, 0), run.frame_ms)


@dataclass
class ResolvedBudget:
    spec: BudgetSpec
    budget: Budget
    clamped: bool
    abstract_state: Any               # jax.eval_shape of the budget's own init_state


def _resolve_budgets(cfg, image_hw, policy: str, specs: list[BudgetSpec], horizon: int, temp: float,
                     camera_frames: int) -> list[ResolvedBudget]:
    """Each budget for this sequence; a fraction below frame 0's (protected) tokens is raised to them."""
    tokens_per_frame = cfg.tokens_per_frame(*image_hw)
    resolved = []
    for spec in specs:
        budget = spec.resolve(horizon)
        clamped = False

        def make(budget=budget):
            return stream.init_state(cfg, image_hw, policy=policy, budget=budget, temp=temp, horizon_frames=horizon,
                                     camera_capacity_frames=camera_frames)

        try:
            abstract = jax.eval_shape(make)
        except ValueError as error:
            try:
                per_layer = plan_cache(cfg, image_hw, budget, cum_dtype=get_policy(policy).cum_dtype).budget_per_layer
            except ValueError:
                per_layer = None
            if spec.kind != "fraction" or per_layer is None or per_layer >= tokens_per_frame:
                raise EvalError(f"budget {spec.label} for a {horizon}-frame sequence at {image_hw[1]}x{image_hw[0]}: "
                                f"{error}") from None
            budget, clamped = Budget.tokens(tokens_per_frame), True
            abstract = jax.eval_shape(lambda: make(budget))
        resolved.append(ResolvedBudget(spec, budget, clamped, abstract))
    return resolved


# ----------------------------------------------------------------------------------------------------
# Accumulating results
# ----------------------------------------------------------------------------------------------------


@dataclass
class MethodAccumulator:
    """One method's results over a group's sequences, folded from their records (``evaluate_job``) in order."""

    method: str
    policy: str
    budget: str | None
    per_sequence: list[dict] = field(default_factory=list)
    metrics: list[dict] = field(default_factory=list)
    frame_ms: list[float] = field(default_factory=list)
    frames: int = 0
    skipped: int = 0
    clamped: int = 0
    kv_alloc_bytes: int = 0
    kv_alloc_sweep_bytes: int = 0
    kv_used_bytes: int = 0
    peak_tokens_per_layer: int = 0
    camera_cache_bytes: int = 0
    peak_rss_mib: float = 0.0
    timing: str = "single"

    def add(self, record: dict) -> None:
        """One sequence's record of this method: ``{"entry", "kv_alloc_bytes", "kv_alloc_sweep_bytes",
        "camera_cache_bytes", "frame_ms", "peak_rss_mib"}``."""
        entry = record["entry"]
        self.per_sequence.append(entry)
        if "metrics" in entry:
            self.metrics.append(entry["metrics"])
        else:
            self.skipped += 1
        self.frames += entry["frames"]
        self.kv_used_bytes = max(self.kv_used_bytes, entry["kv_used_bytes"])
        self.peak_tokens_per_layer = max(self.peak_tokens_per_layer, entry["peak_tokens_per_layer"])
        self.clamped += int(bool(entry.get("clamped")))
        self.kv_alloc_bytes = max(self.kv_alloc_bytes, record["kv_alloc_bytes"])
        self.kv_alloc_sweep_bytes = max(self.kv_alloc_sweep_bytes, record["kv_alloc_sweep_bytes"])
        self.camera_cache_bytes = max(self.camera_cache_bytes, record["camera_cache_bytes"])
        self.frame_ms += record["frame_ms"]
        self.peak_rss_mib = max(self.peak_rss_mib, record["peak_rss_mib"])

    def result(self, task: str) -> dict:
        times = np.asarray(self.frame_ms, dtype=np.float64)
        return {
            "policy": self.policy, "budget": self.budget, "average": average_metrics(task, self.metrics),
            "sequences": len(self.per_sequence), "evaluated": len(self.metrics), "skipped": self.skipped,
            "clamped": self.clamped, "frames": self.frames,
            "memory": {"kv_alloc_bytes": self.kv_alloc_bytes, "kv_alloc_sweep_bytes": self.kv_alloc_sweep_bytes,
                       "kv_used_bytes": self.kv_used_bytes, "peak_tokens_per_layer": self.peak_tokens_per_layer,
                       "camera_cache_bytes": self.camera_cache_bytes},
            "latency": {"ms_per_frame": float(times.mean()) if times.size else None,
                        "ms_per_frame_median": float(np.median(times)) if times.size else None,
                        "timed_frames": int(times.size), "timing": self.timing},
            "peak_rss_mib": self.peak_rss_mib,
            "per_sequence": self.per_sequence,
        }


def _sequence_entry(group: Group, sequence: LoadedSequence, method: str, prediction: np.ndarray,
                    valid_before: np.ndarray, evicted: np.ndarray, bytes_per_slot: int, extra: dict) -> dict:
    """One method's per-sequence entry: its metrics (or why the sequence is skipped) and what it held."""
    entry = {"name": sequence.name, "frames": int(len(sequence.images)),
             "evicted_tokens": int(evicted.sum()), "peak_tokens_per_layer": int(valid_before.max()),
             "kv_used_bytes": int(valid_before.sum(-1).max()) * bytes_per_slot, **extra}
    try:
        entry["metrics"] = evaluate_sequence(group, sequence, prediction)
    except pose_metrics.DegenerateAlignmentError as error:
        logger.warning("%s %s (%s): skipped, %s", group.label, sequence.name, method, error)
        entry["skipped"] = str(error)
    return entry


def _device_description() -> str:
    device = jax.devices()[0]
    return f"{device.platform} ({getattr(device, 'device_kind', device.platform)}) x{jax.device_count()}"


def _device_peak_bytes() -> int | None:
    try:
        stats = jax.devices()[0].memory_stats()
    except Exception:  # noqa: BLE001 - not every backend reports memory
        return None
    return None if not stats else stats.get("peak_bytes_in_use")


# ----------------------------------------------------------------------------------------------------
# The evaluation
# ----------------------------------------------------------------------------------------------------


def _run_full_cache(group: Group, sequence: LoadedSequence, images: np.ndarray, params, cfg, camera_mode: str,
                    output_key: str) -> dict:
    """Stream a sequence with the full cache (policy "none", capacity T frames): its method record."""
    horizon, image_hw = len(images), images.shape[1:3]
    state = stream.init_state(cfg, image_hw, horizon, policy="none", camera_capacity_frames=max(horizon, 2))
    parts = cache.cache_bytes(state)  # before streaming: the step donates the state
    capacity = int(state.kv.valid.shape[-1])
    slot_bytes = bytes_per_slot(cfg, state.kv.dtype, state.eviction.cum.dtype)
    run = _stream(_step_function(cfg, "none", camera_mode, False), params, state, images, output_key)
    entry = _sequence_entry(group, sequence, FULL_CACHE, run.prediction, run.valid_before, run.evicted, slot_bytes,
                            {"capacity_tokens": capacity})
    return {"entry": entry, "kv_alloc_bytes": _kv_bytes(parts), "kv_alloc_sweep_bytes": _kv_bytes(parts),
            "camera_cache_bytes": parts["camera_cache"], "frame_ms": run.frame_ms, "peak_rss_mib": peak_rss_mib()}


def _run_budgets(group: Group, sequence: LoadedSequence, images: np.ndarray, params, cfg, policy: str,
                 specs: list[BudgetSpec], temp: float, camera_mode: str, timing: str, output_key: str) -> dict:
    """Stream a sequence through one batched sweep of every budget (and, for ``timing="separate"``, each
    budget alone, for its latency): {method: record}."""
    horizon, image_hw = len(images), images.shape[1:3]
    camera_frames = max(horizon, 2)  # upstream never evicts the camera-trunk cache
    resolved = _resolve_budgets(cfg, image_hw, policy, specs, horizon, temp, camera_frames)
    states = sweep.init_sweep(cfg, image_hw, policy, [item.budget for item in resolved],
                              temps=[temp] * len(resolved), horizon_frames=horizon,
                              camera_capacity_frames=camera_frames)
    # What the sweep allocates for each member: its own plan (members layout) or the largest plan (stacked).
    member_parts = [_abstract_bytes(jax.eval_shape(lambda s: sweep.unstack(s, i), states))
                    for i in range(sweep.size(states))]
    member_capacity = sweep.capacities(states)
    first = sweep.unstack(states, 0)
    slot_bytes = bytes_per_slot(cfg, first.kv.dtype, first.eviction.cum.dtype)
    run = _budget_axis_first(
        _stream(_step_function(cfg, policy, camera_mode, True), params, states, images, output_key))
    rss = peak_rss_mib()
    out = {}
    for index, item in enumerate(resolved):
        method = f"{policy}@{item.spec.label}"
        budget = item.budget
        extra = {"budget": {"kind": budget.kind, "value": budget.value, "horizon_frames": budget.horizon_frames},
                 "clamped": item.clamped, "capacity_tokens": member_capacity[index],
                 "own_capacity_tokens": int(item.abstract_state.kv.valid.shape[-1])}
        out[method] = {
            "entry": _sequence_entry(group, sequence, method, run.prediction[index], run.valid_before[index],
                                     run.evicted[index], slot_bytes, extra),
            "kv_alloc_bytes": _kv_bytes(_abstract_bytes(item.abstract_state)),
            "kv_alloc_sweep_bytes": _kv_bytes(member_parts[index]),
            "camera_cache_bytes": member_parts[index]["camera_cache"],
            "frame_ms": run.frame_ms if timing == "sweep" else [], "peak_rss_mib": rss}
    if timing == "separate":
        for item in resolved:
            state = stream.init_state(cfg, image_hw, policy=policy, budget=item.budget, temp=temp,
                                      horizon_frames=horizon, camera_capacity_frames=camera_frames)
            alone = _stream(_step_function(cfg, policy, camera_mode, False), params, state, images, output_key)
            record = out[f"{policy}@{item.spec.label}"]
            record["frame_ms"], record["peak_rss_mib"] = alone.frame_ms, peak_rss_mib()
    return out


def evaluate_job(group: Group, name: str, *, params, cfg, policy: str, specs: list[BudgetSpec], temp: float,
                 full_cache_baseline: bool, camera_mode: str, timing: str, options: dict) -> dict:
    """Stream one sequence with every method: the record ``OUT/sequences.jsonl`` holds for it."""
    started = time.perf_counter()
    output_key = TASK_OUTPUT[group.task]
    sequence = load_sequence(group, name)
    images = np.ascontiguousarray(sequence.images, dtype=np.float32)
    logger.info("  %s %s: %d frames at %dx%d", group.label, name, len(images), images.shape[2], images.shape[1])
    methods = {}
    if full_cache_baseline:
        methods[FULL_CACHE] = _run_full_cache(group, sequence, images, params, cfg, camera_mode, output_key)
    if specs:
        methods.update(_run_budgets(group, sequence, images, params, cfg, policy, specs, temp, camera_mode, timing,
                                    output_key))
    return {"kind": "sequence", "task": group.task, "group": group.label, "dataset": group.dataset,
            "density": group.density, "sequence": name, "frames": int(len(images)), "options": options,
            "methods": methods, "device_peak_bytes": _device_peak_bytes(), "process": jax.process_index(),
            "seconds": time.perf_counter() - started}


def eval_options(*, policy: str, specs: list[BudgetSpec], temp: float, full_cache_baseline: bool, camera_mode: str,
                 timing: str, model_info: dict, data: str) -> dict:
    """The options a sequence's results depend on (what a rerun into the same folder must repeat)."""
    return {"data": data, "model": dict(model_info), "policy": policy, "budgets": [spec.label for spec in specs],
            "temp": float(temp), "full_cache_baseline": bool(full_cache_baseline), "camera_mode": camera_mode,
            "timing": timing}


def _method_names(plan: dict) -> list[str]:
    return ([FULL_CACHE] if plan["full_cache_baseline"] else []) + [
        f"{plan['policy']}@{label}" for label in plan["budget_labels"]]


def build_results(plan: dict, by_key: dict[str, dict], only: set[str] | None = None) -> dict:
    """The results dict of the tables from a plan line and its sequences' records (``only``: these job keys).

    Sequences are folded in the plan's order, whatever order they were evaluated or delivered in, so a
    resumed, distributed or merged evaluation averages exactly as one uninterrupted process does.
    """
    task, methods = plan["task"], _method_names(plan)
    results_groups, every = [], []
    for group in plan["groups"]:
        accumulators = {method: MethodAccumulator(method, "none", None) for method in methods if method == FULL_CACHE}
        for label in plan["budget_labels"]:
            accumulators[f"{plan['policy']}@{label}"] = MethodAccumulator(
                f"{plan['policy']}@{label}", plan["policy"], label, timing=plan["timing"])
        keys = [records.job_key(task, group["label"], name) for name in group["sequences"]]
        keys = [key for key in keys if only is None or key in only]
        picked = [by_key[key] for key in keys]
        every += picked
        for record in picked:
            for method in methods:
                accumulators[method].add(record["methods"][method])
        peaks = [record["device_peak_bytes"] for record in picked if record.get("device_peak_bytes") is not None]
        results_groups.append({
            "dataset": group["dataset"], "density": group["density"], "label": group["label"],
            "root": group["root"], "sequences": [record["sequence"] for record in picked],
            "methods": {method: accumulators[method].result(task) for method in methods},
            "device_peak_bytes": max(peaks) if peaks else None,
        })
    return {
        "task": task, "data_root": plan["data_root"], "policy": plan["policy"], "temp": plan["temp"],
        "budget_labels": plan["budget_labels"], "budgets": plan["budgets"],
        "full_cache_baseline": plan["full_cache_baseline"], "camera_mode": plan["camera_mode"],
        "timing": plan["timing"], "max_sequences": plan["max_sequences"], "device": plan["device"],
        "processes": plan["processes"], "model": plan["model"], "methods": methods, "groups": results_groups,
        "summary": _summarise(methods, results_groups),
        "seconds": sum(record["seconds"] for record in every),
        "peak_rss_mib": max((method["peak_rss_mib"] for record in every for method in record["methods"].values()),
                            default=peak_rss_mib()),
    }


def _plan_line(task: str, groups: list[Group], data_root: Path, specs: list[BudgetSpec], options: dict,
               max_sequences: int | None, shard: tuple[int, int] | None, processes: int) -> dict:
    return {
        "kind": "plan", "task": task, "options": options, "data_root": str(data_root),
        "policy": options["policy"], "temp": options["temp"], "budget_labels": [spec.label for spec in specs],
        "budgets": [{"label": spec.label, "kind": spec.kind, "value": spec.value} for spec in specs],
        "full_cache_baseline": options["full_cache_baseline"], "camera_mode": options["camera_mode"],
        "timing": options["timing"], "max_sequences": max_sequences, "device": _device_description(),
        "processes": processes, "model": options["model"], "shard": list(shard) if shard else None,
        "groups": [{"dataset": group.dataset, "density": group.density, "label": group.label, "root": str(group.root),
                    "sequences": list(group.sequences)} for group in groups],
    }


def run_eval(task: str, data_root: str | Path, *, params, cfg, datasets: Sequence[str] | None = None,
             policy: str = DEFAULT_POLICY, budgets=DEFAULT_BUDGETS, temp: float = DEFAULT_TEMP,
             full_cache_baseline: bool = True, out_dir: str | Path, max_sequences: int | None = None,
             densities=None, camera_mode: str = "upstream", timing: str = "sweep",
             model_info: dict | None = None, data_identity: str | None = None,
             shard: tuple[int, int] | None = None, runtime=None) -> dict | None:
    """Evaluate ``task`` ("video-depth", "recon" or "pose") on the datasets under ``data_root``.

    Every finished sequence is appended to ``<out_dir>/sequences.jsonl`` (:mod:`evict3r_jax.eval.records`)
    at once; a rerun skips the sequences there (refusing other options) and the tables are built from it.

    Args:
        params, cfg: the model (``weights_convert.load_checkpoint`` or ``model.init_params``).
        datasets: subset of the task's datasets (video-depth: sintel, kitti; recon: 7scenes, nrgbd;
            pose: sintel, tum); default all.
        policy: eviction policy of the budget rows (``eviction.POLICIES``, not "none").
        budgets: fractions P of each sequence's full cache (floats or "0.3"), or "2000tok" / "512MB" /
            ``Budget`` objects; all run as one batched sweep per sequence. May be empty (baseline only).
        temp: the Evict3R layer-allocation temperature.
        full_cache_baseline: also stream with the full cache (policy "none", capacity T).
        out_dir: where the sequences log and the tables go (see :mod:`evict3r_jax.eval.tables`).
        max_sequences: the first N sequences of each dataset.
        densities: reconstruction densities (see :func:`plan_eval`).
        camera_mode: ``stream.make_step``'s camera-cache mode ("upstream" reproduces upstream inference).
        timing: "sweep" (latency of the batched step) or "separate" (also stream every budget alone for
            its own latency; metrics still come from the sweep).
        model_info: description of the model for the tables (checkpoint, preset, random weights).
        data_identity: what the data is, for the recorded options (default: the resolved data root).
        shard: (I, N): evaluate only share I of N (``distributed.split_jobs``); the tables are of that share,
            ``merge_outputs`` joins the shards' folders.
        runtime: a ``distributed.Runtime``: this process's share; process 0 gathers the others' records
            and writes the tables, the others return None.
    Returns:
        The results dict written to ``<out_dir>/<task>.json`` (groups, methods, summary, files), or None on
        a distributed run's other processes.
    """
    _check_task(task)
    if timing not in TIMINGS:
        raise EvalError(f"option --timing must be one of {', '.join(TIMINGS)}, got {timing!r}")
    try:
        get_policy(policy)
    except ValueError as error:
        raise EvalError(f"option --policy: {error}") from None
    specs = parse_budgets(budgets)
    if specs and policy == "none":
        raise EvalError("option --policy: 'none' never evicts; the full-cache baseline is already a row")
    if not specs and not full_cache_baseline:
        raise EvalError("nothing to run: no budget and no full-cache baseline")
    if shard is not None and runtime is not None:
        raise EvalError("options --shard and --distributed exclude each other")
    data_root = Path(data_root).expanduser()
    groups = plan_eval(task, data_root, datasets, densities, max_sequences)
    options = eval_options(policy=policy, specs=specs, temp=temp, full_cache_baseline=full_cache_baseline,
                           camera_mode=camera_mode, timing=timing, model_info=model_info or {},
                           data=data_identity or str(data_root.resolve()))
    index, count = (runtime.index, runtime.count) if runtime is not None else (shard or (0, 1))
    try:
        return _run_share(task, groups, data_root, specs, options, max_sequences, Path(out_dir), index, count, shard,
                          runtime, params=params, cfg=cfg, policy=policy, temp=temp,
                          full_cache_baseline=full_cache_baseline, camera_mode=camera_mode, timing=timing)
    except Exception as error:
        if runtime is not None and not isinstance(error, distributed.DistributedError):
            runtime.publish_error(f"{type(error).__name__}: {error}")
        raise


def _run_share(task, groups, data_root, specs, options, max_sequences, out_dir: Path, index: int, count: int,
               shard, runtime, **job_options) -> dict | None:
    jobs = [(group, name) for group in groups for name in group.sequences]
    keys = [records.job_key(task, group.label, name) for group, name in jobs]
    log = records.log_path(out_dir)
    lead = runtime is None or runtime.index == 0  # writes the log and the tables
    done: dict[str, dict] = {}
    if lead:
        records.repair(log)
        done = records.sequences_of(records.read_log(log), task)
        records.check_options(done, options, log)
    if runtime is not None:
        start = runtime.broadcast("start", {"options": options, "done": sorted(done)} if lead else None)
        differences = records.option_differences(start["options"], options)
        if differences:
            raise EvalError(f"process {index} was started with other options than process 0: "
                            + "; ".join(d.replace("saved", "process 0").replace("given", f"process {index}")
                                        for d in differences))
        skip = set(start["done"])
    else:
        skip = set(done)
    weights = [distributed.frame_count(task, group.dataset, group.density, group.root, name) for group, name in jobs]
    shares = distributed.split_jobs(weights, count)
    plan = _plan_line(task, groups, data_root, specs, options, max_sequences, shard, count)
    if lead:
        records.append(log, plan)

    def keep(key: str, record: dict) -> None:
        records.append(log, record)
        done[key] = record

    mine = [job for job in shares[index] if keys[job] not in skip]
    logger.info("%s: process %d of %d streams %d of %d sequence(s) (%d already in %s)", task, index, count,
                len(mine), len(jobs), len(skip), log)
    for job in mine:
        group, name = jobs[job]
        record = evaluate_job(group, name, options=options, specs=specs, **job_options)
        if lead:
            keep(keys[job], record)
        else:
            runtime.publish(keys[job], records.dumps(record))
        if runtime is not None and lead:
            for key, text in runtime.arrived().items():
                if key not in done:
                    keep(key, json.loads(text))
    if not lead:
        return None
    if runtime is not None:
        awaited = {process: [keys[job] for job in shares[process] if keys[job] not in done]
                   for process in range(1, count)}
        runtime.wait_for_jobs(awaited, lambda key, text: keep(key, json.loads(text)))
    only = {keys[job] for job in shares[index]} if shard is not None else None
    results = build_results(plan, done, only)
    tables.write_tables(results, out_dir)
    return results


def _group_identity(plan: dict) -> list[tuple]:
    """The sequences a plan evaluates, without where they were read from: shards on other hosts (or with their
    own --fake-data tree) read the same sequences under other roots."""
    return [(group["dataset"], group["density"], group["label"], tuple(group["sequences"]))
            for group in plan["groups"]]


def merge_outputs(out_dirs: Sequence[str | Path], out_dir: str | Path) -> list[dict]:
    """One table per task from the sequences logs of several ``--shard I/N`` folders (or any folders of
    the same evaluation), checked to be the same plan with every sequence present; the merged log and
    tables go to ``out_dir``."""
    sources = [Path(path).expanduser() for path in out_dirs]
    lines_by_source = {}
    for source in sources:
        path = records.log_path(source)
        if not path.exists():
            raise records.RecordsError(f"merge: {path} does not exist (not an eval output folder?)")
        lines_by_source[source] = records.read_log(path)
    tasks = list(dict.fromkeys(line["task"] for lines in lines_by_source.values() for line in lines
                               if line.get("kind") == "plan"))
    if not tasks:
        raise records.RecordsError(f"merge: no evaluation plan in {', '.join(map(str, sources))}")
    merged_lines, all_results = [], []
    for task in tasks:
        plan, by_key = None, {}
        for source, lines in lines_by_source.items():
            plans = records.plans_of(lines, task)
            if not plans:
                continue
            if plan is None:
                plan, plan_source = plans[-1], source
            differences = records.option_differences(plan["options"], plans[-1]["options"])
            if differences or _group_identity(plans[-1]) != _group_identity(plan):
                raise records.RecordsError(
                    f"merge: {source} evaluated {task} differently from {plan_source}: "
                    + ("; ".join(d.replace("saved", str(plan_source)).replace("given", str(source))
                                 for d in differences) or "other datasets or sequences"))
            by_key.update(records.sequences_of(lines, task))
        records.check_options(by_key, plan["options"], plan_source)
        wanted = [records.job_key(task, group["label"], name) for group in plan["groups"]
                  for name in group["sequences"]]
        missing = [key for key in wanted if key not in by_key]
        if missing:
            raise records.RecordsError(
                f"merge: {len(missing)} of {len(wanted)} {task} sequence(s) are in none of the folders ("
                f"{', '.join(missing[:4])}{' ...' if len(missing) > 4 else ''}): finish those shards first")
        plan = {**plan, "shard": None}
        merged_lines += [plan, *(by_key[key] for key in wanted)]
        all_results.append((plan, {key: by_key[key] for key in wanted}))
    out_dir = Path(out_dir).expanduser()
    out_dir.mkdir(parents=True, exist_ok=True)
    with eio.atomic_output(records.log_path(out_dir)) as handle:
        handle.write("".join(records.dumps(line) + "\n" for line in merged_lines).encode("utf-8"))
    written = []
    for plan, by_key in all_results:
        results = build_results(plan, by_key)
        tables.write_tables(results, out_dir)
        written.append(results)
    return written


def _summarise(methods: list[str], groups: list[dict]) -> dict:
    """Per method over all groups: max memory, frame-weighted mean latency, skipped count."""
    summary = {}
    for method in methods:
        entries = [group["methods"][method] for group in groups]
        total_ms = sum((entry["latency"]["ms_per_frame"] or 0.0) * entry["latency"]["timed_frames"]
                       for entry in entries)
        timed = sum(entry["latency"]["timed_frames"] for entry in entries)
        summary[method] = {
            "kv_alloc_bytes": max((entry["memory"]["kv_alloc_bytes"] for entry in entries), default=None),
            "kv_used_bytes": max((entry["memory"]["kv_used_bytes"] for entry in entries), default=None),
            "ms_per_frame": total_ms / timed if timed else None,
            "skipped": sum(entry["skipped"] for entry in entries),
            "clamped": sum(entry["clamped"] for entry in entries),
        }
    return summary


# ----------------------------------------------------------------------------------------------------
# Command line
# ----------------------------------------------------------------------------------------------------

DESCRIPTION = """Evaluate on the paper's benchmarks and write paper-style tables (Markdown, CSV, JSON).

  video-depth   Sintel (all 23 sequences), KITTI depth selection: Abs Rel, delta < 1.25
  recon         7-Scenes, NRGBD at their frame densities: Acc, Comp, NC
  pose          Sintel (14 sequences), TUM-dynamics: ATE, RPE-trans, RPE-rot

Every budget runs in one batched sweep per sequence, next to the full-cache baseline. Every finished sequence is
appended to OUT/sequences.jsonl; rerunning the same command continues from it. `evict3r-jax eval merge OUT_0
OUT_1 ... --out DIR` joins the folders of --shard I/N runs. Datasets are read under
--data ROOT in the folders 7scenes, neural_rgbd, sintel, kitti and tum, in the upstream preprocessing's layouts."""


def build_parser() -> argparse.ArgumentParser:
    from evict3r_jax.runner.options import number_type

    parser = argparse.ArgumentParser(prog=PROG, description=DESCRIPTION,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("task", choices=list(TASK_DATASETS), help="which benchmark")
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--data", metavar="ROOT", help="folder holding the datasets")
    source.add_argument("--fake-data", action="store_true",
                        help="generate a tiny fake tree of every dataset into OUT/fake_data and evaluate on it")
    parser.add_argument("--checkpoint", metavar="CKPT",
                        help="hf:lch01/StreamVGGT (the released weights, downloaded and converted once), another "
                             "hf:OWNER/REPO[/FILE][@REVISION], a torch .pth (converted and cached) or an orbax "
                             "directory from `evict3r-jax convert`; without it the shipped weights of --preset "
                             "(small_scenes, trained on generated scenes only, not the released checkpoint)")
    parser.add_argument("--preset", help="model preset (default: the checkpoint's; small, the shipped weights', "
                                         "without a checkpoint)")
    parser.add_argument("--random-weights", action="store_true",
                        help="RANDOM weights of --preset (default tiny) seeded by --seed: the plumbing, not a score")
    parser.add_argument("--policy", default=DEFAULT_POLICY, choices=sorted(p for p in POLICIES if p != "none"))
    parser.add_argument("--budgets", default=",".join(f"{b:g}" for b in DEFAULT_BUDGETS),
                        help="comma-separated: fractions P of each sequence's full cache (0.5), per-layer tokens "
                             "(2000tok) or KV-cache bytes (512MB); '' for the baseline only (default %(default)s)")
    parser.add_argument("--temp", type=number_type(float, above=0), default=DEFAULT_TEMP, help="allocation temperature (default 1.5)")
    parser.add_argument("--out", required=True, metavar="DIR", help="output folder for the tables")
    parser.add_argument("--datasets", help="comma-separated subset of the task's datasets")
    parser.add_argument("--densities", help="recon only: comma-separated densities (1x,2x,8x / 1x,2.5x,10x)")
    parser.add_argument("--max-sequences", type=number_type(int, minimum=1), metavar="N", help="first N sequences of each dataset")
    parser.add_argument("--no-baseline", action="store_true", help="skip the full-cache baseline")
    parser.add_argument("--camera-mode", default="upstream", choices=["upstream", "per_iteration"])
    parser.add_argument("--timing", default="sweep", choices=list(TIMINGS),
                        help="latency of the batched sweep (default) or of each budget streamed alone")
    parser.add_argument("--seed", type=int, default=0, help="seed of the random weights (--random-weights)")
    parser.add_argument("--cache-dir", help="where converted torch checkpoints are cached")
    parser.add_argument("--log-level", default="info", choices=["debug", "info", "warning", "error"])
    scale = parser.add_argument_group(
        "running at scale", "sequences split over processes, balanced by frames (docs/eval.md); every finished "
        "sequence is in OUT/sequences.jsonl and a rerun of the same command continues from it")
    scale.add_argument("--distributed", action="store_true",
                       help="one of several processes on jax.distributed (auto-detected on SLURM, Open MPI, TPU "
                            "pods, or --coordinator/--num-processes/--process-id); process 0 writes the tables")
    scale.add_argument("--coordinator", metavar="HOST:PORT", help="process 0's address (with --distributed)")
    scale.add_argument("--num-processes", type=number_type(int, minimum=1), metavar="N",
                       help="how many processes (with --coordinator)")
    scale.add_argument("--process-id", type=number_type(int, minimum=0), metavar="I",
                       help="this process, 0..N-1 (with --coordinator)")
    scale.add_argument("--heartbeat-timeout", type=number_type(int, minimum=1),
                       default=distributed.DEFAULT_HEARTBEAT_TIMEOUT_S, metavar="S",
                       help="seconds without a heartbeat after which a process counts as dead (default %(default)s)")
    scale.add_argument("--shard", metavar="I/N", help="evaluate share I of N only, no coordinator (a job array); "
                       "join the folders with `evict3r-jax eval merge OUT_0 ... --out DIR`")
    return parser


def _scale_out(args) -> tuple["distributed.Runtime | None", tuple[int, int] | None]:
    """The runtime of a --distributed run (initialised here, before anything runs on a device), or the --shard."""
    shard = None
    if args.shard is not None:
        try:
            shard = distributed.parse_shard(args.shard)
        except ValueError as error:
            raise EvalError(str(error)) from None
    explicit = [args.coordinator, args.num_processes, args.process_id]
    if not args.distributed:
        if any(value is not None for value in explicit):
            raise EvalError("options --coordinator, --num-processes and --process-id go with --distributed")
        return None, shard
    if shard is not None:
        raise EvalError("options --shard and --distributed exclude each other (--shard needs no coordinator)")
    if any(value is not None for value in explicit) and not all(value is not None for value in explicit):
        raise EvalError("option --distributed: give all of --coordinator, --num-processes and --process-id, or "
                        "none of them (auto-detection)")
    if args.process_id is not None and args.process_id >= args.num_processes:
        raise EvalError(f"option --process-id: {args.process_id} is not below --num-processes {args.num_processes}")
    try:
        runtime = distributed.initialize(args.coordinator, args.num_processes, args.process_id,
                                         args.heartbeat_timeout)
    except (RuntimeError, ValueError) as error:
        raise distributed.DistributedError(f"option --distributed: jax.distributed.initialize failed: {error}") \
            from None
    logger.info("process %d of %d (jax.distributed)", runtime.index, runtime.count)
    return runtime, None


def _split(text: str | None) -> list[str] | None:
    return None if text is None else [item.strip() for item in text.split(",") if item.strip()]


def _fail(message: str, code: int) -> int:
    sys.stderr.write(f"{PROG}: error: {message}\n")
    sys.stderr.flush()
    return code


def _setup_logging(level: str) -> logging.Handler | None:
    project = logging.getLogger("evict3r_jax")
    project.setLevel(getattr(logging, level.upper()))
    if project.handlers or logging.getLogger().handlers:
        return None
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("%(levelname)s %(message)s"))
    project.addHandler(handler)
    return handler


def main(argv: Sequence[str] | None = None) -> int:
    """``evict3r-jax eval {video-depth,recon,pose} ...``; returns the exit code (0 ok, 2 bad input, 1 internal)."""
    from evict3r_jax.io import InputError

    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["merge"]:
        return merge_main(argv[1:])
    parser = build_parser()
    args = parser.parse_args(argv)
    handler = _setup_logging(args.log_level)
    debug = args.log_level == "debug"
    runtime = None
    try:
        specs = parse_budgets(args.budgets)
        if not specs and args.no_baseline:
            raise EvalError("nothing to run: --budgets is empty and --no-baseline is given")
        out_dir = Path(args.out).expanduser()
        if out_dir.exists() and not out_dir.is_dir():
            raise EvalError(f"option --out: {out_dir} exists and is not a folder")
        runtime, shard = _scale_out(args)
        if args.fake_data:
            from evict3r_jax.eval.fake_data import write_fake_datasets

            # Processes of one host may share OUT: each writes its own copy of the (identical) tree.
            data_root = out_dir / (FAKE_DATA_DIR if runtime is None or runtime.index == 0
                                   else f"{FAKE_DATA_DIR}_process{runtime.index}")
            logger.info("writing a fake dataset tree into %s", data_root)
            write_fake_datasets(data_root)
        else:
            data_root = Path(args.data).expanduser()
        # Layout checks before any weights are loaded.
        plan_eval(args.task, data_root, _split(args.datasets), _split(args.densities), args.max_sequences)
        from evict3r_jax import runner

        loaded = runner.load_model(args.checkpoint, args.preset, cache_dir=args.cache_dir, seed=args.seed,
                                   random_weights=args.random_weights)
        if loaded.note is not None and not logging.getLogger("evict3r_jax.runner").isEnabledFor(logging.INFO):
            sys.stderr.write(f"{loaded.note}\n")   # which weights, also below --log-level info (logged above it)
        if loaded.random_weights:
            banner = "!" * 100
            sys.stderr.write(f"{banner}\n{runner.RANDOM_WEIGHTS_WARNING}\n{banner}\n")
        model_info = {"config_name": loaded.config_name, "checkpoint": loaded.checkpoint,
                      "pretrained": loaded.pretrained, "random_weights": loaded.random_weights,
                      "seed": args.seed if loaded.random_weights else None}
        results = run_eval(args.task, data_root, params=loaded.params, cfg=loaded.cfg,
                           datasets=_split(args.datasets), policy=args.policy, budgets=specs_to_input(specs),
                           temp=args.temp, full_cache_baseline=not args.no_baseline, out_dir=out_dir,
                           max_sequences=args.max_sequences, densities=_split(args.densities),
                           camera_mode=args.camera_mode, timing=args.timing, model_info=model_info,
                           data_identity="fake-data" if args.fake_data else None, shard=shard, runtime=runtime)
        if results is None:
            sys.stderr.write(f"process {runtime.index} of {runtime.count}: its sequences went to process 0, which "
                             "writes the tables\n")
            return EXIT_OK
        sys.stdout.write(Path(results["files"]["markdown"]).read_text(encoding="utf-8"))
        sys.stdout.write("\nwrote " + ", ".join(results["files"].values()) + "\n")
        sys.stdout.flush()
        return EXIT_OK
    except KeyboardInterrupt:
        return _fail("interrupted", EXIT_INTERRUPTED)
    except (ds.DatasetLayoutError, EvalError, records.RecordsError, InputError, FileNotFoundError) as error:
        if debug:
            traceback.print_exc()
        return _fail(str(error), EXIT_USAGE)
    except distributed.DistributedError as error:
        if debug:
            traceback.print_exc()
        return _fail(f"{error}; what arrived is in {records.log_path(args.out)}: rerun the same command(s) to "
                     "finish the rest", EXIT_ERROR)
    except Exception as error:  # noqa: BLE001 - an internal error: show everything
        traceback.print_exc()
        return _fail(f"{type(error).__name__}: {error}", EXIT_ERROR)
    finally:
        if runtime is not None:
            runtime.shutdown()
        if handler is not None:
            logging.getLogger("evict3r_jax").removeHandler(handler)


def merge_main(argv: Sequence[str]) -> int:
    """``evict3r-jax eval merge OUT_0 OUT_1 ... --out DIR``: one table from several shards' folders."""
    parser = argparse.ArgumentParser(prog=f"{PROG} merge", description="Join the sequences.jsonl of several eval "
                                     "output folders (the --shard I/N runs of one evaluation) into one table.")
    parser.add_argument("sources", nargs="+", metavar="OUT_I", help="the shards' output folders")
    parser.add_argument("--out", required=True, metavar="DIR", help="output folder of the merged tables")
    parser.add_argument("--log-level", default="info", choices=["debug", "info", "warning", "error"])
    args = parser.parse_args(list(argv))
    handler = _setup_logging(args.log_level)
    try:
        for results in merge_outputs(args.sources, args.out):
            sys.stdout.write(Path(results["files"]["markdown"]).read_text(encoding="utf-8"))
            sys.stdout.write("\nwrote " + ", ".join(results["files"].values()) + "\n")
        sys.stdout.flush()
        return EXIT_OK
    except records.RecordsError as error:
        return _fail(str(error), EXIT_USAGE)
    finally:
        if handler is not None:
            logging.getLogger("evict3r_jax").removeHandler(handler)


def specs_to_input(specs: list[BudgetSpec]) -> list[str]:
    """Parsed budgets back to the strings ``parse_budgets`` reads (labels are the user's text)."""
    return [spec.label for spec in specs]


if __name__ == "__main__":
    sys.exit(main())

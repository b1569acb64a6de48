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
from evict3r_jax.budgets import Budget, bytes_per_slot, plan_cache
from evict3r_jax.eval import datasets as ds
from evict3r_jax.eval import depth_metrics, pose_metrics, recon_metrics, tables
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

    def add(self, group: Group, sequence: LoadedSequence, prediction: np.ndarray, valid_before: np.ndarray,
            evicted: np.ndarray, bytes_per_slot: int, extra: dict) -> None:
        entry = {"name": sequence.name, "frames": int(len(sequence.images)),
                 "evicted_tokens": int(evicted.sum()), "peak_tokens_per_layer": int(valid_before.max()),
                 "kv_used_bytes": int(valid_before.sum(-1).max()) * bytes_per_slot, **extra}
        try:
            metrics = evaluate_sequence(group, sequence, prediction)
        except pose_metrics.DegenerateAlignmentError as error:
            logger.warning("%s %s (%s): skipped, %s", group.label, sequence.name, self.method, error)
            entry["skipped"] = str(error)
            self.skipped += 1
        else:
            entry["metrics"] = metrics
            self.metrics.append(metrics)
        self.per_sequence.append(entry)
        self.frames += entry["frames"]
        self.kv_used_bytes = max(self.kv_used_bytes, entry["kv_used_bytes"])
        self.peak_tokens_per_layer = max(self.peak_tokens_per_layer, entry["peak_tokens_per_layer"])
        self.clamped += int(bool(extra.get("clamped")))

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


def _run_full_cache(acc: MethodAccumulator, group: Group, sequence: LoadedSequence, images: np.ndarray, params,
                    cfg, camera_mode: str, output_key: str) -> None:
    """Stream a sequence with the full cache (policy "none", capacity T frames) and record it."""
    horizon, image_hw = len(images), images.shape[1:3]
    state = stream.init_state(cfg, image_hw, horizon, policy="none", camera_capacity_frames=max(horizon, 2))
    parts = cache.cache_bytes(state)  # before streaming: the step donates the state
    capacity = int(state.kv.valid.shape[-1])
    slot_bytes = bytes_per_slot(cfg, state.kv.dtype, state.eviction.cum.dtype)
    run = _stream(_step_function(cfg, "none", camera_mode, False), params, state, images, output_key)
    acc.kv_alloc_bytes = max(acc.kv_alloc_bytes, _kv_bytes(parts))
    acc.kv_alloc_sweep_bytes = acc.kv_alloc_bytes
    acc.camera_cache_bytes = max(acc.camera_cache_bytes, parts["camera_cache"])
    acc.frame_ms += run.frame_ms
    acc.peak_rss_mib = peak_rss_mib()
    acc.add(group, sequence, run.prediction, run.valid_before, run.evicted, slot_bytes, {"capacity_tokens": capacity})


def _run_budgets(accumulators: dict, group: Group, sequence: LoadedSequence, images: np.ndarray, params, cfg,
                 policy: str, specs: list[BudgetSpec], temp: float, camera_mode: str, timing: str,
                 output_key: str) -> None:
    """Stream a sequence through one batched sweep of every budget (and, for ``timing="separate"``, each
    budget alone, for its latency) and record each budget."""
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
    for index, item in enumerate(resolved):
        acc = accumulators[f"{policy}@{item.spec.label}"]
        acc.kv_alloc_bytes = max(acc.kv_alloc_bytes, _kv_bytes(_abstract_bytes(item.abstract_state)))
        acc.kv_alloc_sweep_bytes = max(acc.kv_alloc_sweep_bytes, _kv_bytes(member_parts[index]))
        acc.camera_cache_bytes = max(acc.camera_cache_bytes, member_parts[index]["camera_cache"])
        if timing == "sweep":
            acc.frame_ms += run.frame_ms
        acc.peak_rss_mib = rss
        budget = item.budget
        extra = {"budget": {"kind": budget.kind, "value": budget.value, "horizon_frames": budget.horizon_frames},
                 "clamped": item.clamped, "capacity_tokens": member_capacity[index],
                 "own_capacity_tokens": int(item.abstract_state.kv.valid.shape[-1])}
        acc.add(group, sequence, run.prediction[index], run.valid_before[index], run.evicted[index], slot_bytes,
                extra)
    if timing == "separate":
        for item in resolved:
            acc = accumulators[f"{policy}@{item.spec.label}"]
            state = stream.init_state(cfg, image_hw, policy=policy, budget=item.budget, temp=temp,
                                      horizon_frames=horizon, camera_capacity_frames=camera_frames)
            alone = _stream(_step_function(cfg, policy, camera_mode, False), params, state, images, output_key)
            acc.frame_ms += alone.frame_ms
            acc.peak_rss_mib = peak_rss_mib()


def run_eval(task: str, data_root: str | Path, *, params, cfg, datasets: Sequence[str] | None = None,
             policy: str = DEFAULT_POLICY, budgets=DEFAULT_BUDGETS, temp: float = DEFAULT_TEMP,
             full_cache_baseline: bool = True, out_dir: str | Path, max_sequences: int | None = None,
             densities=None, camera_mode: str = "upstream", timing: str = "sweep",
             model_info: dict | None = None) -> dict:
    """Evaluate ``task`` ("video-depth", "recon" or "pose") on the datasets under ``data_root``.

    Args:
        params, cfg: the model (``weights_convert.load_checkpoint`` or ``model.init_params``).
        datasets: subset of the task's datasets (video-depth: sintel, kitti; recon: 7scenes, nrgbd;
            pose: sintel, tum); default all.
        policy: eviction policy of the budget rows (``eviction.POLICIES``, not "none").
        budgets: fractions P of each sequence's full cache (floats or "0.3"), or "2000tok" / "512MB" /
            ``Budget`` objects; all run as one batched sweep per sequence. May be empty (baseline only).
        temp: the Evict3R layer-allocation temperature.
        full_cache_baseline: also stream with the full cache (policy "none", capacity T).
        out_dir: where the tables go (see :mod:`evict3r_jax.eval.tables`).
        max_sequences: the first N sequences of each dataset.
        densities: reconstruction densities (see :func:`plan_eval`).
        camera_mode: ``stream.make_step``'s camera-cache mode ("upstream" reproduces upstream inference).
        timing: "sweep" (latency of the batched step) or "separate" (also stream every budget alone for
            its own latency; metrics still come from the sweep).
        model_info: description of the model for the tables (checkpoint, preset, random weights).
    Returns:
        The results dict written to ``<out_dir>/<task>.json`` (groups, methods, summary, files).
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
    groups = plan_eval(task, data_root, datasets, densities, max_sequences)
    output_key = TASK_OUTPUT[task]
    methods = ([FULL_CACHE] if full_cache_baseline else []) + [f"{policy}@{spec.label}" for spec in specs]
    model_info = dict(model_info or {})
    started = time.time()
    results_groups = []
    for group in groups:
        accumulators = {}
        if full_cache_baseline:
            accumulators[FULL_CACHE] = MethodAccumulator(FULL_CACHE, "none", None)
        for spec in specs:
            accumulators[f"{policy}@{spec.label}"] = MethodAccumulator(
                f"{policy}@{spec.label}", policy, spec.label, timing="sweep" if timing == "sweep" else "separate")
        logger.info("%s %s: %d sequence(s)", task, group.label, len(group.sequences))
        for name in group.sequences:
            sequence = load_sequence(group, name)
            images = np.ascontiguousarray(sequence.images, dtype=np.float32)
            logger.info("  %s: %d frames at %dx%d", name, len(images), images.shape[2], images.shape[1])
            if full_cache_baseline:
                _run_full_cache(accumulators[FULL_CACHE], group, sequence, images, params, cfg, camera_mode,
                                output_key)
            if specs:
                _run_budgets(accumulators, group, sequence, images, params, cfg, policy, specs, temp, camera_mode,
                             timing, output_key)
        results_groups.append({
            "dataset": group.dataset, "density": group.density, "label": group.label, "root": str(group.root),
            "sequences": list(group.sequences),
            "methods": {method: accumulators[method].result(task) for method in methods},
            "device_peak_bytes": _device_peak_bytes(),
        })
    results = {
        "task": task, "data_root": str(Path(data_root).expanduser()), "policy": policy, "temp": float(temp),
        "budget_labels": [spec.label for spec in specs],
        "budgets": [{"label": spec.label, "kind": spec.kind, "value": spec.value} for spec in specs],
        "full_cache_baseline": bool(full_cache_baseline), "camera_mode": camera_mode, "timing": timing,
        "max_sequences": max_sequences, "device": _device_description(), "model": model_info,
        "methods": methods, "groups": results_groups, "summary": _summarise(methods, results_groups),
        "seconds": time.time() - started, "peak_rss_mib": peak_rss_mib(),
    }
    tables.write_tables(results, out_dir)
    return results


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

Every budget runs in one batched sweep per sequence, next to the full-cache baseline. Datasets are read under
--data ROOT in the folders 7scenes, neural_rgbd, sintel, kitti and tum, in the upstream preprocessing's layouts."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=PROG, description=DESCRIPTION,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("task", choices=list(TASK_DATASETS), help="which benchmark")
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--data", metavar="ROOT", help="folder holding the datasets")
    source.add_argument("--fake-data", action="store_true",
                        help="generate a tiny fake tree of every dataset into OUT/fake_data and evaluate on it")
    parser.add_argument("--checkpoint", metavar="CKPT",
                        help="orbax directory from `evict3r-jax convert`, or a torch .pth (converted and cached); "
                             "without it: RANDOM weights of --preset")
    parser.add_argument("--preset", help="model preset (default: the checkpoint's, or tiny without a checkpoint)")
    parser.add_argument("--policy", default=DEFAULT_POLICY, choices=sorted(p for p in POLICIES if p != "none"))
    parser.add_argument("--budgets", default=",".join(f"{b:g}" for b in DEFAULT_BUDGETS),
                        help="comma-separated: fractions P of each sequence's full cache (0.5), per-layer tokens "
                             "(2000tok) or KV-cache bytes (512MB); '' for the baseline only (default %(default)s)")
    parser.add_argument("--temp", type=float, default=DEFAULT_TEMP, help="allocation temperature (default 1.5)")
    parser.add_argument("--out", required=True, metavar="DIR", help="output folder for the tables")
    parser.add_argument("--datasets", help="comma-separated subset of the task's datasets")
    parser.add_argument("--densities", help="recon only: comma-separated densities (1x,2x,8x / 1x,2.5x,10x)")
    parser.add_argument("--max-sequences", type=int, metavar="N", help="first N sequences of each dataset")
    parser.add_argument("--no-baseline", action="store_true", help="skip the full-cache baseline")
    parser.add_argument("--camera-mode", default="upstream", choices=["upstream", "per_iteration"])
    parser.add_argument("--timing", default="sweep", choices=list(TIMINGS),
                        help="latency of the batched sweep (default) or of each budget streamed alone")
    parser.add_argument("--seed", type=int, default=0, help="seed of the random weights (no checkpoint)")
    parser.add_argument("--cache-dir", help="where converted torch checkpoints are cached")
    parser.add_argument("--log-level", default="info", choices=["debug", "info", "warning", "error"])
    return parser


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

    parser = build_parser()
    args = parser.parse_args(list(sys.argv[1:] if argv is None else argv))
    handler = _setup_logging(args.log_level)
    debug = args.log_level == "debug"
    try:
        specs = parse_budgets(args.budgets)
        if not specs and args.no_baseline:
            raise EvalError("nothing to run: --budgets is empty and --no-baseline is given")
        out_dir = Path(args.out).expanduser()
        if out_dir.exists() and not out_dir.is_dir():
            raise EvalError(f"option --out: {out_dir} exists and is not a folder")
        if args.fake_data:
            from evict3r_jax.eval.fake_data import write_fake_datasets

            data_root = out_dir / FAKE_DATA_DIR
            logger.info("writing a fake dataset tree into %s", data_root)
            write_fake_datasets(data_root)
        else:
            data_root = Path(args.data).expanduser()
        # Layout checks before any weights are loaded.
        plan_eval(args.task, data_root, _split(args.datasets), _split(args.densities), args.max_sequences)
        from evict3r_jax import runner

        loaded = runner.load_model(args.checkpoint, args.preset, cache_dir=args.cache_dir, seed=args.seed,
                                   random_weights=args.checkpoint is None)  # the paper's benchmarks: real video
        if loaded.random_weights:
            banner = "!" * 100
            sys.stderr.write(f"{banner}\n{runner.RANDOM_WEIGHTS_WARNING}\n{banner}\n")
        model_info = {"config_name": loaded.config_name, "checkpoint": loaded.checkpoint,
                      "random_weights": loaded.random_weights, "seed": args.seed if loaded.random_weights else None}
        results = run_eval(args.task, data_root, params=loaded.params, cfg=loaded.cfg,
                           datasets=_split(args.datasets), policy=args.policy, budgets=specs_to_input(specs),
                           temp=args.temp, full_cache_baseline=not args.no_baseline, out_dir=out_dir,
                           max_sequences=args.max_sequences, densities=_split(args.densities),
                           camera_mode=args.camera_mode, timing=args.timing, model_info=model_info)
        sys.stdout.write(Path(results["files"]["markdown"]).read_text(encoding="utf-8"))
        sys.stdout.write("\nwrote " + ", ".join(results["files"].values()) + "\n")
        sys.stdout.flush()
        return EXIT_OK
    except KeyboardInterrupt:
        return _fail("interrupted", EXIT_INTERRUPTED)
    except (ds.DatasetLayoutError, EvalError, InputError, FileNotFoundError) as error:
        if debug:
            traceback.print_exc()
        return _fail(str(error), EXIT_USAGE)
    except Exception as error:  # noqa: BLE001 - an internal error: show everything
        traceback.print_exc()
        return _fail(f"{type(error).__name__}: {error}", EXIT_ERROR)
    finally:
        if handler is not None:
            logging.getLogger("evict3r_jax").removeHandler(handler)


def specs_to_input(specs: list[BudgetSpec]) -> list[str]:
    """Parsed budgets back to the strings ``parse_budgets`` reads (labels are the user's text)."""
    return [spec.label for spec in specs]


if __name__ == "__main__":
    sys.exit(main())

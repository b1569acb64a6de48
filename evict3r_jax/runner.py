"""The streaming job behind ``evict3r-jax run``, usable from Python and notebooks.

    from evict3r_jax import runner
    summary = runner.run_example("out/example", n_frames=8, size=112)        # built-in synthetic room
    summary = runner.run_stream_to_dir("frames/", "out/scene", checkpoint="ckpt/streamvggt_1b")

A run validates everything it can before it starts (input, options, checkpoint, cache size), then streams the
frames one at a time through the jitted step and writes every frame's results as soon as they exist:

    DIR/frames/<name>.npz     depth, depth_conf, world_points, world_points_conf, pose_enc, extrinsic, intrinsic,
                              image (uint8, the model's input, for colouring the point cloud)
    DIR/depth/<name>.png      colour-mapped depth preview

and at the end (also when the stream stops early, for the frames done):

    DIR/points.ply            merged coloured point cloud, filtered by confidence
    DIR/trajectory_tum.txt    camera-to-world poses (TUM format; timestamp = source frame number)
    DIR/intrinsics.json       per-frame intrinsics of the model's input pixels
    DIR/scene.glb             optional: point cloud and camera frusta (needs trimesh)
    DIR/summary.json          frames, timings, cache bytes, memory, per-layer cache occupancy, completion

A stream interrupted at frame k (an exception, a bad frame, Ctrl-C) keeps frames 0..k-1, writes the files
above for them with ``completed: false, stopped_at: k``, and re-raises the original exception with the
summary attached as ``error.summary``. Every writer is atomic, so nothing on disk is ever half-written.

User mistakes raise ``RunError`` (a ``evict3r_jax.io.InputError``), whose message names the option or file.
"""

from __future__ import annotations

import collections
import concurrent.futures
import dataclasses
import hashlib
import importlib.util
import logging
import os
import platform
import resource
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from evict3r_jax import config as config_lib
from evict3r_jax import io as eio

logger = logging.getLogger(__name__)

DEFAULT_CACHE_DIR = Path("~/.cache/evict3r-jax")
DEFAULT_PRESET_WITHOUT_CHECKPOINT = "tiny"
DEFAULT_CONVERT_PRESET = "streamvggt_1b"
DEFAULT_CONF_PERCENTILE = 50.0  # keep the more confident half of the points, as upstream's demo does
DEFAULT_MAX_POINTS = 4_000_000
DEFAULT_EXAMPLE_FRAMES = 16
DEFAULT_POLICY = "evict3r"  # what a --budget without a --policy runs
SUPPORTED_DTYPES = ("float32", "bfloat16")
CAMERA_MODES = ("upstream", "per_iteration")
TORCH_SUFFIXES = (".pth", ".pt", ".bin", ".safetensors")
RANDOM_WEIGHTS_WARNING = (
    "!!! RANDOM WEIGHTS !!! no checkpoint given: the model runs with RANDOM WEIGHTS, so depth, points and poses mean nothing "
    "(convert one with `evict3r-jax convert checkpoints.pth DIR` and pass --checkpoint DIR)"
)
# Output names inside DIR.
FRAMES_DIR, DEPTH_DIR, EXAMPLE_INPUT_DIR = "frames", "depth", "input"
POINTS_PLY, TRAJECTORY_TUM, INTRINSICS_JSON, SCENE_GLB, SUMMARY_JSON = (
    "points.ply", "trajectory_tum.txt", "intrinsics.json", "scene.glb", "summary.json")


class RunError(eio.InputError):
    """A problem with the user's input, options or checkpoint; the message names the culprit."""


# ----------------------------------------------------------------------------------------------------
# Model: checkpoint or random weights
# ----------------------------------------------------------------------------------------------------


@dataclass
class LoadedModel:
    """Parameters with their config and where they came from."""

    params: Any
    cfg: config_lib.ModelConfig
    config_name: str                       # a preset name, or "custom" for a checkpoint of another architecture
    checkpoint: str | None                 # the path the user gave, None for random weights
    converted_dir: str | None = None       # the orbax directory actually loaded (the cache entry for a .pth)
    random_weights: bool = False
    conversion: dict | None = None         # the converter's report when a torch file was converted now


def preset_name_of(cfg: config_lib.ModelConfig) -> str:
    """The preset a config equals, or "custom"."""
    for name, make in config_lib.PRESETS.items():
        if make() == cfg:
            return name
    return "custom"


def _preset(name: str) -> config_lib.ModelConfig:
    try:
        return config_lib.preset(name)
    except ValueError as error:
        raise RunError(f"option --preset: {error}") from None


def report_dict(report) -> dict:
    """A converter report as plain data (for summary.json and the convert command's output)."""
    return {
        "mapped": int(report.mapped),
        "skipped_track_head": len(report.skipped),
        "unmapped": list(report.unmapped),
        "unfilled": list(report.unfilled),
        "mismatched": list(report.mismatched),
        "duplicated": list(getattr(report, "duplicated", [])),
    }


def describe_report(report) -> str:
    """Multi-line human-readable converter report: mapped, skipped track-head keys, offenders."""
    lines = [report.summary()]
    if report.skipped:
        prefixes = collections.Counter(".".join(key.split(".")[:2]) for key in report.skipped)
        lines.append("skipped (recognised, not ported): " +
                     ", ".join(f"{prefix}.* ({count})" for prefix, count in sorted(prefixes.items())))
    return "\n".join(lines)


def _load_torch(path: Path):
    from weights_convert import ConversionError, load_torch_state_dict

    try:
        return load_torch_state_dict(path)
    except ConversionError as error:
        raise RunError(f"checkpoint {path}: {error}") from error
    except ImportError as error:
        raise RunError(f"reading checkpoint {path} needs {error.name or 'torch'} "
                       "(pip install 'evict3r-jax[convert]')") from error
    except FileNotFoundError as error:
        raise RunError(f"checkpoint {path} does not exist") from error
    except Exception as error:  # torch's unpickling errors come in many types
        raise RunError(f"checkpoint {path} is unreadable: {type(error).__name__}: {error}") from error


REPORT_ITEMS_SHOWN = 12


def describe_offenders(report, limit: int | None = REPORT_ITEMS_SHOWN) -> str:
    """The converter's refusal: its summary line, then each list of offenders (at most ``limit`` of each)."""
    lines = [report.summary().splitlines()[0]]
    for title, items in (("unmapped source keys", report.unmapped), ("unfilled target leaves", report.unfilled),
                         ("shape mismatches", report.mismatched),
                         ("duplicated targets", getattr(report, "duplicated", []))):
        if items:
            lines.append(f"{title} ({len(items)}):")
            shown = items if limit is None else items[:limit]
            lines.extend(f"  {item}" for item in shown)
            if len(items) > len(shown):
                lines.append(f"  ... and {len(items) - len(shown)} more (--log-level debug lists them all)")
    return "\n".join(lines)


def _matching_presets(shapes: dict, exclude: config_lib.ModelConfig) -> list[str]:
    """Presets whose architecture a state-dict layout fits (to suggest --preset); nothing is allocated."""
    from evict3r_jax import model
    from weights_convert.convert import plan

    found = []
    for name, make in config_lib.PRESETS.items():
        cfg = make()
        if cfg == exclude:
            continue
        try:
            if plan(shapes, model.abstract_params(cfg))[0].ok:
                found.append(name)
        except Exception:  # noqa: BLE001 - a suggestion only
            continue
    return found


def convert_torch_checkpoint(path: str | os.PathLike, cfg: config_lib.ModelConfig):
    """A torch .pth/.safetensors file -> (params, report); RunError listing the offenders when it does not fit."""
    from evict3r_jax import model
    from weights_convert import ConversionError, convert_state_dict
    from weights_convert.convert import plan

    path = Path(path)
    state_dict = _load_torch(path)
    try:
        params, report = convert_state_dict(state_dict, cfg)
    except ConversionError as error:
        shapes = {key: tuple(value.shape) for key, value in state_dict.items()}
        report = plan(shapes, model.abstract_params(cfg))[0]
        full = logger.isEnabledFor(logging.DEBUG)
        message = f"checkpoint {path} does not fit preset {preset_name_of(cfg)!r}:\n" + \
            describe_offenders(report, None if full else REPORT_ITEMS_SHOWN)
        others = _matching_presets(shapes, cfg)
        if others:
            message += f"\nit fits preset {others[0]!r}: pass --preset {others[0]}"
        raise RunError(message) from error
    return params, report


def convert_checkpoint(source: str | os.PathLike, destination: str | os.PathLike,
                       preset: str = DEFAULT_CONVERT_PRESET):
    """Convert a torch checkpoint into an orbax directory (the ``convert`` command). Returns the report."""
    from weights_convert import save_checkpoint

    source, destination = Path(source).expanduser(), Path(destination).expanduser()
    if not source.is_file():
        raise RunError(f"checkpoint {source} does not exist" if not source.exists()
                       else f"checkpoint {source} is not a file")
    if destination.exists() and not destination.is_dir():
        raise RunError(f"output {destination} exists and is not a directory")
    cfg = _preset(preset)
    params, report = convert_torch_checkpoint(source, cfg)
    save_checkpoint(destination, params, cfg)
    logger.info("wrote %s (preset %s)", destination, preset)
    return report


def _cache_entry(path: Path, preset: str, cache_dir: Path) -> Path:
    stat = path.stat()
    key = f"{path.resolve()}|{stat.st_size}|{stat.st_mtime_ns}|{preset}"
    digest = hashlib.sha256(key.encode()).hexdigest()[:16]
    return cache_dir / f"{path.stem}-{preset}-{digest}"


def _load_orbax(directory: Path):
    from weights_convert import load_checkpoint

    try:
        return load_checkpoint(directory)
    except FileNotFoundError as error:
        raise RunError(f"checkpoint {directory}: {error}") from error
    except Exception as error:  # orbax reports missing/extra leaves and shape mismatches with many types
        text = "\n".join(line for line in str(error).splitlines() if "partial_restore" not in line)
        raise RunError(f"checkpoint {directory} does not match its config (missing, extra or misshapen "
                       f"parameters; {type(error).__name__}):\n{text}") from error


def resolve_config(checkpoint: str | os.PathLike | None = None, preset: str | None = None):
    """(config, its name) that ``load_model`` will load, without loading any weights (cheap checks first)."""
    if checkpoint is None:
        name = preset or DEFAULT_PRESET_WITHOUT_CHECKPOINT
        return _preset(name), name
    path = Path(checkpoint).expanduser()
    if not path.exists():
        raise RunError(f"option --checkpoint: {path} does not exist")
    if path.is_dir():
        from weights_convert.checkpoint import CONFIG_FILE, config_from_dict

        try:
            cfg = config_from_dict(eio.read_json(path / CONFIG_FILE))
        except FileNotFoundError:
            raise RunError(f"option --checkpoint: {path} is not a checkpoint directory (no {CONFIG_FILE}; "
                           "make one with `evict3r-jax convert`)") from None
        except (ValueError, TypeError, KeyError) as error:
            raise RunError(f"checkpoint {path}: {CONFIG_FILE} is not a valid config: {error}") from error
        name = preset_name_of(cfg)
        if preset is not None and _preset(preset) != cfg:
            raise RunError(f"option --preset {preset}: checkpoint {path} holds a different architecture "
                           f"({name}); leave --preset out to use the checkpoint's")
        return cfg, name
    if path.suffix.lower() not in TORCH_SUFFIXES:
        raise RunError(f"option --checkpoint: {path} is neither a checkpoint directory nor a torch file "
                       f"({', '.join(TORCH_SUFFIXES)})")
    name = preset or DEFAULT_CONVERT_PRESET
    return _preset(name), name


def load_model(checkpoint: str | os.PathLike | None = None, preset: str | None = None,
               cache_dir: str | os.PathLike | None = None, seed: int = 0) -> LoadedModel:
    """Parameters for a run.

    checkpoint: None (random weights of ``preset``, default "tiny"), an orbax directory written by ``convert``
        (its config is used; a ``preset`` that disagrees is an error), or a torch .pth/.pt/.safetensors file,
        converted onto ``preset`` (default streamvggt_1b) and cached under ``cache_dir`` keyed by the file's
        path, size and mtime, so the next run loads the cached orbax directory.
    """
    cfg, name = resolve_config(checkpoint, preset)
    if checkpoint is None:
        from evict3r_jax import model

        logger.warning("%s", RANDOM_WEIGHTS_WARNING)
        return LoadedModel(model.init_params(cfg, seed=seed), cfg, name, None, random_weights=True)
    path = Path(checkpoint).expanduser()
    if path.is_dir():
        params, cfg = _load_orbax(path)
        logger.info("loaded checkpoint %s (%s)", path, name)
        return LoadedModel(params, cfg, name, str(checkpoint), str(path))
    from weights_convert import save_checkpoint

    cache_root = Path(cache_dir if cache_dir is not None else DEFAULT_CACHE_DIR).expanduser()
    entry = _cache_entry(path, name, cache_root)
    from weights_convert.checkpoint import CONFIG_FILE

    if (entry / CONFIG_FILE).exists():
        logger.info("using the converted copy of %s in %s", path, entry)
        params, cfg = _load_orbax(entry)
        return LoadedModel(params, cfg, name, str(checkpoint), str(entry))
    logger.info("converting %s onto preset %s (cached in %s)", path, name, entry)
    params, report = convert_torch_checkpoint(path, cfg)
    logger.info("%s", describe_report(report))
    staging = None
    try:
        cache_root.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(prefix=f".{entry.name}.", dir=cache_root))
        save_checkpoint(staging, params, cfg)
        os.replace(staging, entry)  # atomic: a half-written conversion is never taken for a cached one
        staging = None
    except Exception as error:  # noqa: BLE001 - the run goes on with the params in memory
        logger.warning("could not cache the converted checkpoint in %s: %s", entry, error)
    finally:
        if staging is not None:
            shutil.rmtree(staging, ignore_errors=True)
    return LoadedModel(params, cfg, name, str(checkpoint), str(entry), conversion=report_dict(report))


# ----------------------------------------------------------------------------------------------------
# Checks before the stream starts
# ----------------------------------------------------------------------------------------------------


def _check_options(*, dtype, camera_mode, capacity_frames, camera_capacity_frames, conf_percentile,
                   conf_threshold, max_points, glb, stride, max_frames, mode, size):
    if dtype not in SUPPORTED_DTYPES:
        raise RunError(f"option --dtype {dtype}: choose one of {', '.join(SUPPORTED_DTYPES)}")
    if camera_mode not in CAMERA_MODES:
        raise RunError(f"option --camera-mode {camera_mode}: choose one of {', '.join(CAMERA_MODES)}")
    if mode not in eio.PREPROCESS_MODES:
        raise RunError(f"option --mode {mode}: choose one of {', '.join(eio.PREPROCESS_MODES)}")
    if int(size) != size or size < 14 or size % 14:
        raise RunError(f"option --size {size}: must be a positive multiple of 14 (the patch size)")
    if int(stride) != stride or stride < 1:
        raise RunError(f"option --stride {stride}: must be an integer >= 1")
    if max_frames is not None and (int(max_frames) != max_frames or max_frames < 1):
        raise RunError(f"option --max-frames {max_frames}: must be an integer >= 1")
    if capacity_frames is not None and (int(capacity_frames) != capacity_frames or capacity_frames < 1):
        raise RunError(f"option --capacity-frames {capacity_frames}: must be an integer >= 1")
    if camera_capacity_frames is not None and (int(camera_capacity_frames) != camera_capacity_frames
                                               or camera_capacity_frames < 2):
        raise RunError(f"option --camera-capacity-frames {camera_capacity_frames}: must be an integer >= 2 "
                       "(frame 0 plus the current one)")
    if conf_percentile is not None and not 0 <= conf_percentile <= 100:
        raise RunError(f"option --conf-percentile {conf_percentile}: must be within [0, 100]")
    if conf_threshold is not None and not np.isfinite(conf_threshold):
        raise RunError(f"option --conf-threshold {conf_threshold}: must be a finite number")
    if max_points is not None and max_points < 1:
        raise RunError(f"option --max-points {max_points}: must be >= 1")
    if glb and importlib.util.find_spec("trimesh") is None:
        raise RunError("option --glb needs the optional package trimesh (pip install trimesh)")


def _memory_limit(device) -> tuple[int | None, str]:
    """(bytes the device can hold or None, a description)."""
    try:
        stats = device.memory_stats()
    except Exception:  # noqa: BLE001 - backends without memory stats
        stats = None
    if stats and stats.get("bytes_limit"):
        return int(stats["bytes_limit"]), f"memory of {device}"
    if device.platform == "cpu":
        try:
            return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"), "physical memory of this machine"
        except (ValueError, OSError, AttributeError):
            pass
    return None, str(device)


def _tree_bytes(tree) -> int:
    import jax

    return sum(int(np.prod(leaf.shape)) * np.dtype(leaf.dtype).itemsize for leaf in jax.tree_util.tree_leaves(tree))


def cache_bytes_by_part(state) -> dict[str, int]:
    """Bytes of a stream state (or its ShapeDtypeStructs) by part, plus the total of every leaf."""
    from evict3r_jax import cache

    def size(*leaves):
        return _tree_bytes(list(leaves))

    if hasattr(cache, "cache_bytes") and not _is_abstract(state):
        parts = {key: int(value) for key, value in cache.cache_bytes(state).items()}
    else:
        kv = state.kv
        parts = {"kv_keys_values": size(kv.k, kv.v), "kv_metadata": size(kv.valid, kv.frame_id, kv.token_id),
                 "camera_cache": size(state.camera)}
    total = _tree_bytes(state)
    other = total - sum(parts.values())
    if other > 0:
        parts["other"] = other
    parts["total"] = total
    return parts


def _is_abstract(tree) -> bool:
    import jax

    return any(isinstance(leaf, jax.ShapeDtypeStruct) for leaf in jax.tree_util.tree_leaves(tree))


def _gib(n: int) -> str:
    return f"{n / 2**30:.2f} GiB"


def policy_for(policy: str | None, budget) -> str:
    """The policy a run uses: a budget alone means the default eviction policy; nothing at all keeps every token."""
    if policy is not None:
        return policy
    return DEFAULT_POLICY if budget is not None else "none"


def describe_cache(policy: str, budget, capacity_frames: int | None, capacity_tokens: int, total_bytes: int) -> str:
    """One phrase for the log: what bounds the cache (a budget under a policy, or a capacity in frames)."""
    if policy == "none":
        return f"full cache of {capacity_frames} frames, {_gib(total_bytes)}"
    return f"policy {policy}, budget {budget}, {capacity_tokens} tokens per layer, {_gib(total_bytes)}"


# ----------------------------------------------------------------------------------------------------
# The run
# ----------------------------------------------------------------------------------------------------


@dataclass
class _FrameRecord:
    index: int
    source_index: int
    name: str
    npz: Path
    extrinsic: np.ndarray
    intrinsic: np.ndarray
    write_ms: float


@dataclass
class _Writer:
    """Writes frames on one background thread (in order) while the next frame is computed.

    ``done`` holds the records of frames fully written, always a prefix of the stream; the first write
    that fails is re-raised by ``submit`` or ``drain``.
    """

    max_pending: int = 2
    done: list = field(default_factory=list)

    def __post_init__(self):
        self._pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="evict3r-writer")
        self._pending: collections.deque = collections.deque()
        self._failed: BaseException | None = None

    def _collect(self, future):
        try:
            record = future.result()
        except BaseException as error:  # noqa: BLE001 - re-raised below
            self._failed = self._failed or error
        else:
            if self._failed is None:
                self.done.append(record)

    def submit(self, fn: Callable, *args):
        self._pending.append(self._pool.submit(fn, *args))
        while len(self._pending) > self.max_pending:
            self._collect(self._pending.popleft())
        if self._failed is not None:
            raise self._failed

    def drain(self, raise_error: bool = True):
        while self._pending:
            self._collect(self._pending.popleft())
        self._pool.shutdown(wait=True)
        if raise_error and self._failed is not None:
            raise self._failed


def _write_frame(out_dir: Path, name: str, frame, outputs: dict) -> _FrameRecord:
    start = time.perf_counter()
    npz = out_dir / FRAMES_DIR / f"{name}.npz"
    eio.write_frame_npz(npz, **{key: outputs[key] for key in eio.FRAME_NPZ_KEYS}, image=frame.image)
    eio.write_depth_preview(out_dir / DEPTH_DIR / f"{name}.png", outputs["depth"])
    return _FrameRecord(frame.index, frame.source_index, name, npz,
                        np.asarray(outputs["extrinsic"], np.float64), np.asarray(outputs["intrinsic"], np.float64),
                        (time.perf_counter() - start) * 1e3)


def _peak_rss_bytes() -> int:
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return int(peak if sys.platform == "darwin" else peak * 1024)


def _device_memory(device) -> dict | None:
    try:
        stats = device.memory_stats()
    except Exception:  # noqa: BLE001
        return None
    if not stats:
        return None
    keys = ("bytes_in_use", "peak_bytes_in_use", "bytes_limit", "largest_alloc_size", "num_allocs")
    return {key: int(stats[key]) for key in keys if key in stats}


@dataclass
class _StatsTotals:
    """Running totals of the step's device stats (bounded memory however long the stream)."""

    last: dict | None = None
    overflow: np.ndarray | None = None     # [L] frames that did not fit, per layer
    evicted: np.ndarray | None = None      # [L] tokens evicted, per layer (when the step reports evictions)
    camera_dropped: list = field(default_factory=list)

    def add(self, stats: dict):
        self.last = stats
        if "overflow" in stats:
            overflow = np.asarray(stats["overflow"], np.int64)
            self.overflow = overflow if self.overflow is None else self.overflow + overflow
        if "evicted" in stats:
            evicted = np.asarray(stats["evicted"], np.int64)
            self.evicted = evicted if self.evicted is None else self.evicted + evicted
        if int(stats.get("camera_dropped_frame", -1)) >= 0:
            self.camera_dropped.append(int(stats["camera_dropped_frame"]))


def _stats_to_host(stats: dict) -> dict:
    return {key: np.asarray(value) for key, value in stats.items()}


def _jsonable_stats(stats: dict) -> dict:
    return {key: value.tolist() for key, value in stats.items()}


_STEP_FUNCTIONS: dict = {}


def jitted_step(cfg: config_lib.ModelConfig, camera_mode: str = "upstream", policy: str = "none"):
    """``stream.make_step(cfg, policy=..., camera_mode=...)``, memoised per process: a second run of the same
    config and image size (a notebook, the tests) reuses the compiled program instead of compiling it again."""
    from evict3r_jax import stream

    key = (cfg, camera_mode, policy, stream.make_step)  # a replaced make_step (tests) gets its own entry
    if key not in _STEP_FUNCTIONS:
        _STEP_FUNCTIONS[key] = stream.make_step(cfg, policy=policy, camera_mode=camera_mode)
    return _STEP_FUNCTIONS[key]


def _progress_bar(total, enabled: bool):
    if not enabled:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, unit="frame", file=sys.stderr, dynamic_ncols=True, desc="streaming", leave=True)


def run_stream_to_dir(
    input: str | os.PathLike,
    out_dir: str | os.PathLike,
    *,
    checkpoint: str | os.PathLike | None = None,
    preset: str | None = None,
    cache_dir: str | os.PathLike | None = None,
    model: LoadedModel | None = None,
    mode: str = "crop",
    size: int = eio.DEFAULT_TARGET_SIZE,
    stride: int = 1,
    max_frames: int | None = None,
    dtype: str = "float32",
    camera_mode: str = "upstream",
    capacity_frames: int | None = None,
    camera_capacity_frames: int | None = None,
    policy: str | None = None,
    budget: str | None = None,
    temp: float = 1.5,
    window: int = 0,
    headroom: float = 1.5,
    conf_percentile: float | None = None,
    conf_threshold: float | None = None,
    max_points: int | None = DEFAULT_MAX_POINTS,
    glb: bool = False,
    progress: bool = True,
    seed: int = 0,
    example: dict | None = None,
) -> dict:
    """Stream ``input`` (a folder of images, a glob, an image or a video) into ``out_dir``; returns the summary.

    model: an already loaded ``LoadedModel`` (e.g. from ``load_model``); otherwise ``checkpoint``/``preset``/
        ``cache_dir`` are passed to ``load_model``.
    capacity_frames: KV-cache capacity in frames. With ``policy="none"`` (default: the number of frames, when it
        can be counted) nothing is evicted, so it must hold every frame of the stream.
    policy / budget / temp / window / headroom: eviction (``evict3r_jax.eviction``; a budget without a policy
        runs ``evict3r``, neither keeps every token); ``budget`` as
        ``budgets.Budget.parse`` reads it: "0.3" (a fraction of the stream's length), "4000tok" (tokens per
        layer) or "512MB" (the whole cache). The cache is then sized by the budget, whatever the length.
    conf_percentile / conf_threshold: the merged point cloud's confidence filter (default: percentile 50).
    max_points: at most this many points in points.ply (a seeded uniform subset).
    example: for ``run_example``: what to record about the generated input.
    See the module docstring for what is written and what happens when the stream stops early.
    """
    started_at = time.time()
    _check_options(dtype=dtype, camera_mode=camera_mode, capacity_frames=capacity_frames,
                   camera_capacity_frames=camera_capacity_frames, conf_percentile=conf_percentile,
                   conf_threshold=conf_threshold, max_points=max_points, glb=glb, stride=stride,
                   max_frames=max_frames, mode=mode, size=size)
    if conf_percentile is None and conf_threshold is None:
        conf_percentile = DEFAULT_CONF_PERCENTILE
    out_dir = Path(out_dir).expanduser()
    if out_dir.exists() and not out_dir.is_dir():
        raise RunError(f"option --out: {out_dir} exists and is not a directory")

    # Input: resolve, check every header, count.
    source = eio.list_frames(input)
    source_size = eio.check_frame_sizes(source)
    n_frames = eio.count_frames(source, stride=stride, max_frames=max_frames)
    from evict3r_jax.budgets import Budget
    from evict3r_jax.eviction import POLICIES

    policy = policy_for(policy, budget)
    if policy not in POLICIES:
        raise RunError(f"option --policy {policy}: choose one of {', '.join(sorted(POLICIES))}")
    budget_spec = None
    if policy != "none":
        if budget is None:
            raise RunError(f"option --policy {policy}: needs --budget (e.g. 0.3, 4000tok or 512MB)")
        try:
            budget_spec = Budget.parse(str(budget), horizon_frames=n_frames)
        except ValueError as error:
            raise RunError(f"option --budget {budget}: {error}") from error
    elif budget is not None:
        raise RunError(f"option --budget {budget}: policy 'none' keeps every token, so it takes no budget "
                       "(leave --policy out for the default evict3r)")
    if policy == "none" and capacity_frames is None:
        if n_frames is None:
            raise RunError(f"video {source.description} does not say how many frames it has: pass --max-frames "
                           "or --capacity-frames to size the cache")
        capacity_frames = n_frames
    elif policy == "none" and n_frames is not None and capacity_frames < n_frames:
        raise RunError(f"option --capacity-frames {capacity_frames}: the stream has {n_frames} frames and policy "
                       f"'none' evicts nothing, so the cache must hold all of them (--capacity-frames {n_frames}, "
                       f"--max-frames {capacity_frames}, or an eviction --policy with a --budget)")
    if policy.startswith("evict3r_official") and n_frames is None:
        raise RunError(f"option --policy {policy}: the official procedure needs the stream's length; pass "
                       "--max-frames")
    width, height = eio.output_size(*source_size, mode=mode, target=size)

    # Model and cache size, before anything is allocated.
    import jax
    import jax.numpy as jnp

    from evict3r_jax import model as model_lib
    from evict3r_jax import stream

    cfg = model.cfg if model is not None else resolve_config(checkpoint, preset)[0]
    device = jax.devices()[0]
    compute_dtype = jnp.bfloat16 if dtype == "bfloat16" else jnp.float32

    def make_state():
        return stream.init_state(cfg, (height, width), capacity_frames, policy=policy, budget=budget_spec,
                                 temp=temp, window=window, headroom=headroom, horizon_frames=n_frames,
                                 camera_capacity_frames=camera_capacity_frames, dtype=compute_dtype)

    try:
        abstract_state = jax.eval_shape(make_state)
    except ValueError as error:
        culprit = f"--budget {budget}" if policy != "none" else f"--capacity-frames {capacity_frames}"
        raise RunError(f"option {culprit}: {error}") from error
    cache_parts = cache_bytes_by_part(abstract_state)
    params_bytes = _tree_bytes(model_lib.abstract_params(cfg))
    limit, where = _memory_limit(device)
    if limit is not None and cache_parts["total"] + params_bytes > limit:
        raise RunError(f"option --capacity-frames {capacity_frames}: the cache needs {_gib(cache_parts['total'])} "
                       f"(plus {_gib(params_bytes)} of weights), more than the {_gib(limit)} {where}")
    loaded = model if model is not None else load_model(checkpoint, preset, cache_dir, seed)

    warnings = [RANDOM_WEIGHTS_WARNING] if loaded.random_weights else []
    (out_dir / FRAMES_DIR).mkdir(parents=True, exist_ok=True)
    (out_dir / DEPTH_DIR).mkdir(parents=True, exist_ok=True)

    summary: dict[str, Any] = {
        "completed": False,
        "stopped_at": None,
        "error": None,
        "status": "running",
        "frames": 0,
        "frames_expected": n_frames,
        "random_weights": loaded.random_weights,
        "warnings": warnings,
        "input": {
            "path": str(input), "kind": source.kind, "source_files": len(source.paths) if source.kind == "images"
            else 1, "original_size": list(source_size), "mode": mode, "size": size, "stride": stride,
            "max_frames": max_frames, "image_width": width, "image_height": height,
            **({"example": example} if example else {}),
        },
        "model": {
            "config_name": loaded.config_name, "checkpoint": loaded.checkpoint,
            "converted_checkpoint_dir": loaded.converted_dir, "random_weights": loaded.random_weights,
            "seed": seed if loaded.random_weights else None, "dtype": dtype, "camera_mode": camera_mode,
            "policy": policy, "budget": budget, "temp": temp, "window": window, "headroom": headroom,
            "parameters": int(sum(int(np.prod(x.shape)) for x in jax.tree_util.tree_leaves(loaded.params))),
            "parameter_bytes": params_bytes, "conversion": loaded.conversion,
            "config": dataclasses.asdict(cfg),
        },
        "cache": {
            "capacity_frames": capacity_frames, "camera_capacity_frames": camera_capacity_frames,
            "tokens_per_frame": cfg.tokens_per_frame(height, width),
            "capacity_tokens_per_layer": int(abstract_state.kv.valid.shape[-1]),
            "bytes": cache_parts,
        },
        "device": {"platform": device.platform, "name": str(device), "kind": getattr(device, "device_kind", None)},
        "versions": {"python": platform.python_version(), "jax": jax.__version__, "numpy": np.__version__},
        "started_at": time.strftime("%Y-%m-%dT%H:%M:%S%z", time.localtime(started_at)),
    }
    summary_path = out_dir / SUMMARY_JSON
    eio.write_json(summary_path, summary)  # a run killed outright still leaves "completed": false behind
    logger.info("streaming %s frames of %dx%d from %s into %s (preset %s, %s)", "?" if n_frames is None else n_frames,
                width, height, source.description, out_dir, loaded.config_name,
                describe_cache(policy, budget, capacity_frames, summary["cache"]["capacity_tokens_per_layer"],
                               cache_parts["total"]))

    writer = _Writer()
    latencies, read_ms = [], []
    totals = _StatsTotals()
    compile_s = None
    used_names: set[str] = set()
    error: BaseException | None = None
    bar = _progress_bar(n_frames, progress)
    capacity_tokens = summary["cache"]["capacity_tokens_per_layer"]
    try:
        params = jax.device_put(loaded.params, device)
        if dtype == "bfloat16":
            params = model_lib.cast_params(params, jnp.bfloat16)
        state = make_state()
        summary["cache"]["bytes"] = cache_bytes_by_part(state)
        summary["cache"]["camera_capacity_frames"] = int(state.camera.valid.shape[-1]) // cfg.camera_iterations
        step_fn = jitted_step(cfg, camera_mode, policy)
        frames = eio.iter_frames(source, mode=mode, target=size, stride=stride, max_frames=max_frames)
        for k in range(sys.maxsize):
            read_start = time.perf_counter()
            frame = next(frames, None)
            if frame is None:
                break
            if policy == "none" and k >= capacity_frames:
                raise RunError(f"option --capacity-frames {capacity_frames}: frame {k} of {source.description} "
                               "does not fit the cache (nothing is evicted yet); pass --max-frames "
                               f"{capacity_frames} or a larger --capacity-frames")
            pixels = jnp.asarray(frame.image, jnp.float32)
            read_ms.append((time.perf_counter() - read_start) * 1e3)
            if k == 0 and hasattr(step_fn, "lower"):
                compile_start = time.perf_counter()
                step_fn = step_fn.lower(params, state, pixels).compile()
                compile_s = time.perf_counter() - compile_start
                logger.info("compiled the step in %.1f s", compile_s)
            step_start = time.perf_counter()
            outputs, state = step_fn(params, state, pixels)
            outputs = jax.device_get(outputs)
            latencies.append((time.perf_counter() - step_start) * 1e3)
            last_stats = _stats_to_host(outputs.pop("stats", {}))
            totals.add(last_stats)
            name = frame.name if frame.name not in used_names else f"{frame.name}_{frame.index:06d}"
            used_names.add(name)
            writer.submit(_write_frame, out_dir, name, frame, outputs)
            if bar is not None:
                valid = int(np.max(last_stats["valid_tokens"])) if "valid_tokens" in last_stats else 0
                bar.set_postfix_str(f"{latencies[-1]:.0f} ms/frame, cache {valid}/{capacity_tokens} tokens "
                                    f"({100 * valid / capacity_tokens:.0f}%)", refresh=False)
                bar.update(1)
    except BaseException as caught:  # noqa: BLE001 - includes KeyboardInterrupt; re-raised after the finals
        error = caught
    finally:
        if bar is not None:
            bar.close()
        try:
            writer.drain(raise_error=False)
        except BaseException as caught:  # noqa: BLE001 - a second Ctrl-C while draining
            error = error or caught
        if writer._failed is not None and error is None:
            error = writer._failed

    done = writer.done
    completed = error is None
    summary.update(completed=completed, stopped_at=None if completed else len(done), frames=len(done),
                   status="completed" if completed else "stopped")
    if error is not None:
        summary["error"] = _error_text(error)
        where = f"frame {len(done)}"
        logger.error("the stream stopped at %s: %s; keeping the %d frames before it", where,
                     summary["error"], len(done))
    _write_finals(out_dir, done, summary, (width, height), conf_percentile, conf_threshold, max_points, glb)
    _finish_summary(summary, done, latencies, read_ms, totals, compile_s, device, started_at, out_dir)
    eio.write_json(summary_path, summary)
    if error is not None:
        error.summary = summary
        raise error
    return summary


def _error_text(error: BaseException) -> str:
    if isinstance(error, KeyboardInterrupt):
        return "interrupted (KeyboardInterrupt)"
    text = str(error)
    return f"{type(error).__name__}: {text}" if not isinstance(error, eio.InputError) else text


def _write_finals(out_dir: Path, done: list, summary: dict, image_size, conf_percentile, conf_threshold,
                  max_points, glb):
    """points.ply, trajectory_tum.txt, intrinsics.json and the optional scene.glb, for the frames done."""
    outputs: dict[str, Any] = {"frames_dir": FRAMES_DIR, "depth_dir": DEPTH_DIR}
    failures = []
    extrinsics = np.array([r.extrinsic for r in done]).reshape(-1, 3, 4)
    intrinsics = np.array([r.intrinsic for r in done]).reshape(-1, 3, 3)

    def attempt(key, fn):
        try:
            fn()
        except Exception as error:  # noqa: BLE001 - one failed final must not lose the others
            logger.error("could not write %s: %s", key, error)
            failures.append(f"{key}: {type(error).__name__}: {error}")

    points = colors = None

    def ply():
        nonlocal points, colors
        points, colors = eio.merge_point_cloud([r.npz for r in done], conf_threshold=conf_threshold,
                                               conf_percentile=conf_percentile, max_points=max_points)
        eio.write_ply(out_dir / POINTS_PLY, points, colors)
        outputs.update(points_ply=POINTS_PLY, points=int(len(points)))

    def tum():
        eio.write_tum(out_dir / TRAJECTORY_TUM, extrinsics, [float(r.source_index) for r in done])
        outputs["trajectory_tum"] = TRAJECTORY_TUM

    def intrinsics_json():
        eio.write_intrinsics_json(out_dir / INTRINSICS_JSON, intrinsics, image_size, [r.name for r in done])
        outputs["intrinsics_json"] = INTRINSICS_JSON

    attempt(POINTS_PLY, ply)
    attempt(TRAJECTORY_TUM, tum)
    attempt(INTRINSICS_JSON, intrinsics_json)
    if glb and points is not None:
        def scene():
            eio.write_glb(out_dir / SCENE_GLB, points, colors, extrinsics, intrinsics, image_size)
            outputs["glb"] = SCENE_GLB

        attempt(SCENE_GLB, scene)
    outputs["summary"] = SUMMARY_JSON
    outputs["point_filter"] = {"conf_percentile": conf_percentile, "conf_threshold": conf_threshold,
                               "max_points": max_points}
    summary["outputs"] = outputs
    if failures:
        summary["output_errors"] = failures


def _finish_summary(summary, done, latencies, read_ms, totals, compile_s, device, started_at, out_dir):
    n = len(done)
    steady = latencies[1:n] if n > 1 else []
    summary["frame_names"] = [r.name for r in done]
    summary["source_indices"] = [r.source_index for r in done]
    summary["timing"] = {
        "compile_s": compile_s,
        "first_step_ms": round(latencies[0], 3) if latencies else None,
        "latency_ms": [round(x, 3) for x in latencies[:n]],
        "latency_ms_mean": float(np.mean(steady)) if steady else None,
        "latency_ms_median": float(np.median(steady)) if steady else None,
        "read_ms": [round(x, 3) for x in read_ms[:n]],
        "write_ms": [round(r.write_ms, 3) for r in done],
        "total_s": time.time() - started_at,
        "note": "latency_ms: one step, dispatch to outputs on the host; compile_s excluded; "
                "mean/median over frames after the first",
    }
    summary["memory"] = {"peak_rss_bytes": _peak_rss_bytes(), "device": _device_memory(device)}
    last = totals.last
    summary["valid_tokens_per_layer"] = last["valid_tokens"].tolist() if last and "valid_tokens" in last else None
    summary["overflow_frames_per_layer"] = totals.overflow.tolist() if totals.overflow is not None else None
    summary["evicted_tokens_per_layer"] = totals.evicted.tolist() if totals.evicted is not None else None
    summary["camera"] = {
        "drops": len(totals.camera_dropped), "dropped_frames": totals.camera_dropped,
        "valid_tokens": int(last["camera_valid_tokens"]) if last and "camera_valid_tokens" in last else None,
    }
    summary["stats_last_frame"] = _jsonable_stats(last) if last else None
    written = {f"{r.name}.npz" for r in done}
    stale = sorted(p.name for p in (out_dir / FRAMES_DIR).glob("*.npz") if p.name not in written)
    if stale:
        message = (f"{out_dir / FRAMES_DIR} also holds {len(stale)} npz files from an earlier run "
                   f"(e.g. {stale[0]}); they are not part of this run's point cloud or trajectory")
        logger.warning("%s", message)
        summary["warnings"].append(message)
    summary["out_dir"] = str(out_dir.resolve())


# ----------------------------------------------------------------------------------------------------
# The built-in example
# ----------------------------------------------------------------------------------------------------


def example_size(size: int = eio.DEFAULT_TARGET_SIZE) -> tuple[int, int]:
    """(width, height) of the example at a model input width: 4:3 like 518x392, so crop mode keeps it as is."""
    return size, max(14, eio.round_to_patch_multiple(size * 392 / 518))


def prepare_example(out_dir: str | os.PathLike, n_frames: int = DEFAULT_EXAMPLE_FRAMES,
                    size: int = eio.DEFAULT_TARGET_SIZE) -> dict:
    """Write the built-in synthetic sequence (frames and ground truth) into ``out_dir/input``."""
    from evict3r_jax import example

    if int(n_frames) != n_frames or n_frames < 1:
        raise RunError(f"option --example-frames {n_frames}: must be an integer >= 1")
    if int(size) != size or size < 14 or size % 14:
        raise RunError(f"option --size {size}: must be a positive multiple of 14 (the patch size)")
    folder = Path(out_dir).expanduser() / EXAMPLE_INPUT_DIR
    files = example.write_example(folder, n_frames, example_size(size))
    return {
        "generator": "evict3r_jax.example", "n_frames": n_frames, "size": list(example_size(size)),
        "folder": str(folder),
        "ground_truth": {"npz": str(files.ground_truth_npz), "json": str(files.ground_truth_json),
                         "trajectory_tum": str(files.trajectory_tum)},
    }


def run_example(out_dir: str | os.PathLike, n_frames: int = DEFAULT_EXAMPLE_FRAMES,
                size: int = eio.DEFAULT_TARGET_SIZE, **kwargs) -> dict:
    """Write the example into ``out_dir/input`` and stream it into ``out_dir`` (kwargs as run_stream_to_dir)."""
    out_dir = Path(out_dir).expanduser()
    if out_dir.exists() and not out_dir.is_dir():
        raise RunError(f"option --out: {out_dir} exists and is not a directory")
    info = prepare_example(out_dir, n_frames, size)
    return run_stream_to_dir(info["folder"], out_dir, size=size, example=info, **kwargs)

"""What a run writes: every frame as it is produced (on a background thread), the files made from all frames at
the end, and summary.json."""

from __future__ import annotations

import collections
import concurrent.futures
import errno
import logging
import resource
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from evict3r_jax import io as eio
from evict3r_jax.runner.options import RunError

logger = logging.getLogger("evict3r_jax.runner")

# Output names inside DIR.
FRAMES_DIR, DEPTH_DIR, EXAMPLE_INPUT_DIR = "frames", "depth", "input"
POINTS_PLY, TRAJECTORY_TUM, INTRINSICS_JSON, SCENE_GLB, SUMMARY_JSON = (
    "points.ply", "trajectory_tum.txt", "intrinsics.json", "scene.glb", "summary.json")
# Everything a run writes into DIR (runner.tracking's files and runner.resume's folder included): what makes
# DIR "another run's folder", and what --overwrite clears (the user's other files there are left alone).
RUN_OUTPUTS = (FRAMES_DIR, DEPTH_DIR, POINTS_PLY, TRAJECTORY_TUM, INTRINSICS_JSON, SCENE_GLB, SUMMARY_JSON,
               "tracks.npz", "tracks.png", "resume")


def earlier_outputs(out_dir: Path, names=RUN_OUTPUTS) -> list[Path]:
    """The outputs of an earlier run in ``out_dir`` (an empty frames/ or depth/ folder counts as none)."""
    found = []
    for name in names:
        path = out_dir / name
        if path.is_dir() and not path.is_symlink():
            if any(path.iterdir()):
                found.append(path)
        elif path.exists() or path.is_symlink():
            found.append(path)
    return found


def refuse_earlier_run(out_dir: Path, overwrite: bool, names=RUN_OUTPUTS) -> list[Path]:
    """RunError naming ``out_dir`` when it holds another run's outputs and ``overwrite`` is not given; returns
    those outputs (what ``clear_outputs`` removes with ``overwrite``)."""
    found = earlier_outputs(out_dir, names) if out_dir.is_dir() else []
    if found and not overwrite:
        shown = ", ".join(p.name + ("/" if p.is_dir() else "") for p in found[:4])
        raise RunError(f"option --out {out_dir}: holds another run's outputs ({shown}{', ...' if len(found) > 4 else ''}); "
                       f"pass --overwrite to replace them, or --resume {out_dir} to continue a run saved with "
                       "--checkpoint-every")
    return found


def clear_outputs(found: list[Path]) -> None:
    """Remove an earlier run's outputs (``refuse_earlier_run``'s list), so that two runs never mix."""
    for path in found:
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        else:
            path.unlink(missing_ok=True)


@dataclass
class FrameRecord:
    """A frame fully written: what the files made at the end need from it."""

    index: int
    source_index: int
    name: str
    npz: Path
    extrinsic: np.ndarray
    intrinsic: np.ndarray
    write_ms: float

    def as_dict(self) -> dict:
        return {"index": self.index, "source_index": self.source_index, "name": self.name,
                "write_ms": self.write_ms}

    @classmethod
    def read_back(cls, out_dir: Path, saved: dict) -> "FrameRecord":
        """The record of a frame an earlier process wrote (a resumed run), from its npz."""
        npz = out_dir / FRAMES_DIR / f"{saved['name']}.npz"
        data = eio.read_frame_npz(npz)
        return cls(saved["index"], saved["source_index"], saved["name"], npz,
                   np.asarray(data["extrinsic"], np.float64), np.asarray(data["intrinsic"], np.float64),
                   saved["write_ms"])


@dataclass
class Writer:
    """Writes frames on one background thread (in order) while the next frame is computed.

    ``done`` holds the records of frames fully written, always a prefix of the stream; the first write
    that fails is re-raised by ``submit``, ``flush`` or ``drain``.
    """

    max_pending: int = 2
    done: list = field(default_factory=list)

    def __post_init__(self):
        self._pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="evict3r-writer")
        self._pending: collections.deque = collections.deque()
        self.failed: BaseException | None = None

    def _collect(self, future):
        try:
            record = future.result()
        except BaseException as error:  # noqa: BLE001 - re-raised below
            self.failed = self.failed or error
        else:
            if self.failed is None:
                self.done.append(record)

    def submit(self, fn: Callable, *args):
        self._pending.append(self._pool.submit(fn, *args))
        while len(self._pending) > self.max_pending:
            self._collect(self._pending.popleft())
        if self.failed is not None:
            raise self.failed

    def flush(self):
        """Wait until every submitted frame is on disk."""
        while self._pending:
            self._collect(self._pending.popleft())
        if self.failed is not None:
            raise self.failed

    def drain(self, raise_error: bool = True):
        while self._pending:
            self._collect(self._pending.popleft())
        self._pool.shutdown(wait=True)
        if raise_error and self.failed is not None:
            raise self.failed


def write_frame(out_dir: Path, name: str, frame, outputs: dict) -> FrameRecord:
    start = time.perf_counter()
    npz = out_dir / FRAMES_DIR / f"{name}.npz"
    if not npz.parent.is_dir():  # the writers would create it again, holding only the frames from here on
        raise OutputFolderGone(errno.ENOENT, "the output folder was removed during the run", str(npz.parent))
    eio.write_frame_npz(npz, **{key: outputs[key] for key in eio.FRAME_NPZ_KEYS}, image=frame.image)
    if "track" in outputs:  # run --track
        from evict3r_jax.runner import tracking

        tracking.add_to_frame_npz(npz, outputs)
    eio.write_depth_preview(out_dir / DEPTH_DIR / f"{name}.png", outputs["depth"])
    return FrameRecord(frame.index, frame.source_index, name, npz,
                       np.asarray(outputs["extrinsic"], np.float64), np.asarray(outputs["intrinsic"], np.float64),
                       (time.perf_counter() - start) * 1e3)


class OutputFolderGone(OSError):
    """The output folder (or its frames/ folder) disappeared while the run wrote into it."""


@dataclass
class StatsTotals:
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

    def as_dict(self) -> dict:
        return {"last": jsonable_stats(self.last) if self.last else None,
                "overflow": None if self.overflow is None else self.overflow.tolist(),
                "evicted": None if self.evicted is None else self.evicted.tolist(),
                "camera_dropped": list(self.camera_dropped)}

    @classmethod
    def from_dict(cls, saved: dict) -> "StatsTotals":
        def array(value):
            return None if value is None else np.asarray(value, np.int64)

        last = None if saved["last"] is None else {k: np.asarray(v) for k, v in saved["last"].items()}
        return cls(last, array(saved["overflow"]), array(saved["evicted"]), list(saved["camera_dropped"]))


def stats_to_host(stats: dict) -> dict:
    return {key: np.asarray(value) for key, value in stats.items()}


def jsonable_stats(stats: dict) -> dict:
    return {key: np.asarray(value).tolist() for key, value in stats.items()}


def write_finals(out_dir: Path, done: list, summary: dict, image_size, conf_percentile, conf_threshold,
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


def peak_rss_bytes() -> int:
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return int(peak if sys.platform == "darwin" else peak * 1024)


def device_memory(device) -> dict | None:
    try:
        stats = device.memory_stats()
    except Exception:  # noqa: BLE001
        return None
    if not stats:
        return None
    keys = ("bytes_in_use", "peak_bytes_in_use", "bytes_limit", "largest_alloc_size", "num_allocs")
    return {key: int(stats[key]) for key in keys if key in stats}


def finish_summary(summary: dict, done: list, latencies, read_ms, totals: StatsTotals, compile_s, device,
                   started_at: float, out_dir: Path):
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
    summary["memory"] = {"peak_rss_bytes": peak_rss_bytes(), "device": device_memory(device)}
    last = totals.last
    summary["valid_tokens_per_layer"] = last["valid_tokens"].tolist() if last and "valid_tokens" in last else None
    summary["overflow_frames_per_layer"] = totals.overflow.tolist() if totals.overflow is not None else None
    summary["evicted_tokens_per_layer"] = totals.evicted.tolist() if totals.evicted is not None else None
    summary["camera"] = {
        "drops": len(totals.camera_dropped), "dropped_frames": totals.camera_dropped,
        "valid_tokens": int(last["camera_valid_tokens"]) if last and "camera_valid_tokens" in last else None,
    }
    summary["stats_last_frame"] = jsonable_stats(last) if last else None
    written = {f"{r.name}.npz" for r in done}
    stale = sorted(p.name for p in (out_dir / FRAMES_DIR).glob("*.npz") if p.name not in written)
    if stale:
        message = (f"{out_dir / FRAMES_DIR} also holds {len(stale)} npz files from an earlier run "
                   f"(e.g. {stale[0]}); they are not part of this run's point cloud or trajectory")
        logger.warning("%s", message)
        summary["warnings"].append(message)
    summary["out_dir"] = str(out_dir.resolve())


def remove_partial_writes(out_dir: Path) -> int:
    """Delete the temporary files of writes a killed process left unfinished (atomic writers' ``.NAME.*.tmp``)."""
    removed = 0
    for folder in (out_dir / FRAMES_DIR, out_dir / DEPTH_DIR, out_dir):
        for path in folder.glob(".*.tmp"):
            path.unlink(missing_ok=True)
            removed += 1
    return removed

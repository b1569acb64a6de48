"""See the scene with Rerun (the optional extra ``evict3r-jax[viewer]``, i.e. ``rerun-sdk``).

    rec = open_recording("out/scene.rrd")              # or spawn=True: a viewer window
    log_frame(rec, index, image, outputs, stats)        # one frame, as the stream produces it
    view_output_dir("out/scene", "out/scene.rrd")       # a finished (or stopped) output folder, replayed

What is logged, on the timeline ``frame`` (the frame's index in the stream):

    world                             ViewCoordinates RDF (the first camera's frame, OpenCV axes), static
    world/points                      the frame's confident world points, coloured by the image
    world/trajectory                  the camera centres so far, a line strip
    world/camera                      Transform3D camera-to-world (the inverse of the extrinsic)
    world/camera/image                Pinhole (intrinsic, resolution): the frustum
    world/camera/image/rgb            the input image
    world/camera/image/depth          DepthImage
    cache/valid_tokens/layer_NN       cached tokens of each aggregator layer (live runs; npz files hold no stats)
    cache/camera_valid_tokens         the camera head's cached tokens (live runs)
    timing/latency_ms                 the step's latency (from summary.json when replaying)

The default blueprint accumulates ``world/points`` over all frames up to the cursor in the 3D view.
Nothing here is imported by the core: ``rerun`` is imported when a recording is opened.
"""

from __future__ import annotations

import collections
import concurrent.futures
import logging
import os
import re
from pathlib import Path

import numpy as np

from evict3r_jax.io.writers import image_to_uint8, read_frame_npz, read_json
from evict3r_jax.runner.options import RunError

logger = logging.getLogger("evict3r_jax.viewer")

TIMELINE = "frame"
APPLICATION_ID = "evict3r-jax"
DEFAULT_CONF_QUANTILE = 0.5     # keep the more confident half of a frame's points (as the merged point cloud)
DEFAULT_MAX_POINTS = 50_000     # per frame, a seeded uniform subset (bounds the .rrd: ~0.75 MB a frame)
MAX_TRAJECTORY_VERTICES = 2_000  # the strip logged per frame is thinned beyond this (bounded cost per frame)
INSTALL_HINT = "pip install 'evict3r-jax[viewer]' (or pip install rerun-sdk)"


class ViewerUnavailable(RunError):
    """The optional rerun-sdk is not installed."""


def import_rerun():
    """The ``rerun`` module, or ViewerUnavailable saying how to install it."""
    try:
        import rerun
    except ImportError as error:
        raise ViewerUnavailable(f"the viewer needs the optional package rerun-sdk: {INSTALL_HINT} "
                                f"({error})") from None
    return rerun


def _blueprint(rr):
    import rerun.blueprint as rrb

    accumulate = rrb.VisibleTimeRange(TIMELINE, start=rrb.TimeRangeBoundary.infinite(),
                                      end=rrb.TimeRangeBoundary.cursor_relative())
    return rrb.Blueprint(rrb.Horizontal(
        rrb.Spatial3DView(name="scene", origin="world", time_ranges=accumulate,
                          contents=["+ world/**", "- world/camera/image/rgb", "- world/camera/image/depth"]),
        rrb.Vertical(
            rrb.Spatial2DView(name="image", origin="world/camera/image", contents="world/camera/image/rgb"),
            rrb.Spatial2DView(name="depth", origin="world/camera/image", contents="world/camera/image/depth"),
            rrb.TimeSeriesView(name="cache occupancy", origin="cache"),
        ),
        column_shares=[3, 2]))


def open_recording(rrd_path: str | os.PathLike | None = None, spawn: bool = False):
    """A ``rerun.RecordingStream`` writing to ``rrd_path`` and/or a spawned viewer, with the scene's layout."""
    rr = import_rerun()
    if rrd_path is None and not spawn:
        raise RunError("the viewer needs an .rrd file to write or a viewer to spawn")
    rec = rr.RecordingStream(APPLICATION_ID)
    sinks = []
    if rrd_path is not None:
        rrd_path = Path(rrd_path).expanduser()
        if rrd_path.is_dir():
            raise RunError(f"option --rerun/--rrd {rrd_path}: is a directory (give a file name, e.g. scene.rrd)")
        rrd_path.parent.mkdir(parents=True, exist_ok=True)
        sinks.append(rr.FileSink(str(rrd_path)))
    if spawn:
        rr.spawn(connect=False, recording=rec)
        sinks.append(rr.GrpcSink())
    rec.set_sinks(*sinks)
    rec.send_blueprint(_blueprint(rr))
    rec.log("world", rr.ViewCoordinates.RDF, static=True)
    rec._evict3r_centres = []  # the trajectory so far (camera centres, in the order logged)
    return rec


def close_recording(rec) -> None:
    """Flush everything to the sinks (the .rrd is complete afterwards)."""
    rec.flush()
    rec.disconnect()


def camera_to_world(extrinsic: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(rotation [3, 3], translation [3]) of camera-to-world from a [3, 4] camera-from-world extrinsic."""
    extrinsic = np.asarray(extrinsic, np.float64).reshape(3, 4)
    rotation = extrinsic[:, :3].T
    return rotation, -rotation @ extrinsic[:, 3]


def confident_points(world_points: np.ndarray, conf: np.ndarray, colors: np.ndarray,
                     quantile: float = DEFAULT_CONF_QUANTILE, max_points: int | None = DEFAULT_MAX_POINTS,
                     seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """The finite points with confidence >= the frame's ``quantile``, at most ``max_points`` of them."""
    points = np.asarray(world_points, np.float32).reshape(-1, 3)
    conf = np.asarray(conf, np.float32).reshape(-1)
    colors = np.asarray(colors).reshape(-1, 3)
    finite = np.isfinite(points).all(-1) & np.isfinite(conf)
    if not finite.any():
        return points[:0], colors[:0]
    keep = finite & (conf >= np.quantile(conf[finite], quantile))
    index = np.flatnonzero(keep)
    if max_points is not None and len(index) > max_points:
        index = np.sort(np.random.default_rng(seed).choice(index, max_points, replace=False))
    return points[index], colors[index]


def log_frame(rec, index: int, image: np.ndarray | None, outputs: dict, stats: dict | None = None, *,
              conf_quantile: float = DEFAULT_CONF_QUANTILE, max_points: int | None = DEFAULT_MAX_POINTS,
              latency_ms: float | None = None) -> None:
    """Log one frame at ``frame=index``: image, depth, confident points, camera, trajectory, cache occupancy.

    image: [H, W, 3] float in [0, 1] or uint8 (None: the points are grey). outputs: the frame's results as the
    step returns them or its npz holds them (depth, world_points, world_points_conf, extrinsic, intrinsic).
    stats: the step's stats on the host (``valid_tokens`` [L], ``camera_valid_tokens``), optional.
    """
    rr = import_rerun()
    rec.set_time(TIMELINE, sequence=int(index))
    depth = np.asarray(outputs["depth"], np.float32)
    depth = depth.reshape(depth.shape[:2])
    height, width = depth.shape
    rgb = image_to_uint8(np.asarray(image)) if image is not None else np.full((height, width, 3), 160, np.uint8)

    rotation, centre = camera_to_world(outputs["extrinsic"])
    rec.log("world/camera", rr.Transform3D(translation=centre, mat3x3=rotation))
    rec.log("world/camera/image", rr.Pinhole(image_from_camera=np.asarray(outputs["intrinsic"], np.float64),
                                             resolution=[width, height], camera_xyz=rr.ViewCoordinates.RDF))
    rec.log("world/camera/image/rgb", rr.Image(rgb))
    rec.log("world/camera/image/depth", rr.DepthImage(np.where(np.isfinite(depth), depth, 0.0), meter=1.0))
    points, colors = confident_points(outputs["world_points"], outputs["world_points_conf"], rgb, conf_quantile,
                                      max_points, seed=int(index))
    rec.log("world/points", rr.Points3D(points, colors=colors, radii=rr.Radius.ui_points(2.0)))

    centres = getattr(rec, "_evict3r_centres", None)
    if centres is None:
        centres = rec._evict3r_centres = []
    centres.append(centre.astype(np.float32))
    strip = np.asarray(centres)
    if len(strip) > MAX_TRAJECTORY_VERTICES:
        keep = np.unique(np.linspace(0, len(strip) - 1, MAX_TRAJECTORY_VERTICES).round().astype(int))
        strip = strip[keep]
    rec.log("world/trajectory", rr.LineStrips3D([strip], colors=[[255, 80, 40]]))

    stats = stats or {}
    if "valid_tokens" in stats:
        for layer, valid in enumerate(np.asarray(stats["valid_tokens"]).reshape(-1)):
            rec.log(f"cache/valid_tokens/layer_{layer:02d}", rr.Scalars(float(valid)))
    if "camera_valid_tokens" in stats:
        rec.log("cache/camera_valid_tokens", rr.Scalars(float(np.asarray(stats["camera_valid_tokens"]))))
    if latency_ms is not None:
        rec.log("timing/latency_ms", rr.Scalars(float(latency_ms)))


class LiveView:
    """The stream's ``on_frame`` hook: logs each frame on a background thread (in order, at most ``max_pending``
    frames behind) while the next one is computed. A failure to log is reported once and switches the view off;
    it never stops the stream."""

    def __init__(self, rrd_path: str | os.PathLike | None = None, spawn: bool = False, max_pending: int = 2):
        self.rrd_path = None if rrd_path is None else Path(rrd_path).expanduser()
        self.rec = open_recording(self.rrd_path, spawn)
        self.frames = 0
        self.failed: BaseException | None = None
        self.max_pending = max_pending
        self._pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="evict3r-viewer")
        self._pending: collections.deque = collections.deque()

    def _log(self, index: int, image, outputs: dict, stats: dict, latency_ms: float | None) -> None:
        if self.failed is not None:
            return
        try:
            log_frame(self.rec, index, image, outputs, stats, latency_ms=latency_ms)
            self.frames += 1
        except Exception as error:  # noqa: BLE001 - the viewer must not stop the stream
            self.failed = error
            logger.warning("the live view stopped at frame %d: %s: %s", index, type(error).__name__, error)

    def __call__(self, index: int, frame, outputs: dict, stats: dict, latency_ms: float | None = None) -> None:
        self._pending.append(self._pool.submit(self._log, index, frame.image, outputs, stats, latency_ms))
        while len(self._pending) > self.max_pending:
            self._pending.popleft().result()

    def close(self) -> None:
        """Log what is pending and complete the recording."""
        while self._pending:
            self._pending.popleft().result()
        self._pool.shutdown(wait=True)
        close_recording(self.rec)
        if self.rrd_path is not None:
            logger.info("logged %d frames to %s (open it with: rerun %s)", self.frames, self.rrd_path,
                        self.rrd_path)


def _natural_key(name: str):
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", name)]


def output_frames(out_dir: str | os.PathLike) -> list[Path]:
    """The frame npz files of an output folder in stream order (summary.json's, else natural name order)."""
    out_dir = Path(out_dir).expanduser()
    frames_dir = out_dir / "frames"
    if not frames_dir.is_dir():
        raise RunError(f"{out_dir}: not an evict3r-jax output folder (no frames/ in it)")
    files = {path.stem: path for path in frames_dir.glob("*.npz") if not path.name.startswith(".")}
    if not files:
        raise RunError(f"{frames_dir}: no frame npz files")
    summary_path = out_dir / "summary.json"
    names = read_json(summary_path).get("frame_names") if summary_path.is_file() else None
    if names and all(name in files for name in names):
        return [files[name] for name in names]
    return [files[name] for name in sorted(files, key=_natural_key)]


def _frame_image(npz: Path, data: dict) -> np.ndarray | None:
    """The frame's image as saved in its npz, else its depth PNG (a coloured depth map), else None."""
    if "image" in data:
        return data["image"]
    preview = npz.parent.parent / "depth" / f"{npz.stem}.png"
    if preview.is_file():
        from PIL import Image

        with Image.open(preview) as picture:
            return np.asarray(picture.convert("RGB"))
    return None


def view_output_dir(out_dir: str | os.PathLike, rrd_path: str | os.PathLike | None = None,
                    spawn: bool = False, **log_options) -> int:
    """Replay the frames of an output folder into ``rrd_path`` (default OUT_DIR/scene.rrd) and/or a spawned
    viewer; returns the number of frames logged. The per-layer cache occupancy is only in live recordings
    (``run --rerun``): the npz files hold no stats."""
    out_dir = Path(out_dir).expanduser()
    npz_files = output_frames(out_dir)
    if rrd_path is None and not spawn:
        rrd_path = out_dir / "scene.rrd"
    summary_path = out_dir / "summary.json"
    latencies = read_json(summary_path).get("timing", {}).get("latency_ms") if summary_path.is_file() else None
    rec = open_recording(rrd_path, spawn)
    try:
        for index, npz in enumerate(npz_files):
            data = read_frame_npz(npz)
            latency = latencies[index] if latencies and index < len(latencies) else None
            log_frame(rec, index, _frame_image(npz, data), data, None, latency_ms=latency, **log_options)
    finally:
        close_recording(rec)
    return len(npz_files)

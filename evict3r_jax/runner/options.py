"""What a run is asked to do (``RunOptions``), checked before anything is read or allocated."""

from __future__ import annotations

import dataclasses
import importlib.util
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from evict3r_jax import io as eio

DEFAULT_CACHE_DIR = Path("~/.cache/evict3r-jax")
DEFAULT_POLICY = "evict3r"  # what a --budget without a --policy runs
DEFAULT_CONF_PERCENTILE = 50.0  # keep the more confident half of the points, as upstream's demo does
DEFAULT_MAX_POINTS = 4_000_000
SUPPORTED_DTYPES = ("float32", "bfloat16")
CAMERA_MODES = ("upstream", "per_iteration")


class RunError(eio.InputError):
    """A problem with the user's input, options or checkpoint; the message names the culprit."""


@dataclass(frozen=True)
class RunOptions:
    """Every option of ``run_stream_to_dir``. The first group decides the stream's results, so a resumed run must
    repeat it exactly; the second only shapes the files written at the end.

    checkpoint / preset / random_weights / seed: the weights (``models.load_model``): without a checkpoint the
        shipped trained weights (preset small), random ones (seeded) with random_weights or another preset.

    policy / budget: eviction (``evict3r_jax.eviction``); a budget without a policy runs ``evict3r``, neither
        keeps every token. ``budget`` as ``budgets.Budget.parse`` reads it: "0.3" (a fraction of the stream's
        length), "4000tok" (tokens per layer) or "512MB" (the whole cache).
    capacity_frames: KV-cache capacity in frames; with policy "none" (default: the number of frames, when it can
        be counted) nothing is evicted, so it must hold every frame of the stream.
    conf_percentile / conf_threshold: the merged point cloud's confidence filter (default: percentile 50).
    max_points: at most this many points in points.ply (a seeded uniform subset).
    """

    checkpoint: str | None = None
    preset: str | None = None
    random_weights: bool = False    # random weights of preset (default tiny) instead of the shipped ones
    seed: int = 0
    dtype: str = "float32"
    camera_mode: str = "upstream"
    mode: str = "crop"
    size: int = eio.DEFAULT_TARGET_SIZE
    stride: int = 1
    max_frames: int | None = None
    capacity_frames: int | None = None
    camera_capacity_frames: int | None = None
    policy: str | None = None
    budget: str | None = None
    temp: float = 1.5
    window: int = 0
    headroom: float = 1.5
    track: str | None = None        # "grid:N" or a points file (runner.tracking); None: no tracking
    track_mode: str = "query"       # track_stream mode: "query" or "upstream" (upstream's parity mode)
    # Outputs only.
    conf_percentile: float | None = None
    conf_threshold: float | None = None
    max_points: int | None = DEFAULT_MAX_POINTS
    glb: bool = False
    cache_dir: str | None = None

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)

    def results_options(self) -> dict:
        """The options the per-frame results depend on (what a resume must match)."""
        return {key: value for key, value in self.as_dict().items() if key not in OUTPUT_ONLY_OPTIONS}


OUTPUT_ONLY_OPTIONS = ("conf_percentile", "conf_threshold", "max_points", "glb", "cache_dir")


def option_flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def policy_for(policy: str | None, budget) -> str:
    """The policy a run uses: a budget alone means the default eviction policy; nothing at all keeps every token."""
    if policy is not None:
        return policy
    return DEFAULT_POLICY if budget is not None else "none"


def _positive_integer(value, flag: str, minimum: int = 1, why: str = ""):
    if value is not None and (int(value) != value or value < minimum):
        raise RunError(f"option {flag} {value}: must be an integer >= {minimum}{why}")


def check_options(options: RunOptions) -> None:
    """RunError naming the option for any value that cannot work, before anything is read."""
    if options.random_weights and options.checkpoint is not None:
        raise RunError("option --random-weights: a run has either --checkpoint or --random-weights, not both")
    if options.dtype not in SUPPORTED_DTYPES:
        raise RunError(f"option --dtype {options.dtype}: choose one of {', '.join(SUPPORTED_DTYPES)}")
    if options.camera_mode not in CAMERA_MODES:
        raise RunError(f"option --camera-mode {options.camera_mode}: choose one of {', '.join(CAMERA_MODES)}")
    if options.mode not in eio.PREPROCESS_MODES:
        raise RunError(f"option --mode {options.mode}: choose one of {', '.join(eio.PREPROCESS_MODES)}")
    size = options.size
    if int(size) != size or size < 14 or size % 14:
        raise RunError(f"option --size {size}: must be a positive multiple of 14 (the patch size)")
    _positive_integer(options.stride, "--stride")
    _positive_integer(options.max_frames, "--max-frames")
    _positive_integer(options.capacity_frames, "--capacity-frames")
    _positive_integer(options.camera_capacity_frames, "--camera-capacity-frames", 2, " (frame 0 plus the current one)")
    if options.conf_percentile is not None and not 0 <= options.conf_percentile <= 100:
        raise RunError(f"option --conf-percentile {options.conf_percentile}: must be within [0, 100]")
    if options.conf_threshold is not None and not np.isfinite(options.conf_threshold):
        raise RunError(f"option --conf-threshold {options.conf_threshold}: must be a finite number")
    if options.max_points is not None and options.max_points < 1:
        raise RunError(f"option --max-points {options.max_points}: must be >= 1")
    if options.track is not None or options.track_mode != "query":
        from evict3r_jax.runner import tracking

        if options.track_mode not in tracking.TRACK_MODES:
            raise RunError(f"option --track-mode {options.track_mode}: choose one of "
                           f"{', '.join(tracking.TRACK_MODES)}")
        if options.track is not None:
            tracking.parse_spec(options.track)
    if options.glb and importlib.util.find_spec("trimesh") is None:
        raise RunError("option --glb needs the optional package trimesh (pip install trimesh)")


def point_filter(options: RunOptions) -> tuple[float | None, float | None]:
    """(conf_percentile, conf_threshold) of the merged point cloud: percentile 50 unless either is given."""
    if options.conf_percentile is None and options.conf_threshold is None:
        return DEFAULT_CONF_PERCENTILE, None
    return options.conf_percentile, options.conf_threshold

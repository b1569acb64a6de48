"""What a run is asked to do (``RunOptions``), checked before anything is read or allocated."""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from evict3r_jax import io as eio

DEFAULT_CACHE_DIR = Path("~/.cache/evict3r-jax")
DEFAULT_POLICY = "evict3r"  # what a --budget without a --policy runs
DEFAULT_CONF_PERCENTILE = 50.0  # keep the more confident half of the points, as upstream's demo does
DEFAULT_MAX_POINTS = 4_000_000
SUPPORTED_DTYPES = ("float32", "bfloat16")
AUTO_DTYPE = "auto"  # bfloat16 on GPU and TPU, float32 on the CPU (``resolve_options``)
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
        length), "4000tok" (tokens per layer) or "512MB" (the whole cache); "auto": the largest budget whose
        compiled step fits ``memory`` (default: the device's free memory less a margin), ``runner.memory``.
    dtype: "float32", "bfloat16" or "auto" (bfloat16 on GPU and TPU, float32 on the CPU).
    capacity_frames: KV-cache capacity in frames; with policy "none" (default: the number of frames, when it can
        be counted) nothing is evicted, so it must hold every frame of the stream.
    conf_percentile / conf_threshold: the merged point cloud's confidence filter (default: percentile 50).
    max_points: at most this many points in points.ply (a seeded uniform subset).
    """

    checkpoint: str | None = None
    preset: str | None = None
    random_weights: bool = False    # random weights of preset (default tiny) instead of the shipped ones
    seed: int = 0
    dtype: str = AUTO_DTYPE
    camera_mode: str = "upstream"
    mode: str = "crop"
    size: int = eio.DEFAULT_TARGET_SIZE
    stride: int = 1
    max_frames: int | None = None
    capacity_frames: int | None = None
    camera_capacity_frames: int | None = None
    policy: str | None = None
    budget: str | None = None
    memory: str | None = None       # a limit ("20GB") the budget is fitted to (``runner.memory``); --budget auto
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


def number_problem(value, *, integer: bool = False, minimum=None, above=None, maximum=None) -> str | None:
    """Why ``value`` is not a number the option accepts (None: it is): finite, an integer where asked, and
    ``>= minimum``, ``> above``, ``<= maximum`` where given."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        return "must be a number"
    if not math.isfinite(value):
        return "must be a finite number"
    if integer and int(value) != value:
        return "must be an integer"
    if minimum is not None and value < minimum:
        return f"must be >= {minimum}"
    if above is not None and not value > above:
        return f"must be > {above}"
    if maximum is not None and value > maximum:
        return f"must be <= {maximum}"
    return None


def check_number(value, flag: str, why: str = "", **limits) -> None:
    """RunError naming ``flag`` when ``value`` breaks ``limits`` (``number_problem``'s); None passes."""
    problem = None if value is None else number_problem(value, **limits)
    if problem is not None:
        raise RunError(f"option {flag} {value}: {problem}{why}")


def number_type(kind=float, **limits):
    """An argparse type reading ``kind`` (int or float) within ``limits`` (``number_problem``'s), so that a
    nonsense value (nan, inf, a negative window) is refused while parsing, with the option named."""
    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not {'an integer' if kind is int else 'a number'}: {text!r}") from None
        problem = number_problem(value, integer=kind is int, **limits)
        if problem is not None:
            raise argparse.ArgumentTypeError(f"{problem} (got {text!r})")
        return value
    parse.__name__ = kind.__name__  # argparse names the type in its "invalid ... value" message
    return parse


def _positive_integer(value, flag: str, minimum: int = 1, why: str = ""):
    check_number(value, flag, why, integer=True, minimum=minimum)


def check_options(options: RunOptions) -> None:
    """RunError naming the option for any value that cannot work, before anything is read."""
    if options.random_weights and options.checkpoint is not None:
        raise RunError("option --random-weights: a run has either --checkpoint or --random-weights, not both")
    if options.dtype not in (*SUPPORTED_DTYPES, AUTO_DTYPE):
        raise RunError(f"option --dtype {options.dtype}: choose one of {', '.join((*SUPPORTED_DTYPES, AUTO_DTYPE))}")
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
    for flag, value, limits in number_options(options):
        check_number(value, flag, **limits)
    if options.memory is not None or options.budget == AUTO_BUDGET:
        _check_memory_options(options)
    elif options.budget is not None:
        from evict3r_jax.budgets import Budget

        try:  # the syntax and the number now; a fraction is resolved against the stream's length later
            Budget.parse(str(options.budget), horizon_frames=1)
        except ValueError as error:
            raise RunError(f"option --budget {options.budget}: {error}") from None
    if options.track is not None or options.track_mode != "query":
        from evict3r_jax.runner import tracking

        if options.track_mode not in tracking.TRACK_MODES:
            raise RunError(f"option --track-mode {options.track_mode}: choose one of "
                           f"{', '.join(tracking.TRACK_MODES)}")
        if options.track is not None:
            tracking.parse_spec(options.track)
    if options.glb and importlib.util.find_spec("trimesh") is None:
        raise RunError("option --glb needs the optional package trimesh (pip install trimesh)")


AUTO_BUDGET = "auto"


def _check_memory_options(options: RunOptions) -> None:
    """--memory and --budget auto fit the eviction budget to a limit: not with a budget or a capacity of one's
    own, nor with policy none (which evicts nothing)."""
    if options.memory is not None:
        from evict3r_jax.runner.memory import parse_memory

        parse_memory(options.memory)
    if options.budget not in (None, AUTO_BUDGET):
        raise RunError(f"option --memory {options.memory}: it picks the budget that fits; leave out --budget "
                       f"{options.budget} (or give --budget auto)")
    if options.capacity_frames is not None:
        raise RunError(f"option --capacity-frames {options.capacity_frames}: --memory and --budget auto size "
                       "the cache themselves; leave it out")
    if options.policy == "none":
        raise RunError("option --policy none keeps every token, so there is no budget to fit to --memory; give "
                       "an eviction --policy (default evict3r), or --capacity-frames without --memory")


def resolve_options(options: RunOptions) -> RunOptions:
    """The options with their automatic values decided for this machine: --dtype auto (bfloat16 on GPU and TPU,
    float32 on the CPU) and --memory alone meaning --budget auto."""
    from evict3r_jax import hardware

    changes = {}
    if options.dtype == AUTO_DTYPE:
        changes["dtype"] = "float32" if hardware.host_platform() == "cpu" else "bfloat16"
    if options.memory is not None and options.budget is None:
        changes["budget"] = AUTO_BUDGET
    return dataclasses.replace(options, **changes) if changes else options


def number_options(options: RunOptions) -> list[tuple[str, object, dict]]:
    """(flag, value, limits) of the run's numeric options that are not counts of frames."""
    return [("--temp", options.temp, {"above": 0}),  # the allocation's softmax(-var / temp)
            ("--window", options.window, {"integer": True, "minimum": 0}),
            ("--headroom", options.headroom, {"minimum": 1}),  # capacity = headroom * the average budget
            ("--seed", options.seed, {"integer": True}),
            ("--conf-percentile", options.conf_percentile, {"minimum": 0, "maximum": 100}),
            ("--conf-threshold", options.conf_threshold, {}),
            ("--max-points", options.max_points, {"integer": True, "minimum": 1})]


def point_filter(options: RunOptions) -> tuple[float | None, float | None]:
    """(conf_percentile, conf_threshold) of the merged point cloud: percentile 50 unless either is given."""
    if options.conf_percentile is None and options.conf_threshold is None:
        return DEFAULT_CONF_PERCENTILE, None
    return options.conf_percentile, options.conf_threshold

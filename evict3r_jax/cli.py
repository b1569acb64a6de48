"""The ``evict3r-jax`` command line: argument parsing and error reporting only (the jobs live in runner/).

    evict3r-jax run INPUT --out DIR [options]       stream a folder of images, a glob or a video
    evict3r-jax run --example --out DIR             the built-in synthetic room (README's main command), scored
                                                    against its ground truth, with the shipped trained weights
    evict3r-jax view OUT [--rrd FILE.rrd]           replay an output folder into a Rerun recording (extra [viewer])
    evict3r-jax convert IN OUT [--preset NAME]      torch checkpoint -> orbax directory
    evict3r-jax benchmark ...                       when evict3r_jax/benchmarks/streaming.py exists (its main(argv))
    evict3r-jax eval ...                            when evict3r_jax/eval/cli.py exists (its main(argv))

Exit codes (EXIT_CODES, shown by --help): 0 done; 2 bad input or options; 3 the environment failed (a full disk,
a read-only, unwritable or vanished output folder, out of memory); 130 interrupted (Ctrl-C); 1 anything else (an
internal error, with its traceback). For 2 and 3 the message names the file or option; the traceback only with
``--log-level debug``.
"""

from __future__ import annotations

import argparse
import errno
import importlib
import importlib.util
import logging
import sys
import traceback
from typing import Sequence

PROG = "evict3r-jax"
EXIT_OK, EXIT_ERROR, EXIT_USAGE, EXIT_ENVIRONMENT, EXIT_INTERRUPTED = 0, 1, 2, 3, 130
EXIT_CODES = """exit codes:
  0    done
  1    an internal error (a bug: the traceback is shown)
  2    bad input or options (the message names the file or option)
  3    the environment failed: a full disk, a read-only, unwritable or vanished output folder, out of memory
       (one line naming the file and the cause; the frames written before it stay valid)
  130  interrupted (Ctrl-C; the frames written before it stay valid)
  2 and 3 show the traceback only with --log-level debug.
"""
LOG_LEVELS = ("debug", "info", "warning", "error")
# Sub-commands others provide: name -> (module with main(argv) -> int | None, one-line help). Each is listed
# and forwarded to only when its module exists, and parses its own arguments.
EXTERNAL_COMMANDS = {
    "benchmark": ("evict3r_jax.benchmarks.streaming", "streaming-step latency against upstream (see its --help)"),
    "benchmark-cache": ("evict3r_jax.benchmarks.cache", "cache memory and latency against frames, per policy "
                        "and budget, and against the official Evict3R code (see its --help)"),
    "doctor": ("evict3r_jax.doctor", "this machine's backend, devices, versions, the attention path of each use "
               "and a self-check of its kernels against XLA (exit 0 when all agree)"),
    "eval": ("evict3r_jax.eval.runner", "evaluate on the paper's benchmarks (see its --help)"),
    "train": ("evict3r_jax.train.cli", "train or fine-tune a preset on generated scenes; rerun to resume (see its "
              "--help)"),
}
# Loggers the CLI shows (the libraries' own warnings, e.g. jax's, go through the root logger as usual).
OWN_LOGGERS = ("evict3r_jax", "weights_convert")


def _module_exists(name: str) -> bool:
    try:
        return importlib.util.find_spec(name) is not None
    except (ImportError, ValueError):
        return False


class _StderrHandler(logging.Handler):
    """Writes to the current sys.stderr (so it follows redirection) without breaking a tqdm bar."""

    def emit(self, record):
        try:
            message = self.format(record)
            try:
                from tqdm import tqdm

                tqdm.write(message, file=sys.stderr)
            except ImportError:  # pragma: no cover
                sys.stderr.write(message + "\n")
        except Exception:  # noqa: BLE001
            self.handleError(record)


class _Logging:
    """Attach a handler to the project's loggers for the duration of one command."""

    def __init__(self, level: str):
        self.level = getattr(logging, level.upper())
        self.handler = _StderrHandler()
        self.handler.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"
                                                    if self.level <= logging.DEBUG else "%(levelname)s: %(message)s"))
        self.saved = []

    def __enter__(self):
        for name in OWN_LOGGERS:
            logger = logging.getLogger(name)
            self.saved.append((logger, logger.level, logger.propagate))
            logger.setLevel(self.level)
            logger.addHandler(self.handler)
            logger.propagate = False
        return self

    def __exit__(self, *exc):
        for logger, level, propagate in self.saved:
            logger.removeHandler(self.handler)
            logger.setLevel(level)
            logger.propagate = propagate


def _add_logging_options(parser: argparse.ArgumentParser, quiet: bool = True):
    if quiet:
        parser.add_argument("--quiet", "-q", action="store_true",
                            help="no progress bar and only warnings and errors (default log level: warning)")
    parser.add_argument("--log-level", choices=LOG_LEVELS, default=None,
                        help="logging level (default: info, or warning with --quiet); debug also shows tracebacks")


def _integer(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None


# Shown by `run --help`; tests/test_documented_commands.py runs every line at tiny size.
RUN_EXAMPLES = """weights: without --checkpoint a run loads the shipped weights of its preset (small_scenes, preset small,
  112x84; with --track small_scenes_track, the same and a track head), trained on generated scenes only (not the
  released checkpoint): meaningful on scenes like the example, not on real video. --checkpoint hf:lch01/StreamVGGT
  downloads the released weights once (huggingface_hub's cache) and converts them once (CACHE_DIR). Only
  --random-weights runs RANDOM weights (seeded by --seed), and warns loudly; a --preset without shipped weights
  needs it.

examples:
  evict3r-jax run --example --out out/example                     # built-in synthetic room, shipped weights
  evict3r-jax run --example --out out/random --random-weights     # the same with random weights (a baseline)
  evict3r-jax run --example --out out/tracked --track grid:8      # tracks from the shipped track head
  evict3r-jax run frames/ --out out/scene --budget 0.3            # a budget alone evicts with evict3r
  evict3r-jax run video.mp4 --out out/video --max-frames 300   # the full cache holds at most 300 frames
  evict3r-jax run frames/ --out out/long --budget 0.3 --checkpoint-every 2   # save the state every 2 frames
  evict3r-jax run --resume out/long                               # continue a killed run where it was saved
  evict3r-jax run frames/ --out out/scene --overwrite             # replace the earlier run in out/scene

""" + EXIT_CODES


def build_parser() -> argparse.ArgumentParser:
    from evict3r_jax.runner.options import number_type

    parser = argparse.ArgumentParser(prog=PROG, description="Memory-bounded streaming 3D reconstruction "
                                     "(StreamVGGT in JAX): frames in; depth, point cloud, trajectory and a memory "
                                     "report out.", epilog=EXIT_CODES,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--version", action="version", version=f"%(prog)s {_version()}")
    commands = parser.add_subparsers(dest="command", metavar="COMMAND")

    run = commands.add_parser("run", help="stream a folder of images, a glob or a video into an output folder",
                              description="Stream frames through the model; every frame's results are written as "
                              "they are produced, the point cloud, trajectory and summary at the end.",
                              epilog=RUN_EXAMPLES, formatter_class=argparse.RawDescriptionHelpFormatter)
    run.add_argument("input", nargs="*", help="a folder of images (natural order), a glob pattern, an image or a "
                     "video file; several inputs of one frame size stream as members of one program, each into "
                     "OUT/<its name>")
    run.add_argument("--inputs", metavar="LIST.txt", default=None, help="inputs one per line (with or instead of "
                     "INPUT ...): streamed together as several inputs are")
    run.add_argument("--example", action="store_true", help="write the built-in synthetic room sequence (with its "
                     "ground truth) into OUT/input, run on it and score the run against the ground truth (depth "
                     "Abs Rel, delta<1.25, ATE; in the report and summary.json)")
    run.add_argument("--example-frames", type=_integer, default=16, help="frames of --example (default 16)")
    run.add_argument("--out", "-o", help="output folder (required unless --resume)")
    run.add_argument("--checkpoint-every", type=_integer, default=None, metavar="K", help="save the whole stream "
                     "state every K frames into OUT/resume (atomically; removed when the run completes)")
    run.add_argument("--resume", metavar="OUT", default=None, help="continue the killed run in OUT from its last "
                     "saved state: the same input and options (leave them out, or give the saved values)")
    model = run.add_argument_group("model")
    model.add_argument("--checkpoint", help="hf:lch01/StreamVGGT (the released weights; also hf:OWNER/REPO/FILE "
                       "and @REVISION: downloaded with huggingface_hub, HF_TOKEN/HF_ENDPOINT/HF_HUB_OFFLINE honoured, "
                       "then converted once and cached), a torch .pth/.safetensors file (converted once and "
                       "cached) or an orbax directory made by `convert`; without one the shipped weights of "
                       "--preset (small_scenes; small_scenes_track with --track), trained on generated scenes only, "
                       "not the released checkpoint")
    model.add_argument("--preset", help="architecture (streamvggt_1b, small, small_track, tiny, tiny_dino, "
                       "tiny_track, mid; default: the checkpoint's; streamvggt_1b for a torch file or hub name; "
                       "without a checkpoint small, or small_track with --track: the presets with shipped weights; "
                       "any other needs --checkpoint or --random-weights)")
    model.add_argument("--random-weights", action="store_true", help="RANDOM weights of --preset (default tiny; "
                       "tiny_track with --track), seeded by --seed, instead of the shipped ones: results mean "
                       "nothing (a baseline, the plumbing); not with --checkpoint")
    model.add_argument("--cache-dir", default=None, help="where converted torch checkpoints and compiled XLA "
                       "programs are cached (default ~/.cache/evict3r-jax)")
    model.add_argument("--no-compilation-cache", action="store_true", help="do not keep compiled programs in "
                       "CACHE_DIR/xla (the cache makes later runs start in seconds)")
    model.add_argument("--dtype", default="auto", choices=("auto", "float32", "bfloat16"), help="aggregator "
                       "compute and KV-cache dtype (heads, norms and softmax stay float32); default auto: bfloat16 "
                       "on GPU and TPU, float32 on the CPU. bfloat16 halves the cache and, on CPUs with AMX, runs "
                       "about 1.6x faster (outputs within ~1e-2 of float32)")
    model.add_argument("--camera-mode", default="upstream", choices=("upstream", "per_iteration"),
                       help="camera-head cache: upstream inference() (default) or one cache per refinement "
                       "iteration (equals the clip forward)")
    model.add_argument("--seed", type=_integer, default=0, help="seed of the random weights (--random-weights)")
    frames = run.add_argument_group("frames")
    frames.add_argument("--mode", default="crop", choices=("crop", "pad"), help="preprocessing as upstream "
                        "(default crop)")
    frames.add_argument("--size", type=_integer, default=None, help="model input width (crop) or side (pad), "
                        "a multiple of 14 (default: 112 with the shipped weights, the width they were trained at; "
                        "518 with --checkpoint or --random-weights)")
    frames.add_argument("--stride", type=_integer, default=1, help="keep every N-th frame (default 1)")
    frames.add_argument("--max-frames", type=_integer, default=None, help="stop after N frames")
    cache = run.add_argument_group("cache")
    cache.add_argument("--capacity-frames", type=_integer, default=None, help="KV-cache capacity in frames "
                       "(default: the number of frames; a video of unknown length needs this or --max-frames)")
    cache.add_argument("--policy", default=None, help="eviction policy: evict3r (the paper's, with fixes), "
                       "evict3r_official (the official code exactly), uniform, h2o, random, window, or none "
                       "(default: evict3r with a --budget, none without: keep every token)")
    cache.add_argument("--budget", default=None, help="cache budget for --policy: a fraction of the stream "
                       "(0.3), tokens per layer (4000tok) or bytes for the whole cache (512MB, 2GiB); auto: the "
                       "largest budget whose compiled step (parameters, cache, temporaries) fits --memory, by "
                       "default the device's free memory less 10%%")
    cache.add_argument("--memory", metavar="SIZE", default=None, help="the device memory the whole run may use "
                       "(20GB, 16GiB): picks the largest eviction budget that fits beside the parameters and the "
                       "step's temporaries, from XLA's memory analysis of the compiled step (implies --budget auto)")
    cache.add_argument("--temp", type=number_type(float, above=0), default=1.5, help="Evict3R allocation "
                       "temperature, > 0 (default 1.5)")
    cache.add_argument("--window", type=number_type(int, minimum=0), default=0, help="recent frames never evicted "
                       "(default 0)")
    cache.add_argument("--headroom", type=number_type(float, minimum=1), default=1.5, help="static capacity over "
                       "the average per-layer budget, >= 1 (default 1.5)")
    cache.add_argument("--camera-capacity-frames", type=_integer, default=None, help="camera-head cache "
                       "capacity in frames (default: --capacity-frames); past it the oldest frame but the first "
                       "is dropped")
    tracking = run.add_argument_group("point tracking (a model with the track head: without --checkpoint the "
                                      "shipped small_scenes_track)")
    tracking.add_argument("--track", metavar="grid:N|POINTS.txt", default=None, help="track query points of "
                          "frame 0: an N x N grid, or a file of 'x y' per line (pixels of the preprocessed "
                          "frame); writes track/track_vis/track_conf per frame, tracks.npz and tracks.png")
    tracking.add_argument("--track-mode", default="query", choices=("query", "upstream"), help="query: each "
                          "frame tracked against the query frame (default); upstream: upstream inference()'s "
                          "parity mode (tracks never move)")
    outputs = run.add_argument_group("outputs")
    outputs.add_argument("--conf-percentile", type=number_type(float, minimum=0, maximum=100), default=None, help="point cloud: keep points whose "
                         "confidence is above this percentile (default 50 unless --conf-threshold is given)")
    outputs.add_argument("--conf-threshold", type=number_type(float), default=None, help="point cloud: keep points with "
                         "confidence >= this (with --conf-percentile, the stricter wins)")
    outputs.add_argument("--max-points", type=_integer, default=4_000_000, help="at most this many points "
                         "in points.ply (default 4,000,000)")
    outputs.add_argument("--overwrite", action="store_true", help="replace the outputs of an earlier run in OUT "
                         "(without it a folder holding another run's outputs is refused; --resume continues one)")
    outputs.add_argument("--glb", action="store_true", help="also write scene.glb with camera frusta (needs trimesh)")
    outputs.add_argument("--rerun", metavar="FILE.rrd", default=None, help="log every frame as it is produced to "
                         "a Rerun recording (open it with `rerun FILE.rrd`; needs evict3r-jax[viewer])")
    outputs.add_argument("--rerun-spawn", action="store_true", help="log every frame to a Rerun viewer started "
                         "for it (needs evict3r-jax[viewer])")
    _add_logging_options(run)

    view = commands.add_parser("view", help="replay an output folder into a Rerun recording (needs "
                               "evict3r-jax[viewer])", description="Replay the frames of an output folder "
                               "(image, depth, confident points, camera, trajectory) into a Rerun .rrd file or a "
                               "spawned viewer.")
    view.add_argument("out_dir", metavar="OUT", help="an output folder of `run`")
    view.add_argument("--rrd", metavar="FILE.rrd", default=None, help="recording to write (default OUT/scene.rrd "
                      "unless --spawn)")
    view.add_argument("--spawn", action="store_true", help="start a Rerun viewer and log to it")
    _add_logging_options(view, quiet=False)

    convert = commands.add_parser("convert", help="convert a torch checkpoint into an orbax directory",
                                  description=CONVERT_DESCRIPTION)
    add_convert_arguments(convert)

    for name, (module, help_text) in EXTERNAL_COMMANDS.items():
        if _module_exists(module):
            commands.add_parser(name, help=help_text, add_help=False)
    return parser


CONVERT_DESCRIPTION = ("Convert a torch StreamVGGT checkpoint (.pth/.pt/.safetensors) into an orbax directory "
                       "that `evict3r-jax run --checkpoint` loads. Refuses, listing every offender, a checkpoint "
                       "with unmapped or missing keys or wrong shapes; reports the track-head keys it skips.")


def add_convert_arguments(parser: argparse.ArgumentParser):
    parser.add_argument("source", metavar="IN", help="torch checkpoint (.pth/.pt/.safetensors), or a hub name: "
                        "hf:lch01/StreamVGGT (the released checkpoints.pth), hf:OWNER/REPO/FILE, @REVISION "
                        "(downloaded into huggingface_hub's cache first)")
    parser.add_argument("destination", metavar="OUT", help="output orbax checkpoint directory")
    parser.add_argument("--preset", default="streamvggt_1b", help="architecture of the checkpoint "
                        "(default streamvggt_1b, the released lch01/StreamVGGT checkpoints.pth)")
    parser.add_argument("--overwrite", action="store_true", help="replace the checkpoint in OUT (without it a "
                        "folder that is not empty is refused)")
    _add_logging_options(parser, quiet=False)


def _version() -> str:
    from evict3r_jax import __version__

    return __version__


# ----------------------------------------------------------------------------------------------------
# Commands
# ----------------------------------------------------------------------------------------------------


def enable_compilation_cache(cache_dir: str | None) -> str | None:
    """Keep compiled XLA programs (the step, and the many small ones of random initialisation) on disk.

    Only when the user has not configured JAX's cache already (JAX_COMPILATION_CACHE_DIR); it takes effect
    only before the process's first compilation, which is the case for the command line.
    """
    import os

    import jax

    if os.environ.get("JAX_COMPILATION_CACHE_DIR") or jax.config.jax_compilation_cache_dir:
        return jax.config.jax_compilation_cache_dir
    from evict3r_jax import runner

    path = os.path.join(os.path.expanduser(cache_dir or str(runner.DEFAULT_CACHE_DIR)), "xla")
    try:
        os.makedirs(path, exist_ok=True)
    except OSError as error:
        logging.getLogger(__name__).warning("no compilation cache (%s): %s", path, error)
        return None
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    return path


def _run_options(args) -> dict:
    """The run options (``runner.RunOptions`` fields) from the parsed arguments."""
    import dataclasses

    from evict3r_jax.runner import RunOptions

    return {field.name: getattr(args, field.name) for field in dataclasses.fields(RunOptions)}


def explicit_run_options(argv: Sequence[str]) -> set[str]:
    """The destinations of the ``run`` options written on the command line (not left at their defaults)."""
    parser = build_parser()
    run = parser._subparsers._group_actions[0].choices["run"]
    for action in run._actions:
        action.default = argparse.SUPPRESS
    return set(vars(parser.parse_args(list(argv)))) - {"command"}


def _cmd_run(args, parser, argv: Sequence[str]) -> int:
    from evict3r_jax import runner

    if not args.no_compilation_cache:
        enable_compilation_cache(args.cache_dir)
    progress = not args.quiet and sys.stderr is not None
    live = None
    if args.rerun is not None or args.rerun_spawn:
        from evict3r_jax import viewer

        live = viewer.LiveView(args.rerun, spawn=args.rerun_spawn)
    try:
        return _cmd_run_streams(args, parser, argv, runner, progress, live)
    finally:
        if live is not None:
            live.close()


def _cmd_run_streams(args, parser, argv: Sequence[str], runner, progress: bool, live) -> int:
    from evict3r_jax.runner import many

    inputs = list(args.input) + (many.read_input_list(args.inputs) if args.inputs is not None else [])
    if len(inputs) > 1:
        return _cmd_run_many(args, parser, inputs, runner, progress)
    args.input = inputs[0] if inputs else None
    if args.resume is not None:
        if args.example or (args.out is not None and args.out != args.resume):
            parser.error("--resume OUT continues the run in OUT: give no --example, and no other --out")
        if args.overwrite:
            parser.error("--resume OUT continues the run in OUT, --overwrite replaces it: give one of them")
        explicit = explicit_run_options(argv)
        given = {name: value for name, value in _run_options(args).items() if name in explicit}
        summary = runner.resume_stream(args.resume, input=args.input, progress=progress,
                                       checkpoint_every=args.checkpoint_every, on_frame=live, **given)
        _report(summary)
        return EXIT_OK
    if args.example == (args.input is not None):
        parser.error("give INPUT or --example (one of them)")
    if args.out is None:
        parser.error("the following arguments are required: --out")
    options = dict(_run_options(args), progress=progress, checkpoint_every=args.checkpoint_every, on_frame=live,
                   overwrite=args.overwrite)
    if options["size"] is None:  # run_example picks the example's size itself
        if args.example:
            del options["size"]
        else:
            options["size"] = _default_size(options, runner)
    if args.example:
        summary = runner.run_example(args.out, n_frames=args.example_frames, **options)
    else:
        summary = runner.run_stream_to_dir(args.input, args.out, **options)
    _report(summary)
    return EXIT_OK


def _cmd_run_many(args, parser, inputs: list[str], runner, progress: bool) -> int:
    from evict3r_jax.runner import many

    if args.example or args.resume is not None:
        parser.error("several inputs: give no --example and no --resume")
    if args.out is None:
        parser.error("the following arguments are required: --out")
    options = dict(_run_options(args), progress=progress, checkpoint_every=args.checkpoint_every,
                   overwrite=args.overwrite, rerun=args.rerun or args.rerun_spawn)
    if options["size"] is None:
        options["size"] = _default_size(options, runner)
    for summary in many.run_many(inputs, args.out, **options):
        _report(summary)
    return EXIT_OK


def _default_size(options: dict, runner) -> int:
    """The input width without --size: the shipped weights' training width when they are used, else 518; said in
    the log when it is not upstream's 518."""
    size = runner.default_run_size(checkpoint=options["checkpoint"], preset=options["preset"],
                                   random_weights=options["random_weights"], track=options["track"] is not None)
    if size != runner.eio.DEFAULT_TARGET_SIZE:
        logging.getLogger("evict3r_jax.runner").info(
            "no --size: frames are resized to %d wide, the width the shipped weights were trained at "
            "(--size %d for upstream's input size)", size, runner.eio.DEFAULT_TARGET_SIZE)
    return size


def _report(summary: dict):
    """The final short report (stdout)."""
    out = summary.get("out_dir")
    timing = summary.get("timing", {})
    outputs = summary.get("outputs", {})
    state = "done" if summary.get("completed") else f"STOPPED at frame {summary.get('stopped_at')}"
    if summary.get("resumed"):
        state += f" (resumed at frame {summary['resumed']['from_frame']})"
    lines = [f"{state}: {summary.get('frames', 0)} frames of {summary['input']['image_width']}x"
             f"{summary['input']['image_height']} -> {out}"]
    mean = timing.get("latency_ms_mean")
    compile_s = timing.get("compile_s")
    lines.append("  " + ", ".join(filter(None, [
        f"compile {compile_s:.1f} s" if compile_s is not None else None,
        f"first step {timing['first_step_ms']:.0f} ms" if timing.get("first_step_ms") is not None else None,
        f"then {mean:.1f} ms/frame" if mean is not None else None,
        f"cache {summary['cache']['bytes']['total'] / 2**20:.1f} MiB ({_describe_policy(summary['model'])})",
        f"peak RSS {summary['memory']['peak_rss_bytes'] / 2**20:.0f} MiB" if "memory" in summary else None,
    ])))
    files = [outputs.get(k) for k in ("frames_dir", "depth_dir", "points_ply", "trajectory_tum", "intrinsics_json",
                                      "glb", "tracks_npz", "tracks_png", "summary") if outputs.get(k)]
    lines.append("  wrote " + ", ".join(f"{f}/" if f in ("frames", "depth") else f for f in files)
                 + (f" ({outputs['points']} points)" if "points" in outputs else ""))
    metrics = summary.get("example_metrics")
    if metrics:
        frames = metrics["frames"]
        lines.append(f"  example vs ground truth ({frames} frame{'s' if frames != 1 else ''}): " + ", ".join([
            f"depth Abs Rel {_number(metrics['abs_rel'], '.3f')}",
            f"delta<1.25 {_number(metrics['delta_1.25'], '.1%')}",
            f"ATE {_number(metrics['ate'], '.3f', ' m')}"
            + (f" ({metrics['ate_pct_path']:.1f}% of the {metrics['path_length']:.2f} m path)"
               if metrics.get("ate_pct_path") is not None else ""),
        ]))
    track_metrics = (metrics or {}).get("tracks")
    if track_metrics:
        lines.append(f"  tracks vs ground truth: median {_number(track_metrics['median_px'], '.2f', ' px')}, "
                     f"within 4 px {_number(track_metrics['within_4px'], '.1%')}, visibility accuracy "
                     f"{_number(track_metrics['vis_acc'], '.1%')} ({track_metrics['visible_points']} visible points)")
    if summary.get("pretrained"):
        lines.append(f"  note: shipped weights {summary['pretrained']}, trained on generated scenes only (not the "
                     "released checkpoint)")
    if summary.get("random_weights"):
        why = summary.get("model", {}).get("random_reason")
        lines.append(f"  WARNING: RANDOM WEIGHTS{f' ({why})' if why else ''}: these results mean nothing")
    print("\n".join(lines), flush=True)


def _number(value, spec: str, unit: str = "") -> str:
    return "n/a" if value is None else format(value, spec) + unit


def _describe_policy(model: dict) -> str:
    if model.get("policy", "none") == "none":
        return "no eviction"
    return f"policy {model['policy']}, budget {model.get('budget')}"


def _cmd_view(args) -> int:
    from evict3r_jax import viewer

    rrd = args.rrd if args.rrd is not None or args.spawn else f"{args.out_dir.rstrip('/')}/scene.rrd"
    frames = viewer.view_output_dir(args.out_dir, rrd, spawn=args.spawn)
    where = ", ".join(filter(None, [rrd, "the spawned viewer" if args.spawn else None]))
    print(f"logged {frames} frames of {args.out_dir} to {where}" + (f" (open it with: rerun {rrd})" if rrd else ""),
          flush=True)
    return EXIT_OK


def _cmd_convert(args) -> int:
    from evict3r_jax import runner
    from weights_convert.checkpoint import claim_destination

    claim_destination(args.destination, overwrite=args.overwrite)
    report = runner.convert_checkpoint(args.source, args.destination, preset=args.preset)
    print(f"converted {args.source} -> {args.destination} (preset {args.preset})\n{runner.describe_report(report)}",
          flush=True)
    return EXIT_OK


def _user_errors() -> tuple[type[BaseException], ...]:
    from evict3r_jax.io import InputError

    errors: list[type[BaseException]] = [InputError]
    try:
        from weights_convert import ConversionError

        errors.append(ConversionError)
    except ImportError:  # pragma: no cover
        pass
    return tuple(errors)


def _fail(message: str, error: BaseException | None, debug: bool, code: int) -> int:
    if debug and error is not None:
        traceback.print_exception(error, file=sys.stderr)
    sys.stderr.write(f"{PROG}: error: {message}\n")
    sys.stderr.flush()
    return code


# What a user can do about an environment error, by errno.
ENVIRONMENT_HINTS = {errno.ENOSPC: "free some space or choose another --out", errno.EDQUOT: "free some space",
                     errno.EROFS: "choose a writable --out", errno.EACCES: "choose a folder you can write",
                     errno.EPERM: "choose a folder you can write"}


def _environment_problem(error: BaseException) -> str:
    """One line: the file and the cause (``[Errno 28] No space left on device: 'x'`` becomes readable)."""
    if not isinstance(error, OSError):
        return f"out of memory: {error}" if str(error) else "out of memory"
    cause = error.strerror or str(error)
    hint = ENVIRONMENT_HINTS.get(error.errno)
    where = f"{error.filename}" + (f" -> {error.filename2}" if error.filename2 else "")
    return (f"{where}: " if error.filename else "") + cause + (f" ({hint})" if hint else "")


# The files made from all frames at the end (the summary's "outputs" keys), as the last line names them.
FINAL_OUTPUTS = (("trajectory_tum", "trajectory"), ("points_ply", "point cloud"), ("summary", "summary"))


def _and(names: list[str]) -> str:
    return ", ".join(names[:-1]) + " and " + names[-1] if len(names) > 1 else "".join(names)


def _partial_note(error: BaseException) -> str:
    summary = getattr(error, "summary", None)
    if not isinstance(summary, dict):
        return ""
    outputs = summary.get("outputs") or {}
    if not outputs:  # the output folder itself is gone
        return f"\n  stopped at frame {summary.get('stopped_at')}; nothing more was written"
    kept = [name for key, name in FINAL_OUTPUTS if key in outputs]
    n = summary.get("frames", 0)
    note = (f"\n  stopped at frame {summary.get('stopped_at')}; "
            + ("the frame before it" if n == 1 else f"the {n} frames before it")
            + (f" and their {_and(kept)}" if kept else "") + (" is" if n == 1 and not kept else " are")
            + f" in {summary.get('out_dir')}")
    if len(kept) < len(FINAL_OUTPUTS):
        note += f" (not written: {_and([name for key, name in FINAL_OUTPUTS if key not in outputs])})"
    if summary.get("resume"):
        note += (f"\n  the state after frame {summary['resume']['frames']} is saved: continue with "
                 f"`{summary['resume']['command']}`")
    return note


def _dispatch(args, parser, argv: Sequence[str]) -> int:
    if args.command == "run":
        return _cmd_run(args, parser, argv)
    if args.command == "convert":
        return _cmd_convert(args)
    if args.command == "view":
        return _cmd_view(args)
    parser.print_help(sys.stderr)
    return EXIT_USAGE


def run_command(args, parser, argv: Sequence[str] = ()) -> int:
    """Run a parsed command (from ``argv``) with the CLI's logging and error reporting."""
    level = args.log_level or ("warning" if getattr(args, "quiet", False) else "info")
    debug = level == "debug"
    with _Logging(level):
        try:
            return _dispatch(args, parser, argv)
        except KeyboardInterrupt as error:
            return _fail("interrupted" + _partial_note(error), error, debug, EXIT_INTERRUPTED)
        except _user_errors() as error:
            return _fail(f"{error}{_partial_note(error)}", error, debug, EXIT_USAGE)
        except FileNotFoundError as error:
            return _fail(str(error), error, debug, EXIT_USAGE)
        except (OSError, MemoryError) as error:  # the disk, the folder or the memory, not the program
            return _fail(f"{_environment_problem(error)}{_partial_note(error)}", error, debug, EXIT_ENVIRONMENT)
        except Exception as error:  # noqa: BLE001 - an internal error: show everything
            traceback.print_exception(error, file=sys.stderr)
            return _fail(f"{type(error).__name__}: {error}{_partial_note(error)}", None, debug, EXIT_ERROR)


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in EXTERNAL_COMMANDS and _module_exists(EXTERNAL_COMMANDS[argv[0]][0]):
        module = importlib.import_module(EXTERNAL_COMMANDS[argv[0]][0])
        code = module.main(argv[1:])
        return EXIT_OK if code is None else int(code)
    parser = build_parser()
    args = parser.parse_args(argv)  # exits 2 with argparse's message on a usage error
    if args.command is None:
        parser.print_help(sys.stderr)
        return EXIT_USAGE
    return run_command(args, parser, argv)


if __name__ == "__main__":
    sys.exit(main())

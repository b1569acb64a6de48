"""The streaming job behind ``evict3r-jax run``, usable from Python and notebooks.

    from evict3r_jax import runner
    summary = runner.run_example("out/example", n_frames=8)      # built-in synthetic room, shipped weights, 112x84
    summary = runner.run_stream_to_dir("frames/", "out/scene", checkpoint="ckpt/streamvggt_1b")

Without a checkpoint a run loads the shipped weights (``evict3r_jax.pretrained``: preset small, trained on
generated scenes only, not the released checkpoint); ``random_weights=True``, or a preset other than theirs,
runs random weights and says so loudly.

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
                              (and for the example: depth and pose metrics against its ground truth)

A stream interrupted at frame k (an exception, a bad frame, Ctrl-C) keeps frames 0..k-1, writes the files
above for them with ``completed: false, stopped_at: k``, and re-raises the original exception with the
summary attached as ``error.summary``. Every writer is atomic, so nothing on disk is ever half-written.

User mistakes raise ``RunError`` (a ``evict3r_jax.io.InputError``), whose message names the option or file.

A run is a short pipeline (``pipeline``): ``set_up`` (``open_input``, ``plan_cache``, ``load_model``), ``stream``
and ``finish``; ``run_stream_to_dir`` does them in a row. With ``checkpoint_every=K`` a resume point (``resume``)
is saved every K frames, and ``resume_stream(out_dir)`` continues a killed run from it with results equal to an
uninterrupted run's.
"""

from evict3r_jax import config as config_lib  # noqa: F401 - runner.config_lib, used by tests and notebooks
from evict3r_jax import io as eio  # noqa: F401
from evict3r_jax.runner.models import (DEFAULT_CONVERT_PRESET, DEFAULT_RANDOM_PRESET, NOT_THE_RELEASED_CHECKPOINT,
                                       RANDOM_WEIGHTS_WARNING, SHIPPED_WEIGHTS, TORCH_SUFFIXES, LoadedModel,
                                       convert_checkpoint, load_model, pretrained_note, resolve_config,
                                       shipped_preset, shipped_weights)
from evict3r_jax.runner.options import (CAMERA_MODES, DEFAULT_CACHE_DIR, DEFAULT_CONF_PERCENTILE, DEFAULT_MAX_POINTS,
                                        DEFAULT_POLICY, SUPPORTED_DTYPES, RunError, RunOptions, policy_for)
from evict3r_jax.runner.outputs import (DEPTH_DIR, EXAMPLE_INPUT_DIR, FRAMES_DIR, INTRINSICS_JSON, POINTS_PLY,
                                        SCENE_GLB, SUMMARY_JSON, TRAJECTORY_TUM)
from evict3r_jax.runner.pipeline import (Run, StreamResult, StreamStart, example_metrics, default_run_size,
                                         example_size, finish, jitted_step, prepare_example, resume_stream,
                                         run_example, run_stream_to_dir, set_up, stream)
from evict3r_jax.runner.plan import cache_bytes_by_part, open_input, plan_cache
from weights_convert.files import describe_offenders, describe_report, preset_name_of, report_dict

DEFAULT_EXAMPLE_FRAMES = 16

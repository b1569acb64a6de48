"""Input and output for the evict3r-jax tool; ``from evict3r_jax import io as eio`` gives every name below.

Input side (spec B.9): find the frames of a folder, a glob pattern or a video file (``inputs``), and iterate
over them lazily, one frame at a time (``frames``), each prepared exactly as upstream
``load_and_preprocess_images`` would prepare it (``preprocess``). Output side: per-frame npz files, PNGs
and depth previews, JSON (``writers``), a merged coloured PLY point cloud and an optional GLB
(``pointcloud``), a TUM trajectory and intrinsics JSON (``trajectory``), each with a reader so tests can
check what was written. Every writer writes atomically (``writers.atomic_output``).

Conventions (spec B.12): an extrinsic is camera-from-world ``[R | t]`` (3x4) in OpenCV axes (x right,
y down, z forward); a pixel in row ``v`` and column ``u`` has image coordinates ``(u, v)`` (integer pixel
centres, as upstream ``depth_to_cam_coords_points`` uses ``np.arange``). Rotations, quaternions,
inversion and unprojection are ``evict3r_jax.geometry``'s.
"""

from evict3r_jax.io.frames import Frame, iter_frames, read_ahead
from evict3r_jax.io.inputs import (
    IMAGE_EXTENSIONS,
    VIDEO_EXTENSIONS,
    FrameSource,
    InputError,
    check_frame_sizes,
    count_frames,
    is_image_file,
    iter_source_images,
    iter_video_images,
    list_frames,
    load_image,
    natural_sort_key,
    natural_sorted,
    probe_video,
    read_image_size,
)
from evict3r_jax.io.pointcloud import (
    OPENCV_TO_GLTF,
    PERCENTILE_SAMPLE_BUDGET,
    camera_frustum_segments,
    confidence_mask,
    filter_points,
    merge_point_cloud,
    read_glb_points,
    read_ply,
    write_glb,
    write_ply,
)
from evict3r_jax.io.preprocess import (
    DEFAULT_TARGET_SIZE,
    PATCH_SIZE,
    PREPROCESS_MODES,
    output_size,
    pad_to_square,
    preprocess_image,
    preprocessed_size,
    round_to_patch_multiple,
    to_rgb,
)
from evict3r_jax.io.trajectory import read_intrinsics_json, read_tum, write_intrinsics_json, write_tum
from evict3r_jax.io.writers import (
    FRAME_NPZ_KEYS,
    apply_colormap,
    atomic_output,
    depth_to_color,
    image_to_uint8,
    read_frame_npz,
    read_json,
    write_depth_preview,
    write_frame_npz,
    write_json,
    write_png,
)

__all__ = [
    "DEFAULT_TARGET_SIZE",
    "FRAME_NPZ_KEYS",
    "IMAGE_EXTENSIONS",
    "OPENCV_TO_GLTF",
    "PATCH_SIZE",
    "PERCENTILE_SAMPLE_BUDGET",
    "PREPROCESS_MODES",
    "VIDEO_EXTENSIONS",
    "Frame",
    "FrameSource",
    "InputError",
    "apply_colormap",
    "atomic_output",
    "camera_frustum_segments",
    "check_frame_sizes",
    "confidence_mask",
    "count_frames",
    "depth_to_color",
    "filter_points",
    "image_to_uint8",
    "is_image_file",
    "iter_frames",
    "read_ahead",
    "iter_source_images",
    "iter_video_images",
    "list_frames",
    "load_image",
    "merge_point_cloud",
    "natural_sort_key",
    "natural_sorted",
    "output_size",
    "pad_to_square",
    "preprocess_image",
    "preprocessed_size",
    "probe_video",
    "read_frame_npz",
    "read_glb_points",
    "read_image_size",
    "read_intrinsics_json",
    "read_json",
    "read_ply",
    "read_tum",
    "round_to_patch_multiple",
    "to_rgb",
    "write_depth_preview",
    "write_frame_npz",
    "write_glb",
    "write_intrinsics_json",
    "write_json",
    "write_png",
    "write_ply",
    "write_tum",
]

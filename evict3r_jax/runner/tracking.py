"""Point tracking in a run (``run --track grid:N`` or ``--track points.txt``): query points on frame 0, tracked on
every frame by ``track_stream`` from the step's collected layers (so it works under any eviction budget).

Per frame the npz gets ``track`` [Q, 2] (pixels of the preprocessed frame), ``track_vis`` [Q], ``track_conf`` [Q];
at the end ``tracks.npz`` (tracks [S, Q, 2], vis [S, Q], conf [S, Q], query_points [Q, 2]) and ``tracks.png``
(the tracks drawn over the last frame).
"""

from __future__ import annotations

import colorsys
import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from evict3r_jax import io as eio
from evict3r_jax.runner.options import RunError

TRACKS_NPZ, TRACKS_PNG = "tracks.npz", "tracks.png"
TRACK_NPZ_KEYS = ("track", "track_vis", "track_conf")
TRACK_MODES = ("query", "upstream")
MAX_GRID = 64
VISIBLE = 0.5              # track_vis at or above: drawn as a dot
PICTURE_MIN_SIDE = 512     # tracks.png is the last frame scaled up (nearest) to at least this long side


def parse_spec(spec: str):
    """('grid', n) for "grid:N", or ('points', array [Q, 2]) for a points file (x y per line; blank lines and
    lines starting with # skipped). RunError naming the option or the file (and its line)."""
    match = re.fullmatch(r"grid:(\d+)", spec.strip())
    if match:
        n = int(match.group(1))
        if not 1 <= n <= MAX_GRID:
            raise RunError(f"option --track {spec}: the grid side must be within 1..{MAX_GRID}")
        return "grid", n
    if spec.startswith("grid"):
        raise RunError(f"option --track {spec}: write grid:N (an N x N grid on frame 0) or a points file")
    path = Path(spec).expanduser()
    if not path.is_file():
        raise RunError(f"option --track {spec}: no such points file (or write grid:N)")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as error:
        raise RunError(f"option --track: cannot read points file {path}: {error}") from error
    points = []
    for number, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        fields = line.replace(",", " ").split()
        try:
            values = [float(v) for v in fields]
        except ValueError:
            values = []
        if len(values) != 2 or not all(math.isfinite(v) for v in values):
            raise RunError(f"points file {path}, line {number}: expected 'x y' (two finite numbers), got {line!r}")
        points.append(values)
    if not points:
        raise RunError(f"points file {path}: no points (write 'x y' per line, pixels of the preprocessed frame)")
    return "points", np.asarray(points, np.float32)


def query_points(spec: str, image_size: tuple[int, int]) -> np.ndarray:
    """[Q, 2] pixel (x, y) query points of frame 0; RunError for a point outside the (width, height) image."""
    from evict3r_jax import track_stream

    kind, value = parse_spec(spec)
    width, height = image_size
    if kind == "grid":
        return track_stream.grid_points((height, width), value)
    outside = [i for i, (x, y) in enumerate(value) if not (0 <= x <= width - 1 and 0 <= y <= height - 1)]
    if outside:
        x, y = value[outside[0]]
        raise RunError(f"points file {spec}: point {outside[0] + 1} ({x:g}, {y:g}) is outside the preprocessed "
                       f"frame ({width}x{height}: x in [0, {width - 1}], y in [0, {height - 1}]); "
                       f"{len(outside)} of {len(value)} points outside")
    return value


def check_model(cfg, config_name: str) -> None:
    if not cfg.with_track_head:
        raise RunError(f"option --track: the model ({config_name}) has no track head; leave out --preset for the "
                       "shipped one (small_scenes_track), use a checkpoint with one (StreamVGGT's carries it) or, "
                       "for random weights, --random-weights --preset tiny_track")


@dataclass
class Tracker:
    """The per-run tracker: a static-shape state with one slot per query point and its jitted step."""

    points: np.ndarray
    mode: str
    step_fn: object
    state: object
    params: object

    @classmethod
    def start(cls, params, cfg, image_size: tuple[int, int], points: np.ndarray, mode: str) -> "Tracker":
        from evict3r_jax import track_stream

        width, height = image_size
        key = (cfg, (height, width), mode)
        if key not in _TRACK_STEPS:
            _TRACK_STEPS[key] = track_stream.make_step(cfg, (height, width), mode=mode)
        import jax

        # Committed like the states the step returns, so frame 1 does not compile the step a second time.
        state = jax.device_put(track_stream.init_state(cfg, (height, width), num_slots=len(points)),
                               jax.devices()[0])
        return cls(points, mode, _TRACK_STEPS[key], state, params)

    def __call__(self, layers, first: bool) -> dict:
        """Device outputs (track, track_vis, track_conf) of one frame; ``first``: frame 0, where the points start."""
        import jax.numpy as jnp

        from evict3r_jax import track_stream

        pts, add, drop = track_stream.queries(len(self.points), self.points if first else None)
        out, self.state = self.step_fn(self.params, self.state, layers.astype(jnp.float32), pts, add, drop)
        return {key: out[key] for key in TRACK_NPZ_KEYS}


_TRACK_STEPS: dict = {}


def summary_entry(spec: str, mode: str, points: np.ndarray) -> dict:
    kind = "grid" if spec.strip().startswith("grid") else "points"
    return {"spec": spec, "kind": kind, "mode": mode, "num_points": int(len(points)),
            "query_frame": 0, "query_points": np.asarray(points).round(3).tolist()}


def _colours(n: int) -> list[tuple[int, int, int]]:
    return [tuple(int(255 * c) for c in colorsys.hsv_to_rgb(i / max(n, 1), 0.9, 1.0)) for i in range(n)]


def draw_tracks(image: np.ndarray, tracks: np.ndarray, vis: np.ndarray):
    """A PIL image: ``image`` [H, W, 3] uint8 scaled up (nearest), each point's track [S, 2] as a line coloured
    by its index, its visible positions (vis >= 0.5) as dots, the last frame's a larger ringed dot."""
    from PIL import Image, ImageDraw

    height, width = image.shape[:2]
    scale = max(1, math.ceil(PICTURE_MIN_SIDE / max(height, width)))
    picture = Image.fromarray(np.ascontiguousarray(image[..., :3])).resize((width * scale, height * scale),
                                                                            Image.NEAREST)
    draw = ImageDraw.Draw(picture)
    # Pixel centres: pixel x covers [x, x + 1) in the picture's units before scaling.
    xy = (np.asarray(tracks, np.float64) + 0.5) * scale
    radius = max(2.0, scale / 2)
    for q, colour in enumerate(_colours(tracks.shape[1])):
        line = [tuple(p) for p in xy[:, q]]
        if len(line) > 1:
            draw.line(line, fill=colour, width=max(1, scale // 4))
        for s in range(len(line)):
            if vis[s, q] >= VISIBLE:
                r = radius * (1.6 if s == len(line) - 1 else 0.7)
                x, y = line[s]
                draw.ellipse([x - r, y - r, x + r, y + r], fill=colour,
                             outline=(0, 0, 0) if s == len(line) - 1 else None)
    return picture, scale


def add_to_frame_npz(npz: Path, outputs: dict) -> None:
    """Rewrite a frame's npz (just written by ``eio.write_frame_npz``) with its track outputs added."""
    arrays = eio.read_frame_npz(npz)
    arrays.update({key: np.asarray(outputs[key], np.float32) for key in TRACK_NPZ_KEYS})
    with eio.atomic_output(npz) as handle:
        np.savez(handle, **arrays)


def write_tracks(out_dir: Path, done: list, points: np.ndarray) -> dict:
    """tracks.npz and tracks.png from the frames' npz files; what to add to the summary's outputs."""
    frames = [eio.read_frame_npz(record.npz) for record in done]
    tracks = np.stack([f["track"] for f in frames]).astype(np.float32)
    vis = np.stack([f["track_vis"] for f in frames]).astype(np.float32)
    conf = np.stack([f["track_conf"] for f in frames]).astype(np.float32)
    with eio.atomic_output(out_dir / TRACKS_NPZ) as handle:
        np.savez(handle, tracks=tracks, vis=vis, conf=conf, query_points=np.asarray(points, np.float32),
                 frame_names=np.asarray([record.name for record in done]))
    picture, scale = draw_tracks(frames[-1]["image"], tracks, vis)
    with eio.atomic_output(out_dir / TRACKS_PNG) as handle:
        picture.save(handle, format="PNG")
    return {"tracks_npz": TRACKS_NPZ, "tracks_png": TRACKS_PNG, "tracks_png_scale": scale}

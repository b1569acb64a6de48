"""Seeded procedural scenes with exact ground truth, for training and held-out evaluation.

    scene = scenes.random_scene(seed=3)                       # a room with boxes and pillars, materials, a light
    seq = scenes.render_sequence(scene, n_frames=16, size=(112, 84), path="orbit")
    seq.images, seq.depths, seq.world_points, seq.extrinsics, seq.intrinsics

A scene is an axis-aligned room (its size and proportions drawn per seed), seen from inside, with solid
obstacles in it: boxes turned about the vertical axis and floor-to-ceiling cylindrical pillars, so that nearer
surfaces hide farther ones. Every surface has its own material (two colours with a gradient, soft checker,
stripes at an angle, value noise, a lattice of coloured spots) and is lit by one point light plus ambient light,
with a per-scene exposure and tint. The camera follows one of the paths in :data:`PATHS` (optionally with shake)
and never enters an obstacle or leaves the room.

Rendering is vectorised numpy ray casting: each pixel's ray is intersected with the room's six planes (from
inside), every box (slab test in the box's frame) and every pillar (a quadratic in the horizontal plane); the
nearest hit wins, so depth, world points and the image are exact, occlusions included. A 112x84 frame takes a few
milliseconds, a 518x392 one a few tens.

Conventions are the example's (``evict3r_jax.example``): camera-from-world extrinsics [R | t] in OpenCV axes,
world = the first camera's frame, z-depth, principal point at the image centre, y pointing down. The texture
noise comes from ``example.value_noise`` and the camera orientation from ``example.look_rotation``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from evict3r_jax import geometry
from evict3r_jax.example import look_rotation, value_noise

PATHS = ("walk", "orbit", "pan", "forward")
CAMERA_CLEARANCE = 0.35  # metres between the camera centre and any surface


@dataclass(frozen=True)
class Materials:
    """Per-surface texture parameters, indexed by surface id (room faces 0..5, then obstacles).

    color_a, color_b: [n, 3] ends of the colour gradient; gradient_angle: [n] its direction in the surface's
    (a, b) plane; checker_cell, checker_contrast, stripe_period, stripe_angle, stripe_contrast, noise_frequency,
    noise_contrast, spot_cell, spot_density: [n]; spot_color: [n, 3].
    """

    color_a: np.ndarray
    color_b: np.ndarray
    gradient_angle: np.ndarray
    checker_cell: np.ndarray
    checker_contrast: np.ndarray
    stripe_period: np.ndarray
    stripe_angle: np.ndarray
    stripe_contrast: np.ndarray
    noise_frequency: np.ndarray
    noise_contrast: np.ndarray
    spot_cell: np.ndarray
    spot_density: np.ndarray
    spot_color: np.ndarray


@dataclass(frozen=True)
class Scene:
    """One room and its contents (room frame: origin at the room centre, y down, metres).

    half_extent: [3] room half sizes; boxes: [nb, 7] (centre xyz, half sizes xyz, yaw); pillars: [np, 3]
    (centre x, centre z, radius), floor to ceiling; light: [3] point-light position; ambient, exposure: floats;
    tint: [3]; materials: one entry per surface (6 + nb + np); seed: what drew it.
    """

    half_extent: np.ndarray
    boxes: np.ndarray
    pillars: np.ndarray
    light: np.ndarray
    ambient: float
    exposure: float
    tint: np.ndarray
    materials: Materials
    seed: int


@dataclass(frozen=True)
class Sequence:
    """A rendered camera path and its exact ground truth.

    images: float32 [N, H, W, 3] in [0, 1] (quantised to 1/255 as a PNG would be); depths: float32 [N, H, W]
    z-depth; world_points: float32 [N, H, W, 3] (world = first camera); valid: bool [N, H, W] (every pixel
    hits a surface, so all True; kept for losses and metrics that take a mask); extrinsics: float32 [N, 3, 4]
    camera-from-world; intrinsics: float32 [N, 3, 3]; room_from_camera: float64 [N, 4, 4] (the path in the
    room frame); path: the path kind; seed: the scene's seed.
    """

    images: np.ndarray
    depths: np.ndarray
    world_points: np.ndarray
    valid: np.ndarray
    extrinsics: np.ndarray
    intrinsics: np.ndarray
    room_from_camera: np.ndarray
    path: str
    seed: int

    @property
    def path_length(self) -> float:
        """Length of the camera path (sum of centre displacements, in the scene's metres)."""
        centres = self.room_from_camera[:, :3, 3]
        return float(np.linalg.norm(np.diff(centres, axis=0), axis=-1).sum())


# ----------------------------------------------------------------------------------------------------
# Drawing a scene
# ----------------------------------------------------------------------------------------------------


def _draw_materials(rng: np.random.Generator, n: int) -> Materials:
    hue_base = rng.uniform(0.1, 0.95, (n, 3))
    return Materials(
        color_a=hue_base,
        color_b=np.clip(hue_base + rng.uniform(-0.45, 0.45, (n, 3)), 0.05, 1.0),
        gradient_angle=rng.uniform(0, 2 * np.pi, n),
        checker_cell=rng.uniform(0.2, 0.9, n),
        checker_contrast=rng.uniform(0.0, 0.45, n) * (rng.random(n) < 0.7),
        stripe_period=rng.uniform(0.12, 0.6, n),
        stripe_angle=rng.uniform(0, np.pi, n),
        stripe_contrast=rng.uniform(0.0, 0.2, n) * (rng.random(n) < 0.5),
        noise_frequency=rng.uniform(0.6, 3.0, n),
        noise_contrast=rng.uniform(0.3, 0.8, n),
        spot_cell=rng.uniform(0.35, 1.2, n),
        spot_density=rng.uniform(0.0, 0.6, n),
        spot_color=rng.uniform(0.0, 1.0, (n, 3)),
    )


def random_scene(seed: int, *, max_boxes: int = 4, max_pillars: int = 2) -> Scene:
    """Draw a scene from ``seed`` (same seed, same scene, on every platform).

    The obstacles keep out of a central free region (an ellipse covering half the floor's extent around the
    centre) only partly: they are placed anywhere in the room, and camera paths are later built to avoid
    them (see :func:`camera_path`).
    """
    rng = np.random.default_rng(seed)
    half = np.array([rng.uniform(1.6, 4.0), rng.uniform(1.1, 1.7), rng.uniform(1.6, 4.5)])
    boxes = []
    for _ in range(rng.integers(0, max_boxes + 1)):
        size = np.array([rng.uniform(0.15, 0.6), rng.uniform(0.2, half[1] * 0.9), rng.uniform(0.15, 0.6)])
        centre = np.array([rng.uniform(-1, 1) * (half[0] - size[0] - 0.1),
                           half[1] - size[1],  # standing on the floor (y points down)
                           rng.uniform(-1, 1) * (half[2] - size[2] - 0.1)])
        boxes.append([*centre, *size, rng.uniform(0, np.pi)])
    pillars = []
    for _ in range(rng.integers(0, max_pillars + 1)):
        radius = rng.uniform(0.08, 0.3)
        pillars.append([rng.uniform(-1, 1) * (half[0] - radius - 0.2), rng.uniform(-1, 1) * (half[2] - radius - 0.2),
                        radius])
    n_surfaces = 6 + len(boxes) + len(pillars)
    return Scene(
        half_extent=half,
        boxes=np.asarray(boxes, np.float64).reshape(-1, 7),
        pillars=np.asarray(pillars, np.float64).reshape(-1, 3),
        light=np.array([rng.uniform(-0.7, 0.7) * half[0], -0.8 * half[1], rng.uniform(-0.7, 0.7) * half[2]]),
        ambient=float(rng.uniform(0.3, 0.6)),
        exposure=float(rng.uniform(0.8, 1.25)),
        tint=rng.uniform(0.85, 1.15, 3),
        materials=_draw_materials(rng, n_surfaces),
        seed=int(seed),
    )


# ----------------------------------------------------------------------------------------------------
# Ray casting
# ----------------------------------------------------------------------------------------------------


def _room_hits(half, origin, rays):
    """Exit of rays from inside the box room: (t [R], normal [R, 3] pointing into the room, a, b, face id)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        reach = np.stack([(np.copysign(half[i], rays[:, i]) - origin[i]) / rays[:, i] for i in range(3)], -1)
    reach = np.where(np.isfinite(reach) & (reach > 0), reach, np.inf)
    axis = np.argmin(reach, -1)
    t = np.take_along_axis(reach, axis[:, None], -1)[:, 0]
    positive = np.take_along_axis(rays, axis[:, None], -1)[:, 0] > 0
    face = 2 * axis + positive
    hit = origin + rays * t[:, None]
    normal = np.zeros_like(rays)
    normal[np.arange(len(t)), axis] = np.where(positive, -1.0, 1.0)
    # Texture axes: x walls (z, y), floor/ceiling (x, z), z walls (x, y), as the example's room.
    a = np.where(axis == 0, hit[:, 2], hit[:, 0])
    b = np.where(axis == 1, hit[:, 2], hit[:, 1])
    return t, normal, a, b, face


def _box_hits(box, origin, rays):
    """Entry of rays into one yaw-rotated box from outside: (t [R] with inf on a miss, normal, a, b)."""
    centre, size, yaw = box[:3], box[3:6], box[6]
    c, s = np.cos(yaw), np.sin(yaw)
    rot = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])  # box-to-room
    o = (origin - centre) @ rot
    d = rays @ rot
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (-size - o) / d
        t2 = (size - o) / d
    t1 = np.where(np.isnan(t1), -np.inf, t1)
    t2 = np.where(np.isnan(t2), np.inf, t2)
    near = np.minimum(t1, t2)
    far = np.maximum(t1, t2)
    axis = np.argmax(near, -1)
    t_near = np.take_along_axis(near, axis[:, None], -1)[:, 0]
    t_far = far.min(-1)
    hit_ok = (t_near <= t_far) & (t_near > 1e-6)
    t = np.where(hit_ok, t_near, np.inf)
    sign = -np.sign(np.take_along_axis(d, axis[:, None], -1)[:, 0])
    normal_local = np.zeros_like(rays)
    normal_local[np.arange(len(t)), axis] = sign
    local = o + d * np.where(hit_ok, t_near, 0.0)[:, None]
    a = np.where(axis == 0, local[:, 2], local[:, 0])
    b = np.where(axis == 1, local[:, 2], local[:, 1])
    return t, normal_local @ rot.T, a, b


def _pillar_hits(pillar, origin, rays):
    """Entry of rays into a vertical cylinder (floor to ceiling) from outside: (t, normal, a, b)."""
    cx, cz, radius = pillar
    ox, oz = origin[0] - cx, origin[2] - cz
    dx, dz = rays[:, 0], rays[:, 2]
    qa = dx * dx + dz * dz
    qb = 2 * (ox * dx + oz * dz)
    qc = ox * ox + oz * oz - radius * radius
    disc = qb * qb - 4 * qa * qc
    with np.errstate(divide="ignore", invalid="ignore"):
        t_near = (-qb - np.sqrt(np.maximum(disc, 0.0))) / (2 * qa)
    hit_ok = (disc > 0) & (qa > 1e-12) & (t_near > 1e-6)
    t = np.where(hit_ok, t_near, np.inf)
    tt = np.where(hit_ok, t_near, 0.0)
    px, pz = ox + dx * tt, oz + dz * tt
    normal = np.stack([px, np.zeros_like(px), pz], -1) / radius
    a = radius * np.arctan2(pz, px)  # arc length around the pillar
    b = origin[1] + rays[:, 1] * tt
    return t, normal, a, b


def cast_rays(scene: Scene, origin: np.ndarray, rays: np.ndarray):
    """Nearest hit of rays [R, 3] (room axes) from ``origin``: (t [R], normal [R, 3], a [R], b [R], surface [R]).

    t is the ray parameter (the z-depth when rays have z = 1 in camera axes); surface is the material index.
    """
    t, normal, a, b, surface = _room_hits(scene.half_extent, origin, rays)
    obstacles = [(_box_hits, box) for box in scene.boxes] + [(_pillar_hits, p) for p in scene.pillars]
    for index, (hits, shape) in enumerate(obstacles):
        t_o, n_o, a_o, b_o = hits(shape, origin, rays)
        closer = t_o < t
        t = np.where(closer, t_o, t)
        normal = np.where(closer[:, None], n_o, normal)
        a = np.where(closer, a_o, a)
        b = np.where(closer, b_o, b)
        surface = np.where(closer, 6 + index, surface)
    return t, normal, a, b, surface


def surface_color(materials: Materials, surface: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """float32 [R, 3] unlit albedo in [0, 1] of surface points (a, b in metres along the surface)."""
    m = materials
    a = a.astype(np.float32)
    b = b.astype(np.float32)
    ang = m.gradient_angle[surface]
    along = a * np.cos(ang) + b * np.sin(ang)
    gradient = (0.5 + 0.5 * np.tanh(along / 2.0)).astype(np.float32)[:, None]
    color = m.color_a[surface] * (1 - gradient) + m.color_b[surface] * gradient
    cell = m.checker_cell[surface]
    checker = np.tanh(4.0 * np.sin(np.pi * a / cell) * np.sin(np.pi * b / cell))
    stripe_ang = m.stripe_angle[surface]
    stripes = np.sin(2 * np.pi * (a * np.cos(stripe_ang) + b * np.sin(stripe_ang)) / m.stripe_period[surface])
    shade = 1.0 + m.checker_contrast[surface] * checker + m.stripe_contrast[surface] * stripes
    offset = np.float32(53.0) * surface.astype(np.float32)
    noise = np.zeros_like(a)
    for k, (scale, weight) in enumerate(((1.0, 0.55), (3.3, 0.3), (9.0, 0.15))):
        noise += np.float32(weight) * value_noise(a + offset, b - offset, float(scale), seed=7 + 31 * k)
    noise_fine = value_noise(a * m.noise_frequency[surface].astype(np.float32) + offset, b, 4.0, seed=211)
    contrast = m.noise_contrast[surface]
    color = color * (shade * (1 - contrast / 2 + contrast * (0.6 * noise + 0.4 * noise_fine)))[:, None]
    # Spots: one disc per lattice cell at a random offset, drawn where the cell's hash is under the density.
    spot_cell = m.spot_cell[surface]
    ua, ub = a / spot_cell, b / spot_cell
    ca, cb = np.floor(ua), np.floor(ub)
    salt = surface.astype(np.float32) * np.float32(1009.0)
    present = value_noise(ca + salt, cb, 1.0, seed=401) < m.spot_density[surface]
    centre_a = 0.3 + 0.4 * value_noise(ca + salt, cb, 1.0, seed=402)
    centre_b = 0.3 + 0.4 * value_noise(ca + salt, cb, 1.0, seed=403)
    radius = 0.12 + 0.15 * value_noise(ca + salt, cb, 1.0, seed=404)
    distance = np.hypot(ua - ca - centre_a, ub - cb - centre_b)
    tone = value_noise(ca + salt, cb, 1.0, seed=405)[:, None]
    spot = np.clip(m.spot_color[surface] * (0.5 + tone), 0.0, 1.0)
    inside = present & (distance < radius)
    ring = present & (np.abs(distance - radius - 0.04) < 0.03)
    color = np.where(inside[:, None], spot, color)
    color = np.where(ring[:, None], 0.06, color)
    return np.clip(color, 0.0, 1.0).astype(np.float32)


def render_view(scene: Scene, room_from_camera: np.ndarray, rays_camera: np.ndarray):
    """Render one camera (rays_camera [H, W, 3] with z = 1, from geometry.image_rays).

    Returns (image float32 [H, W, 3] in [0, 1], z-depth float64 [H, W]).
    """
    h, w, _ = rays_camera.shape
    rays = rays_camera.reshape(-1, 3) @ room_from_camera[:3, :3].T
    origin = room_from_camera[:3, 3]
    t, normal, a, b, surface = cast_rays(scene, origin, rays)
    hit = origin + rays * t[:, None]
    albedo = surface_color(scene.materials, surface, a, b)
    to_light = scene.light - hit
    distance = np.linalg.norm(to_light, axis=-1, keepdims=True)
    lambert = np.clip((normal * to_light).sum(-1, keepdims=True) / distance, 0.0, 1.0)
    falloff = 1.0 / (1.0 + 0.08 * distance**2)
    light = scene.ambient + (1.0 - scene.ambient) * 1.6 * lambert * falloff
    image = np.clip(albedo * light * scene.exposure * scene.tint, 0.0, 1.0)
    return image.reshape(h, w, 3).astype(np.float32), t.reshape(h, w)


# ----------------------------------------------------------------------------------------------------
# Camera paths
# ----------------------------------------------------------------------------------------------------


def _free(scene: Scene, position: np.ndarray, clearance: float = CAMERA_CLEARANCE) -> bool:
    """Whether a camera centre keeps ``clearance`` from the walls and every obstacle."""
    if np.any(np.abs(position) > scene.half_extent - clearance):
        return False
    for box in scene.boxes:
        c, s = np.cos(box[6]), np.sin(box[6])
        local = (position - box[:3]) @ np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
        if np.all(np.abs(local) < box[3:6] + clearance):
            return False
    for cx, cz, radius in scene.pillars:
        if np.hypot(position[0] - cx, position[2] - cz) < radius + clearance:
            return False
    return True


def _forward_vector(yaw: float, pitch: float) -> np.ndarray:
    """Unit viewing direction; yaw about the vertical axis (0 looks along +z), positive pitch looks down."""
    return np.array([np.sin(yaw) * np.cos(pitch), np.sin(pitch), np.cos(yaw) * np.cos(pitch)])


def _path_keyframes(kind: str, scene: Scene, rng: np.random.Generator, u: np.ndarray):
    """Camera centres [n, 3] and viewing directions [n, 3] in the room frame at path parameters u [n] in [0, 1],
    before shake."""
    half = scene.half_extent
    inner = half - CAMERA_CLEARANCE - 0.05
    n = len(u)
    height = rng.uniform(-0.5, 0.3) * half[1]
    pitch0 = rng.uniform(0.0, 0.3)
    if kind == "orbit":
        target = np.array([rng.uniform(-0.3, 0.3) * half[0], rng.uniform(0.0, 0.5) * half[1],
                           rng.uniform(-0.3, 0.3) * half[2]])
        radius = rng.uniform(0.35, 0.8) * inner[[0, 2]]
        start, sweep = rng.uniform(0, 2 * np.pi), rng.choice([-1, 1]) * rng.uniform(0.6, 1.6) * np.pi
        angle = start + sweep * u
        centres = np.stack([target[0] + radius[0] * np.cos(angle), np.full(n, height),
                            target[2] + radius[1] * np.sin(angle)], -1)
        centres[:, [0, 2]] = np.clip(centres[:, [0, 2]], -inner[[0, 2]], inner[[0, 2]])
        directions = target - centres
    elif kind == "pan":
        centre = rng.uniform(-0.5, 0.5, 3) * inner
        centre[1] = height
        yaw0, sweep = rng.uniform(0, 2 * np.pi), rng.choice([-1, 1]) * rng.uniform(0.5, 1.5) * np.pi
        centres = np.tile(centre, (n, 1))
        pitch = pitch0 + 0.1 * np.sin(2 * np.pi * u)
        directions = np.stack([_forward_vector(yaw0 + sweep * x, p) for x, p in zip(u, pitch)])
    elif kind == "forward":
        start = rng.uniform(-0.8, 0.8, 3) * inner
        start[1] = height
        end = -start + rng.uniform(-0.3, 0.3, 3) * inner
        end[1] = height + rng.uniform(-0.2, 0.2) * half[1]
        end = np.clip(end, -inner, inner)
        centres = start + (end - start) * u[:, None]
        heading = end - start
        heading /= np.linalg.norm(heading) + 1e-9
        wobble = 0.25 * np.sin(2 * np.pi * u * rng.uniform(0.5, 1.5) + rng.uniform(0, 6))
        yaw = np.arctan2(heading[0], heading[2]) + wobble
        directions = np.stack([_forward_vector(y, pitch0) for y in yaw])
    elif kind == "walk":
        # A smooth random walk: waypoints joined by a Catmull-Rom spline, looking ahead with some turning.
        waypoints = rng.uniform(-1, 1, (4, 3)) * inner
        waypoints[:, 1] = height + rng.uniform(-0.15, 0.15, 4) * half[1]
        padded = np.concatenate([waypoints[:1], waypoints, waypoints[-1:]])
        x = u * 3
        seg = np.minimum(x.astype(int), 2)
        f = (x - seg)[:, None]
        p0, p1, p2, p3 = (padded[seg + k] for k in range(4))
        centres = 0.5 * ((2 * p1) + (-p0 + p2) * f + (2 * p0 - 5 * p1 + 4 * p2 - p3) * f**2
                         + (-p0 + 3 * p1 - 3 * p2 + p3) * f**3)
        centres = np.clip(centres, -inner, inner)
        look = rng.uniform(-1, 1, 3) * half
        look[1] = rng.uniform(0.0, 0.6) * half[1]
        directions = 0.6 * (look - centres) / np.linalg.norm(look - centres, axis=-1, keepdims=True)
        ahead = np.gradient(centres, axis=0)
        directions += 0.4 * ahead / (np.linalg.norm(ahead, axis=-1, keepdims=True) + 1e-9)
    else:
        raise ValueError(f"unknown camera path {kind!r}; choose one of {PATHS}")
    directions = directions / np.linalg.norm(directions, axis=-1, keepdims=True)
    # Keep the camera from looking straight up or down (look_rotation needs a horizontal component).
    directions[:, 1] = np.clip(directions[:, 1], -0.6, 0.7)
    return centres, directions / np.linalg.norm(directions, axis=-1, keepdims=True)


def camera_path(scene: Scene, n_frames: int, kind: str = "walk", *, shake: float = 0.0, span: float = 1.0,
                seed: int = 0, attempts: int = 50) -> np.ndarray:
    """float64 [n_frames, 4, 4] room-from-camera poses along a path of ``kind`` (see :data:`PATHS`) whose every
    centre is free (:func:`_free`). ``span`` in (0, 1] is the part of the whole path the frames cover (a random
    stretch of it), so fewer frames over a shorter stretch keep neighbours overlapping; ``shake`` adds per-frame
    jitter (metres of position, a fifth of it in radians of viewing direction). Paths that would cross an
    obstacle are redrawn (up to ``attempts`` times)."""
    if kind not in PATHS:
        raise ValueError(f"unknown camera path {kind!r}; choose one of {PATHS}")
    if not 0 < span <= 1:
        raise ValueError(f"span must be in (0, 1] (got {span})")
    rng = np.random.default_rng([scene.seed, seed, PATHS.index(kind)])
    for _ in range(attempts):
        start = rng.uniform(0.0, 1.0 - span)
        centres, directions = _path_keyframes(kind, scene, rng, start + span * np.linspace(0.0, 1.0, n_frames))
        if shake:
            centres = centres + rng.normal(0, shake, centres.shape)
            directions = directions + rng.normal(0, shake / 5, directions.shape)
        if all(_free(scene, c) for c in centres):
            break
    else:
        raise ValueError(f"no free {kind!r} path found in scene {scene.seed} after {attempts} attempts")
    poses = np.tile(np.eye(4), (n_frames, 1, 1))
    for index, (centre, direction) in enumerate(zip(centres, directions)):
        poses[index, :3, :3] = look_rotation(direction)
        poses[index, :3, 3] = centre
    return poses


def scene_intrinsics(size: tuple[int, int], horizontal_fov_degrees: float) -> np.ndarray:
    """float64 [3, 3] square-pixel pinhole with the principal point at the centre (as the model assumes)."""
    width, height = size
    focal = (width / 2) / np.tan(np.radians(horizontal_fov_degrees) / 2)
    return geometry.intrinsic_matrix(focal, focal, width / 2, height / 2)


# ----------------------------------------------------------------------------------------------------
# Sequences
# ----------------------------------------------------------------------------------------------------


def render_sequence(scene: Scene, n_frames: int, size: tuple[int, int], *, path: str = "walk",
                    shake: float = 0.0, span: float = 1.0, fov_degrees: float = 65.0, path_seed: int = 0) -> Sequence:
    """Render ``n_frames`` along a camera path (see :func:`camera_path`) at ``size`` = (width, height) with
    exact ground truth."""
    width, height = int(size[0]), int(size[1])
    intrinsic = scene_intrinsics((width, height), fov_degrees)
    rays_camera = geometry.image_rays(intrinsic, (height, width))
    room_poses = camera_path(scene, n_frames, path, shake=shake, span=span, seed=path_seed)
    world_from_room = np.linalg.inv(room_poses[0])
    images, depths, points, extrinsics = [], [], [], []
    for room_from_camera in room_poses:
        image, depth = render_view(scene, room_from_camera, rays_camera)
        world_from_camera = world_from_room @ room_from_camera
        images.append(np.rint(image * 255.0) / 255.0)
        depths.append(depth)
        points.append((rays_camera * depth[..., None]) @ world_from_camera[:3, :3].T + world_from_camera[:3, 3])
        extrinsics.append(np.linalg.inv(world_from_camera)[:3, :4])
    depths = np.asarray(depths, np.float32)
    return Sequence(
        images=np.asarray(images, np.float32),
        depths=depths,
        world_points=np.asarray(points, np.float32),
        valid=np.isfinite(depths) & (depths > 0),
        extrinsics=np.asarray(extrinsics, np.float32),
        intrinsics=np.tile(intrinsic.astype(np.float32), (n_frames, 1, 1)),
        room_from_camera=room_poses,
        path=path,
        seed=scene.seed,
    )


def random_sequence(seed: int, n_frames: int, size: tuple[int, int], *, span: float | None = None) -> Sequence:
    """A whole random draw from one seed: scene, path kind, shake (on a third of the seeds), field of view and,
    unless given, the span of the path (0.2 to 0.6)."""
    rng = np.random.default_rng([seed, 7])
    scene = random_scene(seed)
    first = int(rng.integers(len(PATHS)))
    shake = float(rng.uniform(0.005, 0.03)) if rng.random() < 1 / 3 else 0.0
    fov = float(rng.uniform(50, 80))
    span = float(rng.uniform(0.2, 0.6)) if span is None else span
    path_seed = int(rng.integers(1 << 30))
    # The drawn kind first; when obstacles leave no room for it, the next kinds in turn (a pan always fits
    # unless the room is full).
    for kind in PATHS[first:] + PATHS[:first]:
        try:
            return render_sequence(scene, n_frames, size, path=kind, shake=shake, span=span, fov_degrees=fov,
                                   path_seed=path_seed)
        except ValueError:
            continue
    raise ValueError(f"scene {seed} leaves no free camera path of any kind")

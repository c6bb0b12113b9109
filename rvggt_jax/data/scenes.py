"""Procedural furnished rooms with exact ground truth, rendered by ray casting in NumPy.

A scene is a box room (random size) holding furniture: boxes turned about the vertical
axis (tables, shelves, cabinets, columns) and spheres. Every surface carries a procedural
texture from one of `TEXTURES` with its own colours and scale, lit by an ambient term and
point lights (Lambertian, no shadows). A camera walks a path chosen from `PATHS`: a loop
around the room walked more than once (revisits), an orbit looking inwards, or a wander
through waypoints that returns to its start. Everything is a deterministic function of
an integer seed, generated when asked for (nothing is stored).

World axes: y points down (as OpenCV's camera), the floor is y = 0 and the ceiling
y = -height. Poses are camera-to-world [4, 4] in OpenCV camera axes (x right, y down,
z forward); depth is z-depth in metres; intrinsics have the principal point at the image
centre (the pose encoding's assumption).
"""

import dataclasses

import cv2
import numpy as np

TEXTURES = ("checker", "stripes", "noise", "bricks", "dots", "marble", "plain_ramp", "grid", "wood")
PATHS = ("loop", "orbit", "wander")
SUPERSAMPLE = 2  # colour is the mean of SUPERSAMPLE^2 rays a pixel (no aliasing on fine textures)


@dataclasses.dataclass(frozen=True)
class Surface:
    """A texture: family index into TEXTURES, two colours float [2, 3], scale (1/m) and phase."""

    family: int
    colours: np.ndarray
    scale: float
    phase: float


@dataclasses.dataclass(frozen=True)
class Scene:
    """Attributes:
    room: float [3] room extent (x width, y height, z depth) in metres; x, z centred on 0.
    boxes: float [B, 7] furniture boxes: centre (3), half sizes (3), yaw (radians).
    spheres: float [S, 4] centre (3), radius.
    surfaces: one Surface per room face (6), then per box, then per sphere.
    lights: float [L, 4] position (3), intensity.
    ambient: float [] ambient light.
    """

    room: np.ndarray
    boxes: np.ndarray
    spheres: np.ndarray
    surfaces: tuple[Surface, ...]
    lights: np.ndarray
    ambient: float


def _surface(rng: np.random.Generator) -> Surface:
    base = rng.uniform(0.1, 0.9, 3)
    other = np.clip(base + rng.normal(0, 0.35, 3), 0.02, 0.98)
    return Surface(
        int(rng.integers(len(TEXTURES))),
        np.stack([base, other]),
        float(rng.uniform(1.0, 8.0)),
        float(rng.uniform(0, 100)),
    )


def make_scene(seed: int) -> Scene:
    """A furnished room from `seed` (deterministic)."""
    rng = np.random.default_rng([seed, 7])
    room = np.array([rng.uniform(3.0, 8.0), rng.uniform(2.4, 3.6), rng.uniform(3.0, 8.0)])
    boxes = []
    for _ in range(int(rng.integers(3, 10))):
        kind = rng.integers(4)
        if kind == 0:  # table / low cabinet
            half = [rng.uniform(0.3, 1.0), rng.uniform(0.2, 0.5), rng.uniform(0.3, 0.8)]
        elif kind == 1:  # shelf / wardrobe: tall
            half = [rng.uniform(0.3, 0.8), rng.uniform(0.8, 1.1), rng.uniform(0.2, 0.4)]
        elif kind == 2:  # column
            half = [rng.uniform(0.15, 0.35), room[1] / 2, rng.uniform(0.15, 0.35)]
        else:  # small box
            half = rng.uniform(0.1, 0.35, 3).tolist()
        half = np.asarray(half)
        # Furniture stands on the floor, mostly along the walls (the middle stays walkable).
        side = rng.integers(4)
        along = rng.uniform(-0.5, 0.5)
        inset = rng.uniform(0.05, 0.3) + max(half[0], half[2])
        x = along * room[0] if side < 2 else (room[0] / 2 - inset) * (1 if side == 2 else -1)
        z = along * room[2] if side >= 2 else (room[2] / 2 - inset) * (1 if side == 0 else -1)
        if rng.uniform() < 0.25:  # some in the middle of the room
            x, z = rng.uniform(-0.2, 0.2) * room[0], rng.uniform(-0.2, 0.2) * room[2]
        boxes.append([x, -half[1], z, *half, rng.uniform(0, np.pi)])
    spheres = []
    for _ in range(int(rng.integers(0, 4))):
        r = rng.uniform(0.15, 0.5)
        spheres.append(
            [rng.uniform(-0.4, 0.4) * room[0], -r - rng.uniform(0, 1.0), rng.uniform(-0.4, 0.4) * room[2], r]
        )
    lights = np.array(
        [
            [
                rng.uniform(-0.4, 0.4) * room[0],
                -room[1] * rng.uniform(0.7, 0.95),
                rng.uniform(-0.4, 0.4) * room[2],
                rng.uniform(0.5, 1.2),
            ]
            for _ in range(int(rng.integers(1, 4)))
        ]
    )
    n_surfaces = 6 + len(boxes) + len(spheres)
    return Scene(
        room=room,
        boxes=np.asarray(boxes, float).reshape(-1, 7),
        spheres=np.asarray(spheres, float).reshape(-1, 4),
        surfaces=tuple(_surface(rng) for _ in range(n_surfaces)),
        lights=lights,
        ambient=float(rng.uniform(0.25, 0.55)),
    )


def look_at(eye: np.ndarray, target: np.ndarray, roll: float = 0.0) -> np.ndarray:
    """[4, 4] camera-to-world (OpenCV axes) at `eye` looking at `target`, world y down."""
    z = target - eye
    z = z / np.linalg.norm(z)
    x = np.cross(np.array([0.0, 1.0, 0.0]), z)  # right = down x forward
    x = x / max(np.linalg.norm(x), 1e-9)
    y = np.cross(z, x)
    c, s = np.cos(roll), np.sin(roll)
    x, y = c * x + s * y, -s * x + c * y
    m = np.eye(4)
    m[:3, :3] = np.stack([x, y, z], axis=1)
    m[:3, 3] = eye
    return m


def camera_path(scene: Scene, n: int, seed: int, kind: str | None = None, laps: float | None = None) -> np.ndarray:
    """[n, 4, 4] camera-to-world poses inside `scene` (deterministic by seed).

    kind: one of PATHS (default: drawn). "loop": an ellipse around the room's middle,
    looking ahead and outwards, walked `laps` times (default 1.5-3, so every part is
    seen again); "orbit": the same ellipse looking at the middle; "wander": a closed
    spline through waypoints, looking along the walk with a slow turn.
    """
    rng = np.random.default_rng([seed, 11])
    kind = kind or PATHS[int(rng.choice(3, p=[0.5, 0.25, 0.25]))]
    laps = float(laps if laps is not None else rng.uniform(1.5, 3.0))
    w, h, d = scene.room
    height = rng.uniform(0.3, 0.6) * h  # eye height above the floor (y = -height)
    rx, rz = rng.uniform(0.12, 0.3) * w, rng.uniform(0.12, 0.3) * d
    s = np.linspace(0.0, 1.0, n, endpoint=False) * laps * 2 * np.pi * rng.choice([-1, 1])
    offset = rng.uniform(0, 2 * np.pi)
    bob = 0.05 * np.sin(s * rng.uniform(2, 5))
    if kind == "wander":
        k = int(rng.integers(4, 7))
        pts = np.stack([rng.uniform(-0.3, 0.3, k) * w, rng.uniform(-0.3, 0.3, k) * d], 1)
        t = (s / (2 * np.pi)) % 1.0 * k
        i = np.floor(t).astype(int)
        f = t - i
        p0, p1, p2, p3 = (pts[(i + j - 1) % k] for j in range(4))
        # Catmull-Rom: a smooth closed walk through the waypoints.
        xz = 0.5 * (
            (2 * p1)
            + (-p0 + p2) * f[:, None]
            + (2 * p0 - 5 * p1 + 4 * p2 - p3) * f[:, None] ** 2
            + (-p0 + 3 * p1 - 3 * p2 + p3) * f[:, None] ** 3
        )
        ahead = np.roll(xz, -1, axis=0) - xz
        ahead[-1] = ahead[-2]
        yaw = np.arctan2(ahead[:, 0], ahead[:, 1]) + 0.6 * np.sin(s * 0.7)
    else:
        xz = np.stack([rx * np.cos(s + offset), rz * np.sin(s + offset)], 1)
        if kind == "orbit":
            yaw = np.arctan2(-xz[:, 0], -xz[:, 1])
        else:
            tangent = np.stack([-rx * np.sin(s + offset), rz * np.cos(s + offset)], 1) * np.sign(s[-1] or 1)
            yaw = np.arctan2(tangent[:, 0], tangent[:, 1]) + rng.uniform(-1.2, 1.2)
    pitch = rng.uniform(-0.25, 0.2) + 0.08 * np.sin(s * 1.3)
    roll = rng.uniform(-0.05, 0.05)
    poses = []
    for j in range(n):
        eye = np.array([xz[j, 0], -height + bob[j], xz[j, 1]])
        forward = np.array([np.sin(yaw[j]) * np.cos(pitch[j]), np.sin(pitch[j]), np.cos(yaw[j]) * np.cos(pitch[j])])
        poses.append(look_at(eye, eye + forward, roll))
    return np.stack(poses)


CLEARANCE = 0.5  # metres between any camera and any piece of furniture


def clear_of(scene: Scene, centres: np.ndarray, clearance: float = CLEARANCE) -> Scene:
    """`scene` without the boxes and spheres that come within `clearance` of any camera
    centre [N, 3]: a walk never passes through furniture or grazes it (a camera a few
    centimetres from a surface sees a blur, and its depth ratios are meaningless)."""

    def box_clear(box):
        c, s = np.cos(box[6]), np.sin(box[6])
        rot = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])  # box -> world, as `_hit_box`
        local = (centres - box[:3]) @ rot
        outside = np.maximum(np.abs(local) - box[3:6], 0.0)
        return np.linalg.norm(outside, axis=-1).min() >= clearance

    keep_box = [box_clear(b) for b in scene.boxes]
    keep_sphere = [np.linalg.norm(centres - sp[:3], axis=-1).min() - sp[3] >= clearance for sp in scene.spheres]
    surfaces = scene.surfaces[:6]
    surfaces += tuple(f for f, k in zip(scene.surfaces[6 : 6 + len(keep_box)], keep_box) if k)
    surfaces += tuple(f for f, k in zip(scene.surfaces[6 + len(keep_box) :], keep_sphere) if k)
    return dataclasses.replace(
        scene,
        boxes=scene.boxes[np.asarray(keep_box, bool)].reshape(-1, 7),
        spheres=scene.spheres[np.asarray(keep_sphere, bool)].reshape(-1, 4),
        surfaces=surfaces,
    )


def intrinsics(size: tuple[int, int], fov_x: float) -> np.ndarray:
    """[3, 3] pinhole K for an image of size (H, W) with horizontal field of view fov_x
    (radians), square pixels, principal point at the centre."""
    h, w = size
    f = (w / 2) / np.tan(fov_x / 2)
    return np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]])


def _rays(k: np.ndarray, c2w: np.ndarray, size: tuple[int, int], supersample: int) -> tuple[np.ndarray, np.ndarray]:
    """World ray directions [H*s, W*s, 3] scaled so camera z = 1 (t = z-depth), and the origin [3]."""
    h, w = size
    step = 1.0 / supersample
    u = (np.arange(w * supersample) + 0.5) * step
    v = (np.arange(h * supersample) + 0.5) * step
    uu, vv = np.meshgrid(u, v)
    cam = np.stack([(uu - k[0, 2]) / k[0, 0], (vv - k[1, 2]) / k[1, 1], np.ones_like(uu)], -1)
    return cam @ c2w[:3, :3].T, c2w[:3, 3]


def _hit_room(o, d, room):
    """Ray exits of the room box: t [N], surface index [N] (0..5), local uv [N, 2], normal [N, 3]."""
    lo = np.array([-room[0] / 2, -room[1], -room[2] / 2])
    hi = np.array([room[0] / 2, 0.0, room[2] / 2])
    with np.errstate(divide="ignore", invalid="ignore"):
        t_axis = np.where(d > 0, (hi - o) / d, (lo - o) / d)
    t_axis = np.where(np.isfinite(t_axis) & (t_axis > 0), t_axis, np.inf)
    axis = np.argmin(t_axis, axis=-1)
    t = np.take_along_axis(t_axis, axis[:, None], 1)[:, 0]
    positive = np.take_along_axis(d, axis[:, None], 1)[:, 0] > 0
    face = axis * 2 + positive
    normal = np.zeros_like(d)
    normal[np.arange(len(d)), axis] = np.where(positive, -1.0, 1.0)
    return t, face, normal


def _hit_box(o, d, box):
    """Entry t of rays into a yawed box (inf on a miss) and its world normal [N, 3]."""
    centre, half, yaw = box[:3], box[3:6], box[6]
    c, s = np.cos(yaw), np.sin(yaw)
    rot = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])  # box -> world
    lo_, do = (o - centre) @ rot, d @ rot
    enter = np.full(len(d), -np.inf)
    leave = np.full(len(d), np.inf)
    axis = np.zeros(len(d), np.int64)
    with np.errstate(divide="ignore", invalid="ignore"):
        for a in range(3):  # slab by slab (column-wise: NumPy's reductions over 3 are slow)
            t1 = (-half[a] - lo_[a]) / do[:, a]
            t2 = (half[a] - lo_[a]) / do[:, a]
            near, far = np.fmin(t1, t2), np.fmax(t1, t2)
            near = np.where(np.isnan(near), -np.inf, near)
            far = np.where(np.isnan(far), np.inf, far)
            better = near > enter
            axis = np.where(better, a, axis)
            enter = np.where(better, near, enter)
            leave = np.minimum(leave, far)
    hit = (enter <= leave) & (enter > 1e-4)
    local_n = np.zeros_like(d)
    rows = np.arange(len(d))
    local_n[rows, axis] = -np.sign(do[rows, axis])
    return np.where(hit, enter, np.inf), local_n @ rot.T


def _hit_sphere(o, d, sphere):
    centre, r = sphere[:3], sphere[3]
    oc = o - centre
    a = np.sum(d * d, -1)
    b = 2 * (d @ oc)
    disc = b * b - 4 * a * (oc @ oc - r * r)
    root = np.sqrt(np.maximum(disc, 0))
    t = (-b - root) / (2 * a)
    return np.where((disc > 0) & (t > 1e-4), t, np.inf)


def _texture(surface: Surface, p: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """Albedo [N, 3] of world points p [N, 3] on a surface with normals [N, 3]."""
    # Surface coordinates: the two world axes most across the normal (box-mapped).
    axis = np.argmax(np.abs(normal), -1)
    uv = np.where(axis[:, None] == 0, p[:, [2, 1]], np.where(axis[:, None] == 1, p[:, [0, 2]], p[:, [0, 1]]))
    u, v = uv[:, 0] * surface.scale + surface.phase, uv[:, 1] * surface.scale
    family = TEXTURES[surface.family]
    if family == "checker":
        m = (np.floor(u) + np.floor(v)) % 2
    elif family == "stripes":
        m = 0.5 + 0.5 * np.sin(2 * np.pi * (u + 0.3 * v))
    elif family == "noise":
        m = _value_noise(u, v, surface.phase)
    elif family == "bricks":
        row = np.floor(v * 2)
        m = ((np.abs((u + 0.5 * (row % 2)) % 1 - 0.5) < 0.46) & ((v * 2) % 1 > 0.08)).astype(float)
    elif family == "dots":
        m = (np.hypot(u % 1 - 0.5, v % 1 - 0.5) < 0.3).astype(float)
    elif family == "marble":
        m = 0.5 + 0.5 * np.sin(3 * u + 6 * _value_noise(u * 0.7, v * 0.7, surface.phase))
    elif family == "grid":
        m = ((u % 1 < 0.12) | (v % 1 < 0.12)).astype(float)
    elif family == "wood":
        m = 0.5 + 0.5 * np.sin(8 * np.hypot(u % 3 - 1.5, 0.2 * v) + 2 * _value_noise(u, v, surface.phase))
    else:  # plain_ramp: a smooth gradient with faint noise
        m = 0.5 + 0.5 * np.sin(0.5 * u) * np.cos(0.4 * v) + 0.1 * _value_noise(4 * u, 4 * v, surface.phase)
    m = np.clip(m, 0, 1)[:, None]
    return surface.colours[0] * (1 - m) + surface.colours[1] * m


def _value_noise(u: np.ndarray, v: np.ndarray, phase: float) -> np.ndarray:
    """Smooth value noise in [0, 1] (two octaves of a hashed lattice)."""
    out = np.zeros_like(u)
    for octave, weight in ((1.0, 0.65), (2.7, 0.35)):
        x, y = u * octave, v * octave
        xi, yi = np.floor(x), np.floor(y)
        fx, fy = x - xi, y - yi
        fx, fy = fx * fx * (3 - 2 * fx), fy * fy * (3 - 2 * fy)

        def h(a, b):
            return (np.sin(a * 127.1 + b * 311.7 + phase * 17.3) * 43758.5453) % 1.0

        top = h(xi, yi) * (1 - fx) + h(xi + 1, yi) * fx
        bottom = h(xi, yi + 1) * (1 - fx) + h(xi + 1, yi + 1) * fx
        out += weight * (top * (1 - fy) + bottom * fy)
    return out


def _cast(scene: Scene, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(z-depth [N], linear colour [N, 3]) of rays d [N, 3] (camera z = 1) from o [3]."""
    t, face, normal = _hit_room(o, d, scene.room)
    surface = face.copy()
    for i, box in enumerate(scene.boxes):
        tb, nb = _hit_box(o, d, box)
        closer = tb < t
        t, surface, normal = (
            np.where(closer, tb, t),
            np.where(closer, 6 + i, surface),
            np.where(closer[:, None], nb, normal),
        )
    for i, sphere in enumerate(scene.spheres):
        ts = _hit_sphere(o, d, sphere)
        closer = ts < t
        n = (o + d * np.where(closer, ts, 0.0)[:, None] - sphere[:3]) / sphere[3]
        t = np.where(closer, ts, t)
        surface = np.where(closer, 6 + len(scene.boxes) + i, surface)
        normal = np.where(closer[:, None], n, normal)
    p = o + d * t[:, None]
    albedo = np.zeros_like(p)
    for i in np.unique(surface):
        sel = surface == i
        albedo[sel] = _texture(scene.surfaces[i], p[sel], normal[sel])
    light = np.full(len(p), scene.ambient)
    for lx, ly, lz, power in scene.lights:
        to = np.array([lx, ly, lz]) - p
        dist = np.linalg.norm(to, axis=-1)
        light += power * np.maximum(np.sum(normal * to, -1) / np.maximum(dist, 1e-6), 0) / (1 + 0.08 * dist * dist)
    return t, albedo * light[:, None]


def render(scene: Scene, c2w: np.ndarray, k: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """(rgb uint8 [H, W, 3], z-depth float32 [H, W]) of `scene` seen from c2w [4, 4] with K [3, 3].

    The depth is exact at each pixel's centre; the colour averages SUPERSAMPLE^2 rays."""
    h, w = size
    d, o = _rays(k, c2w, size, 1)
    depth, _ = _cast(scene, o, d.reshape(-1, 3))
    d, o = _rays(k, c2w, size, SUPERSAMPLE)
    _, colour = _cast(scene, o, d.reshape(-1, 3))
    colour = colour.reshape(h, SUPERSAMPLE, w, SUPERSAMPLE, 3).mean(axis=(1, 3))
    rgb = np.clip(np.power(np.clip(colour, 0, None), 1 / 2.2) * 255 + 0.5, 0, 255).astype(np.uint8)
    return rgb, depth.reshape(h, w).astype(np.float32)


@dataclasses.dataclass(frozen=True)
class Sequence:
    """A rendered camera walk. images uint8 [T, H, W, 3]; depth float32 [T, H, W] z-depth
    (metres); c2w float64 [T, 4, 4] camera-to-world (OpenCV); intrinsics float64 [T, 3, 3]."""

    images: np.ndarray
    depth: np.ndarray
    c2w: np.ndarray
    intrinsics: np.ndarray


def sequence(
    seed: int, frames: int, size: tuple[int, int], path: str | None = None, laps: float | None = None
) -> Sequence:
    """A scene and a camera walk through it, rendered (deterministic by seed). The field
    of view is drawn per sequence (50-85 degrees horizontal)."""
    scene = make_scene(seed)
    poses = camera_path(scene, frames, seed, path, laps)
    scene = clear_of(scene, poses[:, :3, 3])
    rng = np.random.default_rng([seed, 13])
    k = intrinsics(size, np.deg2rad(rng.uniform(50, 85)))
    images, depths = zip(*(render(scene, c2w, k, size) for c2w in poses))
    return Sequence(np.stack(images), np.stack(depths), poses, np.repeat(k[None], frames, 0))


def write_frames(seq: Sequence, folder) -> None:
    """seq.images as folder/frame_XXXXXX.png: a user's folder of frames for `rvggt reconstruct`.
    Only the frames go in the folder (the tool reads every image in it); the ground truth goes
    elsewhere with `save_truth`."""
    from pathlib import Path

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    for i, img in enumerate(seq.images):
        cv2.imwrite(str(folder / f"frame_{i:06d}.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))


def save_truth(seq: Sequence, path) -> None:
    """seq's ground truth as one .npz: depth [S,H,W], c2w [S,4,4], intrinsics [S,3,3]."""
    np.savez(path, depth=seq.depth, c2w=seq.c2w, intrinsics=seq.intrinsics)

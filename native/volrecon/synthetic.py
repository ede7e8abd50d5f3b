"""Analytic scenes with exact masks, shaded textured photos and ground truth; no Blender needed.

Each scene is a signed distance function, ray-cast by sphere tracing in a Warp kernel (one
source for CPU and GPU) and evaluated in numpy for ground-truth occupancy and meshes.

``sphere``: a textured ball. ``torus``: a hole every silhouette shows. ``cup``: an open cup whose
inside no silhouette shows (only stereo can), textured inside. ``relief``: a textured height field
seen by cameras on one side only. Four more concavities no silhouette shows: ``bowl`` (a
hemispherical shell, open on top), ``vase`` (hollow, a narrow neck over a round belly),
``carved_box`` (a box with a relief carved into one side) and ``eyes`` (a ball with two deep
sockets, as Suzanne's eyes).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .device import resolve_device, warp
from .errors import InputError
from .viewset import ViewSet

wp = warp()
wp.set_module_options({"enable_backward": False})

SCENES = ("sphere", "torus", "cup", "relief", "relief_occluded", "bowl", "vase", "carved_box", "eyes")
_KIND = {name: i for i, name in enumerate(SCENES)}
_BOXES = {
    "sphere": ((-0.6, -0.6, -0.6), (0.6, 0.6, 0.6)),
    "torus": ((-0.72, -0.72, -0.3), (0.72, 0.72, 0.3)),
    "cup": ((-0.55, -0.55, -0.45), (0.55, 0.55, 0.45)),
    "relief": ((-0.6, -0.6, -0.35), (0.6, 0.6, 0.3)),
    "relief_occluded": ((-0.6, -0.6, -0.35), (0.6, 0.6, 0.6)),
    "bowl": ((-0.55, -0.55, -0.4), (0.55, 0.55, 0.25)),
    "vase": ((-0.45, -0.45, -0.5), (0.45, 0.45, 0.5)),
    "carved_box": ((-0.5, -0.5, -0.4), (0.5, 0.5, 0.4)),
    "eyes": ((-0.55, -0.55, -0.55), (0.55, 0.55, 0.55)),
}
# Constants of the shapes, shared by the kernel and numpy.
SPHERE_R = 0.5
TORUS_R, TORUS_r = 0.45, 0.18
CUP_R, CUP_WALL, CUP_Z0, CUP_Z1, CUP_FLOOR = 0.45, 0.08, -0.35, 0.35, 0.08
RELIEF_HALF, RELIEF_BOTTOM = 0.5, -0.25
# relief_occluded: a bar floating over the relief, across x, hiding a strip of it from each camera.
BAR_HX, BAR_HY, BAR_HZ, BAR_Z = 0.55, 0.07, 0.05, 0.5
# bowl: a spherical shell about BOWL_C, cut off above BOWL_TOP.
BOWL_CZ, BOWL_R, BOWL_WALL, BOWL_TOP = 0.15, 0.45, 0.07, 0.15
# vase: radius vase_radius(z) from VASE_Z0 to VASE_Z1, walls VASE_WALL thick, a floor as thick.
VASE_Z0, VASE_Z1, VASE_WALL = -0.42, 0.42, 0.05
# carved_box: a box of half-sizes BOX_H; its -y face carved up to CARVE_DEPTH deep.
BOX_HX, BOX_HY, BOX_HZ, CARVE_DEPTH = 0.4, 0.35, 0.3, 0.12
# eyes: a ball with two sockets along +x: cylinders of EYE_R at y = +-EYE_Y, z = EYE_Z, EYE_DEPTH deep.
EYES_R, EYE_R, EYE_Y, EYE_Z, EYE_DEPTH = 0.45, 0.09, 0.17, 0.08, 0.28
# Distance bounds of the shapes whose exact distance is not known (sphere tracing stays safe).
LIPSCHITZ_SAFE = 0.6


# ---------------------------------------------------------------- shapes (Warp)


@wp.func
def capped_cylinder(p: wp.vec3, radius: float, z0: float, z1: float):
    dx = wp.sqrt(p[0] * p[0] + p[1] * p[1]) - radius
    dz = wp.max(z0 - p[2], p[2] - z1)
    ox = wp.max(dx, 0.0)
    oz = wp.max(dz, 0.0)
    return wp.min(wp.max(dx, dz), 0.0) + wp.sqrt(ox * ox + oz * oz)


@wp.func
def relief_height(x: float, y: float):
    return 0.1 * wp.sin(6.0 * x) * wp.cos(5.0 * y) + 0.05 * wp.sin(11.0 * x + 3.0 * y)


@wp.func
def vase_radius(z: float):
    return 0.22 + 0.14 * wp.cos(3.2 * (z + 0.1)) - 0.06 * wp.max(z - 0.2, 0.0) * 5.0


@wp.func
def carve_height(x: float, z: float):
    """How deep the carving goes into the box's -y face at (x, z): 0 to CARVE_DEPTH."""
    if wp.abs(x) >= BOX_HX - 0.08 or wp.abs(z) >= BOX_HZ - 0.08:
        return 0.0
    return CARVE_DEPTH * wp.clamp(0.5 + 0.6 * wp.sin(9.0 * x) * wp.cos(8.0 * z), 0.0, 1.0)


@wp.func
def concave_sdf(kind: int, p: wp.vec3):
    """Distance bounds of bowl (5), vase (6), carved_box (7) and eyes (8)."""
    if kind == 5:
        shell = wp.abs(wp.length(p - wp.vec3(0.0, 0.0, BOWL_CZ)) - (BOWL_R - 0.5 * BOWL_WALL)) - 0.5 * BOWL_WALL
        return wp.max(shell, p[2] - BOWL_TOP)
    if kind == 6:
        f = (wp.sqrt(p[0] * p[0] + p[1] * p[1]) - vase_radius(p[2])) * LIPSCHITZ_SAFE
        wall = wp.abs(f + 0.5 * VASE_WALL * LIPSCHITZ_SAFE) - 0.5 * VASE_WALL * LIPSCHITZ_SAFE
        floor = wp.max(f, wp.abs(p[2] - (VASE_Z0 + 0.5 * VASE_WALL)) - 0.5 * VASE_WALL)
        return wp.max(wp.min(wall, floor), wp.max(VASE_Z0 - p[2], p[2] - VASE_Z1))
    if kind == 7:
        q = wp.vec3(wp.abs(p[0]) - BOX_HX, wp.abs(p[1]) - BOX_HY, wp.abs(p[2]) - BOX_HZ)
        box = wp.length(wp.vec3(wp.max(q[0], 0.0), wp.max(q[1], 0.0), wp.max(q[2], 0.0))) + wp.min(
            wp.max(q[0], wp.max(q[1], q[2])), 0.0)
        keep = (-BOX_HY + carve_height(p[0], p[2]) - p[1]) * LIPSCHITZ_SAFE
        return wp.max(box, keep)
    ball = wp.length(p) - EYES_R
    for side in range(2):
        y = EYE_Y * (2.0 * float(side) - 1.0)
        # a socket: the cylinder along x through (., y, EYE_Z), from EYES_R - EYE_DEPTH outwards
        radial = wp.sqrt((p[1] - y) * (p[1] - y) + (p[2] - EYE_Z) * (p[2] - EYE_Z)) - EYE_R
        along = (EYES_R - EYE_DEPTH) - p[0]
        socket = wp.min(wp.max(radial, along), 0.0) + wp.length(wp.vec2(wp.max(radial, 0.0), wp.max(along, 0.0)))
        ball = wp.max(ball, -socket)
    return ball


@wp.func
def scene_sdf(kind: int, p: wp.vec3):
    if kind >= 5:
        return concave_sdf(kind, p)
    if kind == 0:
        return wp.length(p) - SPHERE_R
    if kind == 1:
        qx = wp.sqrt(p[0] * p[0] + p[1] * p[1]) - TORUS_R
        return wp.sqrt(qx * qx + p[2] * p[2]) - TORUS_r
    if kind == 2:
        outer = capped_cylinder(p, CUP_R, CUP_Z0, CUP_Z1)
        inner = capped_cylinder(p, CUP_R - CUP_WALL, CUP_Z0 + CUP_FLOOR, CUP_Z1 + 1.0)
        return wp.max(outer, -inner)
    # relief: a slab under a height field; 0.6 keeps sphere tracing safe on its slopes
    bx = wp.max(wp.abs(p[0]) - RELIEF_HALF, wp.abs(p[1]) - RELIEF_HALF)
    top = (p[2] - relief_height(p[0], p[1])) * 0.6
    slab = wp.max(wp.max(bx, RELIEF_BOTTOM - p[2]), top)
    if kind == 3:
        return slab
    q = wp.vec3(wp.abs(p[0]) - BAR_HX, wp.abs(p[1]) - BAR_HY, wp.abs(p[2] - BAR_Z) - BAR_HZ)
    outside = wp.length(wp.vec3(wp.max(q[0], 0.0), wp.max(q[1], 0.0), wp.max(q[2], 0.0)))
    bar = outside + wp.min(wp.max(q[0], wp.max(q[1], q[2])), 0.0)
    return wp.min(slab, bar)


@wp.func
def posed_sdf(kind: int, world_to_object: wp.mat44, distance_scale: float, p: wp.vec3):
    return scene_sdf(kind, wp.transform_point(world_to_object, p)) * distance_scale


@wp.func
def albedo(p: wp.vec3):
    # Smooth, non-repeating colour texture so that patches correlate only at the right depth.
    a = wp.sin(17.0 * p[0] + 3.0 * wp.sin(9.0 * p[2])) * wp.sin(15.0 * p[1] + 2.0 * wp.cos(11.0 * p[0]))
    b = wp.sin(23.0 * p[2] + 5.0 * p[1]) * wp.cos(19.0 * p[0] - 7.0 * p[2])
    return wp.vec3(0.55 + 0.35 * a, 0.5 + 0.3 * b, 0.45 + 0.25 * a * b)


@wp.kernel
def raycast_scene(
    kind: int,
    width: int,
    height: int,
    cam_rot: wp.array(dtype=wp.mat33),
    cam_center: wp.array(dtype=wp.vec3),
    k_inv: wp.array(dtype=wp.mat33),
    light: wp.vec3,
    world_to_object: wp.mat44,
    distance_scale: float,
    bound: float,
    masks: wp.array3d(dtype=wp.uint8),
    images: wp.array4d(dtype=wp.float32),
):
    """``world_to_object`` moves the shape (an affine pose's inverse); ``distance_scale`` (the
    pose's least stretch) keeps the object's distance a bound on the world's; every ray starts
    where it enters the ball of radius ``bound`` about the origin, which holds the posed shape."""
    v, t = wp.tid()
    px = t % width
    py = t / width
    d_cam = k_inv[v] * wp.vec3(float(px) + 0.5, float(py) + 0.5, 1.0)
    d = wp.normalize(wp.transpose(cam_rot[v]) * d_cam)
    o = cam_center[v]
    # Start where the ray enters the unit ball that holds every scene.
    b = wp.dot(o, d)
    c = wp.dot(o, o) - bound * bound
    disc = b * b - c
    hit = bool(False)
    pos = o
    if disc > 0.0:
        tt = wp.max(-b - wp.sqrt(disc), 0.0)
        t_end = -b + wp.sqrt(disc)
        for step in range(1000):  # grazing rays over the relief need many short steps
            pos = o + d * tt
            dist = posed_sdf(kind, world_to_object, distance_scale, pos)
            if dist < 1.0e-5:
                hit = True
                break
            tt = tt + dist
            if tt > t_end:
                break
    if not hit:
        masks[v, py, px] = wp.uint8(0)
        for ch in range(3):
            images[v, py, px, ch] = 0.0
        return
    e = 1.0e-4
    w2o = world_to_object
    s = distance_scale
    n = wp.normalize(wp.vec3(
        posed_sdf(kind, w2o, s, pos + wp.vec3(e, 0.0, 0.0)) - posed_sdf(kind, w2o, s, pos - wp.vec3(e, 0.0, 0.0)),
        posed_sdf(kind, w2o, s, pos + wp.vec3(0.0, e, 0.0)) - posed_sdf(kind, w2o, s, pos - wp.vec3(0.0, e, 0.0)),
        posed_sdf(kind, w2o, s, pos + wp.vec3(0.0, 0.0, e)) - posed_sdf(kind, w2o, s, pos - wp.vec3(0.0, 0.0, e))))
    shade = 0.35 + 0.65 * wp.max(wp.dot(n, light), 0.0)
    col = albedo(wp.transform_point(w2o, pos)) * shade  # the texture moves with the shape
    masks[v, py, px] = wp.uint8(255)
    for ch in range(3):
        lin = wp.clamp(col[ch], 0.0, 1.0)
        # sRGB encoding, as photos are stored
        if lin <= 0.0031308:
            images[v, py, px, ch] = 12.92 * lin
        else:
            images[v, py, px, ch] = 1.055 * wp.pow(lin, 1.0 / 2.4) - 0.055


# ---------------------------------------------------------------- shapes (numpy twin)


def _capped_cylinder_np(p, radius, z0, z1):
    dx = np.sqrt(p[..., 0] ** 2 + p[..., 1] ** 2) - radius
    dz = np.maximum(z0 - p[..., 2], p[..., 2] - z1)
    return np.minimum(np.maximum(dx, dz), 0.0) + np.hypot(np.maximum(dx, 0.0), np.maximum(dz, 0.0))


def scene_sdf_np(name: str, p: np.ndarray) -> np.ndarray:
    """Signed distance (negative inside) of scene ``name`` at points ``p`` (..., 3)."""
    p = np.asarray(p, dtype=np.float64)
    if name == "sphere":
        return np.linalg.norm(p, axis=-1) - SPHERE_R
    if name == "torus":
        qx = np.hypot(p[..., 0], p[..., 1]) - TORUS_R
        return np.hypot(qx, p[..., 2]) - TORUS_r
    if name == "cup":
        outer = _capped_cylinder_np(p, CUP_R, CUP_Z0, CUP_Z1)
        inner = _capped_cylinder_np(p, CUP_R - CUP_WALL, CUP_Z0 + CUP_FLOOR, CUP_Z1 + 1.0)
        return np.maximum(outer, -inner)
    if name in ("relief", "relief_occluded"):
        x, y, z = p[..., 0], p[..., 1], p[..., 2]
        h = 0.1 * np.sin(6 * x) * np.cos(5 * y) + 0.05 * np.sin(11 * x + 3 * y)
        bx = np.maximum(np.abs(x) - RELIEF_HALF, np.abs(y) - RELIEF_HALF)
        slab = np.maximum(np.maximum(bx, RELIEF_BOTTOM - z), (z - h) * 0.6)
        if name == "relief":
            return slab
        q = np.stack([np.abs(x) - BAR_HX, np.abs(y) - BAR_HY, np.abs(z - BAR_Z) - BAR_HZ], axis=-1)
        bar = np.linalg.norm(np.maximum(q, 0.0), axis=-1) + np.minimum(q.max(axis=-1), 0.0)
        return np.minimum(slab, bar)
    if name in ("bowl", "vase", "carved_box", "eyes"):
        return _concave_sdf_np(name, p)
    raise InputError(f"unknown synthetic scene {name!r}; choose one of {', '.join(SCENES)}")


def _concave_sdf_np(name: str, p: np.ndarray) -> np.ndarray:
    """Numpy twin of ``concave_sdf``."""
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    if name == "bowl":
        shell = np.abs(np.linalg.norm(p - np.array([0.0, 0.0, BOWL_CZ]), axis=-1) - (BOWL_R - 0.5 * BOWL_WALL)) \
            - 0.5 * BOWL_WALL
        return np.maximum(shell, z - BOWL_TOP)
    if name == "vase":
        radius = 0.22 + 0.14 * np.cos(3.2 * (z + 0.1)) - 0.06 * np.maximum(z - 0.2, 0.0) * 5.0
        f = (np.hypot(x, y) - radius) * LIPSCHITZ_SAFE
        wall = np.abs(f + 0.5 * VASE_WALL * LIPSCHITZ_SAFE) - 0.5 * VASE_WALL * LIPSCHITZ_SAFE
        floor = np.maximum(f, np.abs(z - (VASE_Z0 + 0.5 * VASE_WALL)) - 0.5 * VASE_WALL)
        return np.maximum(np.minimum(wall, floor), np.maximum(VASE_Z0 - z, z - VASE_Z1))
    if name == "carved_box":
        q = np.stack([np.abs(x) - BOX_HX, np.abs(y) - BOX_HY, np.abs(z) - BOX_HZ], axis=-1)
        box = np.linalg.norm(np.maximum(q, 0.0), axis=-1) + np.minimum(q.max(axis=-1), 0.0)
        inside_face = (np.abs(x) < BOX_HX - 0.08) & (np.abs(z) < BOX_HZ - 0.08)
        carve = CARVE_DEPTH * np.clip(0.5 + 0.6 * np.sin(9.0 * x) * np.cos(8.0 * z), 0.0, 1.0) * inside_face
        return np.maximum(box, (-BOX_HY + carve - y) * LIPSCHITZ_SAFE)
    ball = np.linalg.norm(p, axis=-1) - EYES_R
    for side in range(2):
        ey = EYE_Y * (2.0 * side - 1.0)
        radial = np.hypot(y - ey, z - EYE_Z) - EYE_R
        along = (EYES_R - EYE_DEPTH) - x
        socket = np.minimum(np.maximum(radial, along), 0.0) + np.hypot(np.maximum(radial, 0.0), np.maximum(along, 0.0))
        ball = np.maximum(ball, -socket)
    return ball


@dataclass
class AnalyticTruth:
    """Ground truth of an analytic scene: exact occupancy and a fine surface mesh."""

    name: str
    _mesh: tuple | None = field(default=None, repr=False)
    pose: tuple | None = None  # object-to-world, 4x4 as nested tuples (None: identity)

    def _to_object(self, points: np.ndarray) -> np.ndarray:
        if self.pose is None:
            return points
        inverse = np.linalg.inv(np.asarray(self.pose, np.float64))
        return points @ inverse[:3, :3].T + inverse[:3, 3]

    def occupancy(self, grid) -> np.ndarray:
        return scene_sdf_np(self.name, self._to_object(grid.voxel_centers())) < 0

    def mesh(self, resolution: int = 192) -> tuple[np.ndarray, np.ndarray]:
        """(vertices, faces) of the zero level at a fine sampling, outward-facing."""
        if self._mesh is None:
            from skimage.measure import marching_cubes

            lo, hi = (np.array(b) for b in _BOXES[self.name])
            lo, hi = lo - 0.05, hi + 0.05
            step = (hi - lo).max() / resolution
            axes = [np.arange(lo[i], hi[i] + step, step) for i in range(3)]
            pts = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
            sdf = scene_sdf_np(self.name, pts).astype(np.float32)
            verts, faces, _, _ = marching_cubes(sdf, level=0.0, spacing=(step, step, step))
            verts = verts + lo
            if self.pose is not None:
                pose = np.asarray(self.pose, np.float64)
                verts = verts @ pose[:3, :3].T + pose[:3, 3]
            self._mesh = (verts.astype(np.float32), faces[:, ::-1].astype(np.int32))
        return self._mesh


# ---------------------------------------------------------------- cameras


def look_at(center: np.ndarray, target=(0.0, 0.0, 0.0), up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """OpenCV world-to-camera matrix of a camera at ``center`` looking at ``target``."""
    center = np.asarray(center, float)
    z = np.asarray(target, float) - center
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-8:
        x = np.cross(z, (0.0, 1.0, 0.0))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    E = np.eye(4)
    E[:3, :3] = np.stack([x, y, z])
    E[:3, 3] = -E[:3, :3] @ center
    return E


def camera_ring(num_views: int, *, one_side: bool = False, distance: float = 3.0) -> np.ndarray:
    """Camera centres in rings around the origin: all around, or on the upper side only."""
    elevations = np.radians([40.0, 60.0, 75.0] if one_side else [-25.0, 10.0, 40.0, 65.0])
    per_ring = np.full(len(elevations), num_views // len(elevations))
    per_ring[: num_views % len(elevations)] += 1
    centres = []
    for r, (el, count) in enumerate(zip(elevations, per_ring)):
        for a in range(count):
            az = 2 * np.pi * (a + 0.5 * (r % 2)) / max(count, 1)
            centres.append(distance * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)]))
    return np.array(centres)


def make_scene(name: str = "sphere", *, views: int = 36, size: tuple[int, int] = (400, 300),
               device: str = "auto", focal_scale: float = 1.6, pose: np.ndarray | None = None) -> ViewSet:
    """Render an analytic scene into a :class:`ViewSet` with ground truth.

    Parameters
    ----------
    name : {"sphere", "torus", "cup", "relief", "relief_occluded"}
    views : int
        Number of cameras.
    size : (width, height)
        Image size in pixels.
    device : str
        Where to ray-cast ("auto", "cpu", "cuda:N").
    focal_scale : float
        Focal length in units of the image width.
    pose : (4, 4) array, optional
        Object to world: moves, turns and stretches the shape (an affine map that keeps its
        handedness) in front of the same cameras; the box and the truth move with it.
    """
    if name not in _KIND:
        raise InputError(f"unknown synthetic scene {name!r}; choose one of {', '.join(SCENES)}")
    if views < 1:
        raise InputError(f"a scene needs at least one view, got {views}")
    width, height = int(size[0]), int(size[1])
    pose_matrix = np.eye(4) if pose is None else np.asarray(pose, np.float64)
    if pose_matrix.shape != (4, 4) or not np.allclose(pose_matrix[3], (0, 0, 0, 1)) \
            or np.linalg.det(pose_matrix[:3, :3]) <= 0:
        raise InputError("pose must be a 4x4 affine object-to-world matrix with a positive determinant")
    stretch = np.linalg.svd(pose_matrix[:3, :3], compute_uv=False)
    lo, hi = (np.asarray(b, np.float64) for b in _BOXES[name])
    corners = np.array([[(lo, hi)[c >> a & 1][a] for a in range(3)] for c in range(8)])
    corners = corners @ pose_matrix[:3, :3].T + pose_matrix[:3, 3]
    bound = max(1.0, float(np.linalg.norm(corners, axis=1).max()) + 0.05)
    dev = resolve_device(device)
    centres = camera_ring(views, one_side=name.startswith("relief"))
    E = np.stack([look_at(c) for c in centres])
    f = focal_scale * width
    K = np.array([[f, 0, width / 2.0], [0, f, height / 2.0], [0, 0, 1.0]])
    Ks = np.repeat(K[None], views, axis=0)
    masks = wp.empty((views, height, width), dtype=wp.uint8, device=dev.name)
    images = wp.empty((views, height, width, 3), dtype=wp.float32, device=dev.name)
    light = np.array([0.4, -0.5, 0.75])
    light /= np.linalg.norm(light)
    wp.launch(raycast_scene, dim=(views, width * height), device=dev.name,
              inputs=[_KIND[name], width, height,
                      wp.array(E[:, :3, :3].astype(np.float32), dtype=wp.mat33, device=dev.name),
                      wp.array(centres.astype(np.float32), dtype=wp.vec3, device=dev.name),
                      wp.array(np.linalg.inv(Ks).astype(np.float32), dtype=wp.mat33, device=dev.name),
                      wp.vec3(*light.tolist()), wp.mat44(*np.linalg.inv(pose_matrix).astype(np.float32).ravel()),
                      float(stretch.min()), bound, masks, images])
    m = masks.numpy()
    im = images.numpy()
    box = _BOXES[name] if pose is None else (tuple(corners.min(axis=0)), tuple(corners.max(axis=0)))
    truth = AnalyticTruth(name, pose=None if pose is None else tuple(map(tuple, pose_matrix.tolist())))
    return ViewSet(K=Ks, world_to_cam=E, masks=list(m), images=list(im), bbox=box,
                   names=[f"{name}_{i:03d}" for i in range(views)], ground_truth=truth)

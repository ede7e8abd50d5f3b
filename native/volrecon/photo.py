"""Photo-consistency map rho: V -> (0, 1] by multi-view NCC depth voting.

Each view's (strided) pixels cast rays through the first segment of the visual hull along
them; at depths ``depth_step_voxels`` apart, the patch around the pixel is warped
(fronto-parallel) into the view's nearest neighbours and scored by normalised cross-correlation. The local NCC maxima of
every neighbour, summed with a one-sample Parzen window, pick the ray's best depth; the ray
votes that score into the voxel there. rho = exp(-mu * votes): 1 where nobody votes, small
where many views agree on a surface: the scheme of Vogiatzis et al. and Hernandez & Schmitt,
voting per ray instead of per voxel: a voxel
gets a view's vote exactly when it holds that view's best depth.

Two searches give these votes: each ray warping its own patches (``search="rays"``, the GPU's), or
a plane sweep whose rays sit on the patches' sample lattice and share each neighbour's samples
within a tile of rays with one patch plane (``search="sweep"``, the CPU's): see
:func:`sweep_planes`.

Visibility comes from the visual hull: a neighbour is asked about a point only when the point
lies in the first hull segment along the neighbour's own ray (deeper means hidden behind some
other part of the hull).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from .device import Device, host_array_on, launch_chunks, launch_in_turn, launch_slabs, map_on_cores, warp, warp_mat44
from .errors import InputError
from .grid import Grid
from .hull import pixels_per_voxel
from .options import MethodOptions, option
from .resident import upload_views
from .sampling import bilinear
from .viewset import BACKGROUND, ViewSet

LUMA = np.array([0.299, 0.587, 0.114], np.float32)


MAX_NEIGHBOURS = 6  # as kernels.photo.MAX_NEIGHBOURS
PATCH_PLANES = ("fronto", "hull", "best")
SEARCHES = ("auto", "rays", "sweep")
# Rays a side of one sweep task: its 49-sample patches share the samples of a (16 + 6)^2 window.
SWEEP_TILE = 16
# Sweep tasks per launch at most (on a GPU their scratch is one slot each).
SWEEP_BATCH_CPU = 64
# The CPU sweep's launches: about this much work each, a task's work being SWEEP_PLANE_WORK per
# plane it sweeps plus one per plane a ray of it searches (fit to the two passes' CPU times on
# sample:cup at 128^3: one unit is about 0.4 us, a chunk 5 ms; a tile of fronto-parallel patches
# takes 10-20 ms, and its chunk is that one task). Each core takes the next chunk as it frees
# up: in fixed slabs of 16 tasks a core waited on the other, the hull-tilted pass (small tasks,
# one per tile and normal bin) using 1.5 of two cores.
SWEEP_CHUNK_WORK = 12000
SWEEP_PLANE_WORK = 47
SWEEP_BATCH_GPU = 2048  # about 240 MB of scratch
# Planes a sweep task samples together (see kernels.photo.sweep_votes): on the CPU so that a
# neighbour's pixels stay in the core's cache; a GPU's thread one at a time (scratch for 2048 tasks).
SWEEP_PLANE_BATCH_CPU = 4
SWEEP_PLANE_BATCH_GPU = 1


# Rays voted between two looks at the cancel button: on the CPU (two cores) about 0.03 s of work
# with 7x7 patches and four neighbours; on a GPU a few milliseconds.
VOTE_BATCH_CPU = 512
VOTE_BATCH_GPU = 1 << 18


@dataclass(frozen=True)
class PhotoOptions(MethodOptions):
    """Settings of the voting scheme (defaults from the notes: 7x7 patches, 4 neighbours)."""

    method_name: ClassVar[str] = "photo-consistency"

    patch_radius: int = option(3, low=1, help="NCC patch half-width in samples (3: 7x7 patches)")
    # Patch width in voxel footprints: its samples are spaced so that the patch spans about this
    # many voxels (and the photos blurred to that spacing). A 7x7 patch of single pixels is a
    # fraction of a voxel when pixels are finer than voxels; its NCC then peaks over several depths
    # (sample:cup at 64^3 from 1024x768: 17 % of the rays voted with samples 1 pixel apart, 78 %
    # with 3 and 92 % with 5, i.e. patches of 0.6, 1.7 and 2.8 voxels).
    # On the cup at 128^3 and 256^3 (H100), the converged solution's IoU was 0.43 / 0.33 at 2.5,
    # 0.49 / 0.40 at 5 and 0.48 / 0.39 at 8.
    patch_voxels: float = option(5.0, low=0.0, low_open=True, help="NCC patch width in voxel footprints")
    neighbours: int = option(4, low=1, high=MAX_NEIGHBOURS, help="views each view's patches are compared with")
    min_angle_deg: float = option(5.0, low=0.0, high=180.0, help="smallest angle to a neighbour view, degrees")
    max_angle_deg: float = option(45.0, low=0.0, high=180.0, help="largest angle to a neighbour view, degrees")
    ncc_threshold: float = option(0.70710678, low=-1.0, high=1.0,
                                  help="NCC local maxima below this are noise and do not vote")
    min_ref_std: float = option(0.01, low=0.0, help="rays through patches flatter than this grey std do not vote")
    # The notes suggest 0.05 for per-voxel votes; ours weigh each view's ray once per voxel, and on
    # sample:cup (64^3, 1024x768) surface voxels gather 1-5 votes, air 0.07; the relaxed minimum's
    # IoU was 0.47 with mu 2 and 0.52 with mu 4 (patches of 2.5 voxels).
    photo_mu: float = option(4.0, low=0.0, low_open=True, help="rho = exp(-photo_mu * votes)")
    ray_stride: int | None = option(None, kind="int", low=1,
                                    help="pixels between rays (None: the patch's sample step, as the sweep's rays)")
    # The depth search's step along each ray. The patches span patch_voxels voxels and the photos
    # are blurred to their sample spacing, so a neighbour's NCC changes over depths of a voxel or
    # more (its image moves by the depth step times the sine of the angle between the views: a
    # third of a voxel per voxel for neighbours 20 degrees apart), and each maximum's position
    # comes from the parabola through three samples. At steps of 1, 1.5, 2 and 3 voxels:
    # graph cut at 128^3 (36 views of 1024x768, the sweep on two CPU cores), cup IoU 0.9319 /
    # 0.9320 / 0.9317 / 0.9299, carved_box 0.9649 / 0.9641 / 0.9635 / 0.9603; convex on the cup
    # 0.9245 / 0.9283 / 0.9283 at 1, 1.5 and 2; the photo stage in one process 22.4-23.7 /
    # 13.8-16.3 / 13.6-14.5 s. Convex at 256^3 on an H100 (the per-ray search): IoU 0.7286 /
    # 0.7282 / 0.7193, chamfer 2.79 / 2.75 / 2.86 voxels, photo stage 1.55 / 1.22 / 1.20 s.
    depth_step_voxels: float = option(1.5, low=0.0, low_open=True,
                                      help="the depth search's step along each ray, in voxels")
    visibility_slack_voxels: float = option(2.0, low=0.0,
                                            help="how far past a neighbour's first hull segment a point still counts as seen")
    # Votes spread to the voxels within this many voxels (a grey dilation). Off by default: the
    # solver weighs each face by the mean diffusivity of its two voxels, so a one-voxel shell of
    # votes is already cheap from either side, and spreading widens the noise votes as much.
    spread_voxels: int = option(0, low=0, help="votes spread to the voxels this many voxels around")
    # Free space: a ray that votes at depth d saw through the hull voxels before d. The margin
    # keeps the voxels just in front of a vote (depth errors are a voxel or two along the ray:
    # on sample:cup at 64^3, half the votes lie within a voxel of the true first hit, and a fifth
    # more than two voxels behind it, mostly at grazing angles).
    # The patch's plane: fronto-parallel to the reference view (the notes' warp), or tilted to
    # the visual hull's normal where the ray enters it. On sample:sphere at 64^3, fronto-parallel
    # rays 53-72 degrees off the normal voted a median 3.9 voxels too deep along the ray (0.24
    # within 25 degrees): the patch's far side recedes, and the warp's best depth with it. The
    # hull's plane is right where the hull touches the object and wrong inside a concavity (the
    # cup's inner walls take the cap's normal), so "best" scores both and each ray keeps the
    # higher NCC: on sample:cup 192^3 from 300x225 the floor's underside, seen at 65 degrees from
    # below, went from too-deep votes that carved the floor away (graph cut IoU 0.781) to 0.921.
    patch_plane: str = option("best", choices=PATCH_PLANES,
                              help="the NCC patch's plane: fronto-parallel, tilted to the visual hull's normal, "
                                   "or both tried and the better NCC score kept per ray (best)")
    # "best" searches the hull-tilted plane only from the hull's entry to this many voxels past
    # the fronto-parallel vote (the whole segment where that ray did not vote): the receding
    # fronto-parallel patch errs deep, and the tilted one corrects it shallower. On sample:cup at
    # 128^3 (36 views of 1024x768) the tilted pass then searched 41 % of its depths, and the
    # rays' depth error to the true surface stayed: 65.9 % within a voxel against 66.1 % over
    # the whole segment (fronto-parallel alone 52.5 %). Graph cut at 128^3, whole segment
    # against 8 voxels: cup IoU 0.932 / 0.930 (photo stage 30.1 / 20.0 s on two cores), carved_box
    # 0.964 / 0.963 (32.3 / 18.2 s); 4 voxels lost 0.001-0.003 more.
    tilted_window_voxels: float = option(8.0, low=0.0,
                                         help="best: the hull-tilted search ends this many voxels past the "
                                              "fronto-parallel vote (0: the whole hull segment)")
    max_tilt_deg: float = option(70.0, low=0.0, high=89.0,
                                 help="hull patches: the tilt from fronto-parallel at most, degrees")
    free_margin_voxels: float = option(2.0, low=0.0,
                                       help="voxels before a ray's voted depth that still do not count as seen through")
    # Both searches score the same patches with the same maxima and windows. The per-ray search
    # warps 49 samples into each neighbour at each depth of each ray: 6.7e9 samples, 164 s on two
    # CPU cores for sample:cup at 128^3 from 36 views of 1024x768. The sweep puts its rays on the
    # patches' own sample lattice and depths on planes shared by a tile of rays (one plane family
    # per tile: fronto-parallel, or the hull's normal binned), so a sample serves every patch that
    # holds it. Its hull-tilted patches take the binned normal (bins of 1 / patch_voxels in the
    # normal's tangent: a quarter voxel at the patch's edge at most).
    # The fronto-parallel sweep in two passes: every k-th depth step first (as many whole steps
    # as fit in coarse_step_voxels; its maxima refined by their parabolas, as every search's),
    # then every depth step within refine_window_voxels of the best coarse depth; where that
    # window holds no maximum above the threshold, the coarse vote stands. Views whose patch
    # samples lie under COARSE_MIN_PATCH_STEP pixels apart, and rays whose search spans under
    # COARSE_MIN_STEPS coarse steps, take one pass. On sample:cup at 128^3 (36 views of
    # 1024x768, two CPU cores) that pass searched 6.9 M + 1.6 M ray-planes instead of 19.9 M.
    # Graph cut at 128^3, against one pass: cup IoU 0.9331 / 0.9318, carved_box 0.9643 /
    # 0.9641, bowl 0.8853 / 0.8853 and, not tuned on, torus 0.9822 / 0.9821, vase 0.3281 /
    # 0.3283, eyes 0.9671 / 0.9669; convex cup 0.9299 / 0.9286, carved_box 0.9625 / 0.9606,
    # torus 0.9823 / 0.9819 (measured before the two guards; with them graph cut's cup 0.9327,
    # convex's 0.9281 / 0.9286). One pass at the coarse step (4.5 voxels) lost 0.002-0.004 on
    # the cup and carved_box. The per-ray search (a GPU's) searches every depth step.
    coarse_step_voxels: float = option(4.5, low=0.0,
                                       help="sweep: a first pass at the whole depth steps that fit in this many "
                                            "voxels, then every step near its best depth (below two steps: one pass)")
    refine_window_voxels: float = option(3.0, low=0.0, low_open=True,
                                         help="sweep: the second pass searches this many voxels either side of "
                                              "the first pass's depth")
    search: str = option("auto", choices=SEARCHES,
                         help="the depth search: each ray warps its own patches (rays), tiles of rays share "
                              "their samples on depth planes (sweep), or sweep on the CPU and rays on a GPU (auto)")

    @property
    def coarse_steps(self) -> int:
        """The sweep's first pass steps this many depth steps at a time (1: a single pass)."""
        return max(1, int(np.floor(self.coarse_step_voxels / self.depth_step_voxels + 1e-9)))

    def _check(self) -> None:
        if self.search == "sweep" and self.ray_stride is not None:
            raise InputError(f"{self.method_name} option search='sweep' puts its rays a patch step apart: "
                             f"ray_stride must be unset (got {self.ray_stride})")
        if self.max_angle_deg < self.min_angle_deg:
            raise InputError(f"{self.method_name} option max_angle_deg ({self.max_angle_deg}) must not be below "
                             f"min_angle_deg ({self.min_angle_deg})")


@dataclass
class RayPlan:
    """Host description of every ray: per-view pinholes, strides, neighbours, warps."""

    cams: dict  # per-view pinhole and ray fields (host side; the numpy reference reads them)
    strides: np.ndarray  # (V,)
    rays_shape: np.ndarray  # (V, 2) rays_w, rays_h
    segment_offset: np.ndarray  # (V,)
    neighbours: np.ndarray  # (V, MAX_NEIGHBOURS) int32, -1 padded
    pair_a: np.ndarray  # (V, MAX_NEIGHBOURS, 3, 3)
    pair_b: np.ndarray  # (V, MAX_NEIGHBOURS, 3)
    vote_view: np.ndarray  # (R,) rays that vote: their view
    vote_index: np.ndarray  # (R,) and block index in that view
    grey: list[np.ndarray]
    _voting_geometry: dict = field(default_factory=dict, repr=False)

    def voting_geometry(self, grid: Grid):
        """:func:`_ray_geometry` of the voting rays, made once per grid (a sweep's planes and the
        tilted search's ends ask for it: 0.09 s each for the 440 K rays of a 128^3 run)."""
        key = (tuple(grid.shape), grid.grid_to_world.tobytes())
        if key not in self._voting_geometry:
            self._voting_geometry[key] = _ray_geometry(self, grid)(self.vote_view.astype(np.int64),
                                                                   self.vote_index.astype(np.int64))
        return self._voting_geometry[key]


@dataclass
class PhotoMap:
    rho: np.ndarray  # (nx, ny, nz) float32 in (0, 1]
    votes: np.ndarray  # (nx, ny, nz) float32
    best_depth: np.ndarray  # (R,) per voting ray, 0 where it did not vote
    best_score: np.ndarray
    vote_points: np.ndarray  # (R, 3) grid coordinates of each ray's best depth
    stats: dict
    # (nx, ny, nz) float32: the views that saw through each hull voxel (in front of their vote)
    free: np.ndarray | None = None


def search_for(options: PhotoOptions, device: Device) -> str:
    """The depth search a run uses: the option's, or for "auto" the sweep on the CPU (unless a
    ray stride is set) and the per-ray search on a GPU."""
    if options.search != "auto":
        return options.search
    return "rays" if device.is_cuda or options.ray_stride is not None else "sweep"


def grey_images(views: ViewSet) -> list[np.ndarray]:
    if views.images is None:
        raise InputError("photo-consistency needs the views' photos, but the view set has none")
    return map_on_cores(lambda im: np.ascontiguousarray(im @ LUMA, dtype=np.float32), views.images)


def blur_to_spacing(grey: np.ndarray, spacing: int) -> np.ndarray:
    """``grey`` low-passed for samples ``spacing`` pixels apart (unchanged at 1)."""
    if spacing <= 1:
        return grey
    from scipy.ndimage import gaussian_filter

    return gaussian_filter(grey, sigma=0.5 * spacing, mode="nearest").astype(np.float32)


def neighbour_views(views: ViewSet, grid: Grid, *, count: int, min_angle_deg: float, max_angle_deg: float):
    """Per view, up to ``count`` other views whose directions to the box centre are between the
    two angles apart, nearest first; -1 pads."""
    from .kernels.photo import MAX_NEIGHBOURS

    if not 1 <= count <= MAX_NEIGHBOURS:
        raise InputError(f"neighbours must be between 1 and {MAX_NEIGHBOURS}, got {count}")
    centre = grid.grid_to_world[:3, :3] @ (np.array(grid.shape) / 2.0) + grid.grid_to_world[:3, 3]
    dirs = centre - views.camera_centers()
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    angles = np.degrees(np.arccos(np.clip(dirs @ dirs.T, -1.0, 1.0)))
    table = np.full((len(views), MAX_NEIGHBOURS), -1, np.int32)
    for v in range(len(views)):
        ok = np.flatnonzero((angles[v] >= min_angle_deg) & (angles[v] <= max_angle_deg))
        ok = ok[np.argsort(angles[v, ok], kind="stable")][:count]
        table[v, :len(ok)] = ok
    return table


def plan_rays(views: ViewSet, grid: Grid, near_depth: np.ndarray, options: PhotoOptions, *,
              search: str = "rays") -> RayPlan:
    """Every view's rays: for ``search="rays"`` one per stride block; for ``"sweep"`` one per
    node of the patch's sample lattice, only blocks whose centre pixel lies in the image. Both
    space their rays a patch step apart (unless ``ray_stride`` is set): a voxel's footprint at
    the box's nearest point, the spacing the per-ray search had, left voxels further away
    crossed by no ray of a view. A vote weighs one over the rays crossing a voxel, at least
    one, so those holes lowered the votes and the free space: on sample:cup (36 views) the
    per-ray search's free space in the cavity was 0.54 of what rays a pixel apart give, the
    sweep's 0.94, and convex's IoU at 128^3 0.70 against the sweep's 0.92."""
    from .kernels.photo import MAX_NEIGHBOURS

    if float(options.patch_voxels) <= 0:
        raise InputError(f"patch_voxels must be positive, got {options.patch_voxels}")
    grey = grey_images(views)
    patch_steps = np.maximum(1, np.round(
        options.patch_voxels * pixels_per_voxel(views, grid, near_depth) / (2 * options.patch_radius + 1))).astype(np.int32)
    sizes = np.array(views.image_sizes, np.int64)
    strides = patch_steps.copy()
    if search == "sweep":
        rays_shape = (sizes - (strides // 2)[:, None] - 1) // strides[:, None] + 1
    else:
        if options.ray_stride is not None:
            if int(options.ray_stride) < 1:
                raise InputError(f"ray_stride must be at least 1 pixel, got {options.ray_stride}")
            strides = np.full(len(views), int(options.ray_stride), np.int32)
        rays_shape = -(-sizes // strides[:, None])
    grey = map_on_cores(lambda pair: blur_to_spacing(pair[0], int(pair[1])), zip(grey, patch_steps))
    counts = rays_shape.prod(axis=1)
    segment_offset = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
    grey_offset = np.concatenate([[0], np.cumsum(sizes.prod(axis=1))[:-1]]).astype(np.int64)
    neighbours = neighbour_views(views, grid, count=options.neighbours, min_angle_deg=options.min_angle_deg,
                                 max_angle_deg=options.max_angle_deg)
    K, E = views.K, views.world_to_cam
    R, t = E[:, :3, :3], E[:, :3, 3]
    centres = views.camera_centers()
    rays = np.einsum("vji,vjk->vik", R, np.linalg.inv(K))  # R^T K^-1
    pair_a = np.zeros((len(views), MAX_NEIGHBOURS, 3, 3))
    pair_b = np.zeros((len(views), MAX_NEIGHBOURS, 3))
    for v in range(len(views)):
        for s, j in enumerate(neighbours[v]):
            if j >= 0:
                pair_a[v, s] = K[j] @ R[j] @ rays[v]
                pair_b[v, s] = K[j] @ (R[j] @ centres[v] + t[j])
    vote_view, vote_index = [], []
    for v in range(len(views)):
        w, h = sizes[v]
        st = int(strides[v])
        rw, rh = rays_shape[v]
        px = np.minimum(np.arange(rw) * st + st // 2, w - 1)
        py = np.minimum(np.arange(rh) * st + st // 2, h - 1)
        centre_mask = views.masks[v][py[:, None], px[None, :]]
        idx = np.flatnonzero((centre_mask != BACKGROUND).ravel()) if neighbours[v, 0] >= 0 else np.zeros(0, int)
        vote_view.append(np.full(len(idx), v, np.int32))
        vote_index.append(idx.astype(np.int32))
    cams = {
        "centre": centres, "rays": rays, "width": sizes[:, 0], "height": sizes[:, 1], "grey_offset": grey_offset,
        "stride": strides, "rays_w": rays_shape[:, 0], "rays_h": rays_shape[:, 1],
        "segment_offset": segment_offset, "focal": np.sqrt(K[:, 0, 0] * K[:, 1, 1]),
        "patch_step": patch_steps,
    }
    return RayPlan(cams=cams, strides=strides, rays_shape=rays_shape, segment_offset=segment_offset,
                   neighbours=neighbours, pair_a=pair_a, pair_b=pair_b, vote_view=np.concatenate(vote_view),
                   vote_index=np.concatenate(vote_index), grey=grey)


def _device_rays(plan: RayPlan, device: Device):
    """Each view's rays (stride, ray grid, segment offset, patch step) as the kernels read them,
    beside the view set's Camera array."""
    wp = warp()
    from .kernels.photo import RayView

    c = plan.cams
    rays = np.zeros(len(c["stride"]), dtype=np.dtype(RayView.numpy_dtype()))
    for name in ("stride", "rays_w", "rays_h", "segment_offset", "patch_step"):
        rays[name] = c[name]
    return wp.array(rays, dtype=RayView, device=device.name)


# The hull's normal at a ray's entry: the gradient of its occupancy smoothed by this Gaussian.
SLANT_SIGMA_VOXELS = 1.5


def patch_slants(plan: RayPlan, grid: Grid, hull_occupancy: np.ndarray, segment_in: np.ndarray | None,
                 options: PhotoOptions, *, views: ViewSet, device: Device) -> np.ndarray:
    """(R, 2) per voting ray, the patch plane's depth slope per pixel of offset: the plane with
    the hull's normal where the ray enters it (``patch_plane="hull"``), or zeros (fronto-parallel).

    A plane through depth z along the ray r0 with normal n holds the ray of offset (dx, dy),
    r0 + dx rx + dy ry, at depth z / (1 + dx gx + dy gy) with g = (n rx, n ry) / (n r0). The tilt
    is capped at ``max_tilt_deg``: near the silhouette the hull's normal is nearly across the ray.
    ``segment_in``: each block's hull entry depth (the segments' first column); the kernels run
    on ``device`` (:func:`reference_patch_slants` is their numpy twin)."""
    num = len(plan.vote_view)
    if options.patch_plane == "fronto" or num == 0 or segment_in is None:
        return np.zeros((num, 2))
    wp = warp()
    from .kernels import photo as k

    dev = device.name
    occ = np.ascontiguousarray(hull_occupancy, dtype=np.uint8)
    weights = wp.array(_gaussian_weights(SLANT_SIGMA_VOXELS), dtype=wp.float32, device=dev)
    a = wp.empty(occ.shape, dtype=wp.float32, device=dev)
    b = wp.empty(occ.shape, dtype=wp.float32, device=dev)
    cost = len(weights)
    occ_d = wp.array(occ, dtype=wp.uint8, device=dev)
    launch_slabs(k.smooth_along, occ.shape, device, lambda i0: [i0, occ_d, 0, weights, a], cost_per_item=cost)
    launch_slabs(k.smooth_along, occ.shape, device, lambda i0: [i0, a, 1, weights, b], cost_per_item=cost)
    launch_slabs(k.smooth_along, occ.shape, device, lambda i0: [i0, b, 2, weights, a], cost_per_item=cost)
    del b, occ_d
    rv, ri = plan.vote_view.astype(np.int64), plan.vote_index.astype(np.int64)
    z_in = wp.array(np.asarray(segment_in)[plan.segment_offset[rv] + ri].astype(np.float32), dtype=wp.float32,
                    device=dev)
    # World normal of a grid-space gradient: the inverse transpose of grid-to-world's linear part.
    normal_of_gradient = wp.mat33(*np.linalg.inv(grid.grid_to_world[:3, :3]).T.ravel().tolist())
    out = wp.empty(num, dtype=wp.vec2, device=dev)
    args = [upload_views(views, device).cameras, _device_rays(plan, device),
            wp.array(plan.vote_view, dtype=wp.int32, device=dev), wp.array(plan.vote_index, dtype=wp.int32, device=dev)]
    tail = [z_in, a, warp_mat44(np.linalg.inv(grid.grid_to_world)), normal_of_gradient,
            float(np.tan(np.radians(options.max_tilt_deg))), out]
    launch_slabs(k.hull_slants, (num,), device, lambda r0: args + [r0] + tail, cost_per_item=64)
    return out.numpy().astype(np.float64)


def _gaussian_weights(sigma: float) -> np.ndarray:
    """scipy.ndimage.gaussian_filter's taps (truncated at 4 sigma)."""
    radius = int(4.0 * float(sigma) + 0.5)
    x = np.arange(-radius, radius + 1, dtype=np.float64)
    taps = np.exp(-0.5 * x * x / (float(sigma) ** 2))
    return taps / taps.sum()


def reference_patch_slants(plan: RayPlan, grid: Grid, hull_occupancy: np.ndarray, segment_in: np.ndarray | None,
                           options: PhotoOptions) -> np.ndarray:
    """Numpy twin of :func:`patch_slants` (scipy's Gaussian, gradient and trilinear reads)."""
    num = len(plan.vote_view)
    if options.patch_plane == "fronto" or num == 0 or segment_in is None:
        return np.zeros((num, 2))
    from scipy.ndimage import gaussian_filter, map_coordinates

    c = plan.cams
    rv, ri = plan.vote_view.astype(int), plan.vote_index.astype(int)
    _, _, r0, og, dg, _ = _ray_geometry(plan, grid)(rv, ri)
    entry = og + dg * segment_in[plan.segment_offset[rv] + ri][:, None]
    smooth = gaussian_filter(np.asarray(hull_occupancy, np.float32), sigma=SLANT_SIGMA_VOXELS, mode="constant")
    grad_g = np.stack([map_coordinates(np.gradient(smooth, axis=a), (entry - 0.5).T, order=1, mode="nearest")
                       for a in range(3)], axis=1)
    # World normal of a grid-space gradient: the inverse transpose of grid-to-world's linear part.
    normal = -grad_g @ np.linalg.inv(grid.grid_to_world[:3, :3])
    rx, ry = c["rays"][rv][:, :, 0], c["rays"][rv][:, :, 1]
    n_r0 = np.einsum("ri,ri->r", normal, r0)
    ok = (np.linalg.norm(normal, axis=1) > 1e-6) & (n_r0 < -1e-9)  # a normal that faces the view
    safe = np.where(ok, n_r0, -1.0)
    g = np.stack([np.einsum("ri,ri->r", normal, rx) / safe, np.einsum("ri,ri->r", normal, ry) / safe], axis=1)
    g[~ok] = 0.0
    # |g| f is the tangent of the tilt from fronto-parallel (f in pixels).
    limit = np.tan(np.radians(options.max_tilt_deg)) / c["focal"][rv]
    size = np.linalg.norm(g, axis=1)
    return g * np.minimum(1.0, limit / np.maximum(size, 1e-30))[:, None]


@dataclass
class SweepPlanes:
    """Per voting ray (plan order), its plane family and planes in the sweep: the depth at plane
    s is s * dc / mu (mu = m . (u, y, 1) at the ray's pixel), for s in first .. first + count - 1;
    the tile's rays share m and dc. Equivalently the ray searches depths z0 + i dz with a patch
    of slant g, as the per-ray search does (the numpy reference reads it so)."""

    family: np.ndarray  # (R,) int: rays of one view with the same plane family share it
    m: np.ndarray  # (R, 3)
    mu: np.ndarray  # (R,)
    dc: np.ndarray  # (R,) the plane spacing of the ray's task
    first: np.ndarray  # (R,) int
    count: np.ndarray  # (R,) int, 0 where the ray misses the hull
    task: np.ndarray  # (R,) int: the ray's task, numbered in (view, family, tile) order

    def depths(self):
        """(z0, dz, steps, slant) per ray: the per-ray search over the same depths and patches."""
        dz = self.dc / self.mu
        return self.first * dz, dz, self.count, self.m[:, :2] / self.mu[:, None]


def _plane_families(plan: RayPlan, grid: Grid, views: ViewSet, slants: np.ndarray, options: PhotoOptions, *,
                    tilted: bool):
    """(family, m, mu, task, |d|) per voting ray: :func:`sweep_planes`'s plane families and tile
    tasks, which its passes over one patch plane share."""
    c = plan.cams
    rv, ri = plan.vote_view.astype(np.int64), plan.vote_index.astype(np.int64)
    px, py, d, _, _, _ = plan.voting_geometry(grid)
    uv1 = np.stack([px + 0.5, py + 0.5, np.ones(len(rv))], axis=1)
    family = np.zeros(len(rv), np.int64)
    m = np.zeros((len(rv), 3))
    m[:, 2] = 1.0
    if tilted and len(rv):
        g = np.asarray(slants, np.float64)
        own = np.stack([g[:, 0], g[:, 1], 1.0 - g[:, 0] * uv1[:, 0] - g[:, 1] * uv1[:, 1]], axis=1)
        normal = np.einsum("rji,rj->ri", views.K[rv], own)  # K^T m: the normal in the camera's frame
        width = 1.0 / float(options.patch_voxels)
        with np.errstate(divide="ignore", invalid="ignore"):
            key = np.round(normal[:, :2] / normal[:, 2:3] / width)
        binned = np.concatenate([key * width, np.ones((len(rv), 1))], axis=1)
        m_bin = np.einsum("rji,rj->ri", np.linalg.inv(views.K)[rv], binned)  # K^-T n
        ok = (normal[:, 2] > 1e-9) & np.all(np.isfinite(key), axis=1) & (np.einsum("ri,ri->r", m_bin, uv1) > 1e-9)
        m = np.where(ok[:, None], m_bin, own)
        # A normal that cannot be binned keeps its own plane, as a family of one.
        kk = np.where(ok[:, None], key, 0).astype(np.int64)
        span = int(np.abs(kk).max(initial=0)) + 1
        family = np.where(ok, (kk[:, 0] + span) * (2 * span + 1) + kk[:, 1] + span,
                          (2 * span + 1) ** 2 + np.arange(len(rv)))
    mu = np.einsum("ri,ri->r", m, uv1)
    bx, by = ri % c["rays_w"][rv], ri // c["rays_w"][rv]
    # One integer per (view, family, tile row, tile column), in that order: np.unique over rows
    # of a 4-column array sorts far slower than over one column.
    digits = [rv, family, by // SWEEP_TILE, bx // SWEEP_TILE]
    task_key = np.zeros(len(rv), np.int64)
    for digit in digits:
        task_key = task_key * (int(digit.max(initial=0)) + 1) + digit
    _, task = np.unique(task_key, return_inverse=True)
    task = task.ravel()
    return family, m, mu, task, np.linalg.norm(d, axis=1)


def sweep_planes(plan: RayPlan, grid: Grid, views: ViewSet, segments: np.ndarray, slants: np.ndarray,
                 options: PhotoOptions, *, tilted: bool, depth_end: np.ndarray | None = None,
                 depth_begin: np.ndarray | None = None, step_factor: int = 1, split_planes: int = 0,
                 families: tuple | None = None) -> SweepPlanes:
    """The sweep's planes for every voting ray of a plan made with ``search="sweep"``.

    Fronto-parallel (``tilted=False``): m = (0, 0, 1), planes of constant depth. Tilted: the
    patch plane of ``slants`` (``patch_slants``), its normal in the camera's frame binned by its
    tangent (bins of 1 / patch_voxels: the depth at a patch's edge within a quarter voxel of the
    ray's own plane). The spacing dc of a tile's planes steps no ray of it more than
    ``depth_step_voxels`` voxels.
    ``depth_end`` (per voting ray, optional): no plane deeper than it (:func:`tilted_depth_end`);
    ``depth_begin``: none shallower. ``step_factor``: planes that many depth steps apart (the
    coarse pass of ``coarse_steps``). ``split_planes`` > 0: a tile's rays whose first planes lie
    that many planes apart or more go to tasks of their own (short searches at scattered depths
    then share a task's samples with the rays at their depth); their planes stay the tile's.
    ``families``: :func:`_plane_families` of this patch plane, made once for the passes over it
    (0.2-0.3 s for the 440 K rays of a 128^3 run); None makes them."""
    if families is None:
        families = _plane_families(plan, grid, views, slants, options, tilted=tilted)
    family, m, mu, task, ray_length = families
    rv, ri = plan.vote_view.astype(np.int64), plan.vote_index.astype(np.int64)
    step_factor = np.broadcast_to(np.asarray(step_factor, np.int64), (len(rv),))
    limit = float(options.depth_step_voxels) * step_factor * grid.voxel_size * mu / ray_length
    dc = np.full(task.max(initial=-1) + 1, np.inf)
    np.minimum.at(dc, task, limit)
    dc = dc[task]
    seg = segments[plan.segment_offset[rv] + ri]
    end = seg[:, 1] if depth_end is None else np.minimum(seg[:, 1], depth_end)
    begin = seg[:, 0] if depth_begin is None else np.maximum(seg[:, 0], depth_begin)
    # A coarse pass starts a plane before the hull's entry, so that a maximum at the entry (where
    # the hull touches the object) is one: it needs a lower score on the plane before it.
    begin = np.where((step_factor > 1) & np.isfinite(begin), begin - dc / mu, begin)
    hit = begin < end
    first = np.floor(np.where(hit, begin, 0.0) * mu / dc).astype(np.int64)
    count = np.where(hit, np.ceil(np.where(hit, end, 0.0) * mu / dc).astype(np.int64) - first, 0)
    if split_planes > 0 and len(rv):
        part = np.where(hit, first // int(split_planes), 0)
        part -= part.min()
        _, task = np.unique(task * (int(part.max()) + 1) + part, return_inverse=True)
        task = task.ravel()
    return SweepPlanes(family=family, m=m, mu=mu, dc=dc, first=first, count=np.maximum(count, 0), task=task)


# The refining pass's tasks: a tile's rays whose windows start this many planes apart or more
# split (sample:cup at 128^3: that pass took 1.5-1.6 s unsplit, 0.9-1.0 s split so).
REFINE_SPLIT_PLANES = 8


# Views whose patch samples lie closer than this many pixels are searched in one pass: their
# photos are blurred less (to half the spacing), and their NCC peaks along the depth narrower than
# a coarse step. On sample:cup at 24^3 from 80x60 (samples 1-2 pixels apart) a coarse pass of 4
# to 6 voxels lost 5-20 % of the votes; at 128^3 from 1024x768 (3 pixels) 0.3 %.
COARSE_MIN_PATCH_STEP = 3


def coarse_factors(plan: RayPlan, options: PhotoOptions, *, tilted: bool = False) -> np.ndarray:
    """Per voting ray, the depth steps its sweep's first pass takes at a time (1: one pass).
    The hull-tilted pass of "best" is one pass: its searches end a window past the
    fronto-parallel vote, most shorter than COARSE_MIN_STEPS coarse steps, and on sample:cup at
    128^3 two passes over it took as long as one."""
    steps = np.asarray(plan.cams["patch_step"])[plan.vote_view.astype(np.int64)]
    factor = 1 if tilted else int(options.coarse_steps)
    return np.where(steps >= COARSE_MIN_PATCH_STEP, factor, 1).astype(np.int64)


# A ray whose search spans fewer coarse steps than this is searched at every depth step alone
# (a coarse maximum needs a plane either side; near the silhouettes the hull's chords are short).
# On sample:cup at 40^3 from 200x150 (5-voxel patches, depth steps of a voxel, coarse steps of
# four) the two passes' rays that voted were 95.9 / 97.2 / 98.8 % of one pass's with 4 / 6 / 8,
# and 93.7 / 96.5 / 99.2 % of those voted within a voxel of one pass's depth.
COARSE_MIN_STEPS = 8


def short_searches(plan: RayPlan, grid: Grid, segments: np.ndarray, options: PhotoOptions, factor: np.ndarray,
                   depth_end: np.ndarray | None) -> np.ndarray:
    """Per voting ray, whether its search is too short for a coarse pass (COARSE_MIN_STEPS)."""
    rv, ri = plan.vote_view.astype(np.int64), plan.vote_index.astype(np.int64)
    seg = segments[plan.segment_offset[rv] + ri]
    end = seg[:, 1] if depth_end is None else np.minimum(seg[:, 1], depth_end)
    coarse_depth = factor * float(options.depth_step_voxels) * plan.voting_geometry(grid)[5]
    return (factor > 1) & (end - seg[:, 0] < COARSE_MIN_STEPS * coarse_depth)


def coarse_pass_end(short: np.ndarray, depth_end: np.ndarray | None) -> np.ndarray:
    """Per voting ray, where the coarse pass ends: ``depth_end`` (or the segment's end), and
    before it starts (no coarse search) for the ``short`` ones."""
    return np.where(short, -np.inf, np.inf if depth_end is None else depth_end)


def refining_pass_bounds(plan: RayPlan, grid: Grid, coarse_depth: np.ndarray, short: np.ndarray,
                         depth_end: np.ndarray | None, options: PhotoOptions):
    """(begin, end) per voting ray of the refining pass: ``refine_window_voxels`` voxels along
    the ray either side of the coarse pass's depth ``coarse_depth`` (0 where it did not vote:
    an empty window), no deeper than ``depth_end``; the ``short`` rays' whole search."""
    step_z = plan.voting_geometry(grid)[5]
    coarse_depth = np.asarray(coarse_depth, np.float64)
    half = float(options.refine_window_voxels) * step_z
    voted = coarse_depth > 0
    begin = np.where(short, -np.inf, np.where(voted, coarse_depth - half, np.inf))
    end = np.where(short, np.inf, np.where(voted, coarse_depth + half, -np.inf))
    return begin, end if depth_end is None else np.minimum(depth_end, end)


def sweep_search(plan: RayPlan, grid: Grid, views: ViewSet, segments: np.ndarray, slants: np.ndarray,
                 options: PhotoOptions, device: Device, kernel_args: dict, outs, *, tilted: bool,
                 depth_end: np.ndarray | None = None, check_cancel=None) -> None:
    """One patch plane's sweep of every voting ray into ``outs``, in one pass or (``coarse_steps``
    > 1) a coarse pass and a refining one."""
    factor = coarse_factors(plan, options, tilted=tilted)
    if factor.max(initial=1) <= 1:
        planes = sweep_planes(plan, grid, views, segments, slants, options, tilted=tilted, depth_end=depth_end)
        sweep_votes(plan, planes, device, kernel_args, outs, check_cancel=check_cancel)
        return
    families = _plane_families(plan, grid, views, slants, options, tilted=tilted)
    short = short_searches(plan, grid, segments, options, factor, depth_end)
    coarse = sweep_planes(plan, grid, views, segments, slants, options, tilted=tilted,
                          depth_end=coarse_pass_end(short, depth_end), step_factor=factor, families=families)
    sweep_votes(plan, coarse, device, kernel_args, outs, check_cancel=check_cancel)
    coarse_votes = [a.numpy().copy() for a in outs]
    begin, end = refining_pass_bounds(plan, grid, np.where(factor > 1, coarse_votes[0], 0.0), short, depth_end,
                                      options)
    fine = sweep_planes(plan, grid, views, segments, slants, options, tilted=tilted, depth_end=end,
                        depth_begin=begin, split_planes=REFINE_SPLIT_PLANES, families=families)
    sweep_votes(plan, fine, device, kernel_args, outs, check_cancel=check_cancel)
    # The rays searched in one pass keep its votes; where a window's maximum sits on its edge (none
    # above the threshold inside), the coarse vote stands.
    kept = (factor <= 1) | ((outs[3].numpy() <= 0) & (coarse_votes[3] > 0))
    if np.any(kept):
        for out, earlier in zip(outs, coarse_votes):
            values = out.numpy()  # on the CPU the array itself, on a GPU a copy
            values[kept] = earlier[kept]
            if device.is_cuda:
                out.assign(values)


def tilted_depth_end(plan: RayPlan, grid: Grid, fronto_depth: np.ndarray, options: PhotoOptions) -> np.ndarray | None:
    """Per voting ray, the depth the hull-tilted search of ``patch_plane="best"`` ends at: its
    fronto-parallel vote ``fronto_depth`` plus ``tilted_window_voxels`` voxels along the ray (inf
    where it did not vote); None for the whole segment."""
    if options.tilted_window_voxels <= 0:
        return None
    step_z = plan.voting_geometry(grid)[5]
    fronto_depth = np.asarray(fronto_depth, np.float64)
    return np.where(fronto_depth > 0, fronto_depth + float(options.tilted_window_voxels) * step_z, np.inf)


def sweep_votes(plan: RayPlan, planes: SweepPlanes, device: Device, kernel_args: dict, outs, *, check_cancel=None):
    """The sweep kernel over every task of ``planes``, in batches (one scratch slot per task of a
    batch), votes into ``outs`` (depth, score, point, weight per voting ray)."""
    wp = warp()
    from .kernels import photo as k

    num = len(planes.task)
    if num == 0:
        return
    dev = device.name
    rv, ri = plan.vote_view.astype(np.int64), plan.vote_index.astype(np.int64)
    rays_w = plan.cams["rays_w"][rv]
    order = np.argsort(planes.task, kind="stable")
    tasks = np.unique(planes.task)
    starts = np.searchsorted(planes.task[order], tasks)
    counts = np.diff(np.append(starts, num))
    head = order[starts]
    radius = int(kernel_args["radius"])
    tile_x, tile_y = (ri[head] % rays_w[head]) // SWEEP_TILE, (ri[head] // rays_w[head]) // SWEEP_TILE
    task_origin = np.stack([tile_x * SWEEP_TILE - radius, tile_y * SWEEP_TILE - radius], axis=1)
    task_plane = np.concatenate([planes.m[head], planes.dc[head, None]], axis=1)
    if device.is_cuda:
        # Tasks in a fixed shuffled order: a GPU batch then holds tasks of every view and plane family.
        run_order = np.random.default_rng(0).permutation(len(tasks))
    else:
        # A tile's tasks (its plane families) one after another, tile after tile: they read the
        # same part of each neighbour's photo, which then stays in the core's cache.
        run_order = np.lexsort((planes.family[head], tile_x, tile_y, rv[head]))
    as_i32 = lambda a, t=wp.int32: wp.array(np.ascontiguousarray(a, np.int32), dtype=t, device=dev)
    task_arrays = [as_i32(rv[head][run_order]), as_i32(task_origin[run_order], wp.vec2i),
                   wp.array(task_plane[run_order].astype(np.float32), dtype=wp.vec4, device=dev),
                   as_i32(np.stack([starts, counts], axis=1)[run_order], wp.vec2i)]
    ray_arrays = [as_i32(np.stack([ri % rays_w, ri // rays_w], axis=1)[order], wp.vec2i),
                  as_i32(np.stack([planes.first, planes.count], axis=1)[order], wp.vec2i), as_i32(order)]
    batch = SWEEP_BATCH_GPU if device.is_cuda else SWEEP_BATCH_CPU
    plane_batch = SWEEP_PLANE_BATCH_GPU if device.is_cuda else SWEEP_PLANE_BATCH_CPU
    slots = batch if device.is_cuda else 1
    window = SWEEP_TILE + 2 * radius
    cells, max_rays = window * window, SWEEP_TILE * SWEEP_TILE

    def scratch(_worker):
        """One worker's scratch: on a GPU a slot per task of a launch; on the CPU one, its
        launch's tasks running one after another (and the slot staying in the core's cache)."""
        return ([wp.empty(slots * cells, dtype=t, device=dev) for t in (wp.float32, wp.int32, wp.int32)]
                + [wp.empty(slots * k.MAX_NEIGHBOURS * plane_batch * cells, dtype=wp.float32, device=dev),
                   wp.empty(slots * k.MAX_NEIGHBOURS * cells, dtype=wp.vec4, device=dev),
                   wp.empty(slots * window * SWEEP_TILE, dtype=wp.vec4, device=dev),
                   wp.empty(slots * k.MAX_NEIGHBOURS * max_rays, dtype=wp.vec4, device=dev),
                   wp.empty(slots * max_rays, dtype=wp.vec2, device=dev),
                   wp.empty(slots * max_rays * k.MAX_NEIGHBOURS, dtype=wp.vec2, device=dev),
                   wp.empty(slots * max_rays, dtype=k.vec6, device=dev),
                   wp.empty(slots * max_rays, dtype=wp.vec3, device=dev)])

    a = kernel_args
    fixed = ([a["cams"], a["rays"]] + task_arrays + ray_arrays
             + [a["neighbours"], a["pair_a"], a["pair_b"], a["grey"], a["segments"], a["w2g"], a["voxel_size"],
                radius, window, max_rays, slots, plane_batch, a["min_ref_std"], a["ncc_threshold"],
                a["visibility_slack"]])
    launch_chunks(k.sweep_votes, _task_chunks(planes, order, starts, run_order, batch, device), device,
                  lambda worker: fixed + scratch(worker) + list(outs), check_cancel=check_cancel)


def _task_chunks(planes: SweepPlanes, order, starts, run_order, batch: int, device: Device):
    """The sweep's launches, as (first task, tasks) in the order ``run_order``: on a GPU
    ``batch`` tasks each; on the CPU about SWEEP_CHUNK_WORK of work each (at most ``batch``
    tasks), a task's work counted as SWEEP_PLANE_WORK says."""
    num = len(run_order)
    if device.is_cuda:
        return [(b0, min(batch, num - b0)) for b0 in range(0, num, batch)]
    first, last = planes.first[order], planes.first[order] + planes.count[order]
    live = planes.count[order] > 0
    lo = np.minimum.reduceat(np.where(live, first, np.iinfo(np.int64).max), starts)
    hi = np.maximum.reduceat(np.where(live, last, -1), starts)
    work = (SWEEP_PLANE_WORK * np.maximum(hi - lo, 0) + np.add.reduceat(planes.count[order], starts))[run_order]
    # Greedy cuts of the running total at multiples of the chunk's work, no chunk over ``batch``.
    cut = np.searchsorted(np.cumsum(work), np.arange(SWEEP_CHUNK_WORK, work.sum(), SWEEP_CHUNK_WORK), side="right")
    bounds = np.unique(np.concatenate([[0], cut, [num]]))
    chunks = []
    for b0, b1 in zip(bounds[:-1], bounds[1:]):
        chunks += [(c0, min(batch, b1 - c0)) for c0 in range(b0, b1, batch)]
    return chunks


def ray_segments(plan: RayPlan, grid: Grid, occ_d, cams, rays, device: Device):
    """Device (z_in, z_out) of the first hull segment for every block of every view."""
    wp = warp()
    from .kernels import photo as k

    dev = device.name
    per_view = plan.rays_shape.prod(axis=1)
    seg_view = np.repeat(np.arange(len(per_view), dtype=np.int32), per_view)
    seg_index = np.concatenate([np.arange(n, dtype=np.int32) for n in per_view])
    segments = wp.empty(len(seg_view), dtype=wp.vec2, device=dev)
    args = [cams, rays, wp.array(seg_view, dtype=wp.int32, device=dev), wp.array(seg_index, dtype=wp.int32, device=dev)]
    tail = [occ_d, warp_mat44(np.linalg.inv(grid.grid_to_world)), wp.vec3i(*grid.shape), float(grid.voxel_size),
            segments]
    launch_slabs(k.first_segments, (len(seg_view),), device, lambda r0: args + [r0] + tail)
    return segments


def photo_consistency(views: ViewSet, grid: Grid, hull_occupancy: np.ndarray, device: Device,
                      near_depth: np.ndarray, *, options: PhotoOptions = PhotoOptions(),
                      check_cancel=None) -> PhotoMap:
    """The photo-consistency map of ``views`` on ``grid``, inside ``hull_occupancy``.

    Parameters
    ----------
    hull_occupancy : (nx, ny, nz) bool
        The visual hull: rays sample only its first segment; visibility comes from it too.
    near_depth : (V,) array
        Nearest depth of the grid per view (sets the default ray stride).
    options : PhotoOptions
    check_cancel : callable, optional
        Called between batches of rays (a tenth of a second or so of work each); it raises to
        stop the run.

    Returns
    -------
    PhotoMap
    """
    wp = warp()
    from .kernels import photo as k

    occ = np.ascontiguousarray(hull_occupancy, dtype=np.uint8)
    if occ.shape != tuple(grid.shape):
        raise InputError(f"hull occupancy has shape {occ.shape}, the grid {tuple(grid.shape)}")
    search = search_for(options, device)
    plan = plan_rays(views, grid, near_depth, options, search=search)
    dev = device.name
    cams, rays = upload_views(views, device).cameras, _device_rays(plan, device)
    occ_d = wp.array(occ, dtype=wp.uint8, device=dev)
    w2g = warp_mat44(np.linalg.inv(grid.grid_to_world))
    dims = wp.vec3i(*grid.shape)
    check = check_cancel if check_cancel is not None else (lambda: None)
    check()
    segments = ray_segments(plan, grid, occ_d, cams, rays, device)
    check()
    # On the CPU the kernels read the joined photos where numpy put them (a second copy of 108 MB
    # took 0.07 s for 36 views of 1024x768).
    grey_d = host_array_on(np.concatenate([g.ravel() for g in plan.grey]), device, wp.float32)
    num_rays = len(plan.vote_view)
    # The segments come back to the host for the sweep's planes and for tilted patches' entries.
    segments_h = segments.numpy() if options.patch_plane != "fronto" or search == "sweep" else None
    entry = segments_h[:, 0] if options.patch_plane != "fronto" else None
    outs = [wp.zeros(num_rays, dtype=t, device=dev) for t in (wp.float32, wp.float32, wp.vec3, wp.float32)]
    votes = wp.zeros(grid.num_voxels, dtype=wp.int64, device=dev)
    if num_rays:
        args = [cams, rays, wp.array(plan.vote_view, dtype=wp.int32, device=dev),
                wp.array(plan.vote_index, dtype=wp.int32, device=dev)]
        tail = [wp.array(plan.neighbours, dtype=wp.int32, device=dev),
                wp.array(plan.pair_a.astype(np.float32), dtype=wp.mat33, device=dev),
                wp.array(plan.pair_b.astype(np.float32), dtype=wp.vec3, device=dev),
                grey_d, segments, w2g, dims, float(grid.voxel_size), float(options.depth_step_voxels),
                int(options.patch_radius),
                float(options.min_ref_std), float(options.ncc_threshold),
                float(options.visibility_slack_voxels * grid.voxel_size)]

        sweep_args = dict(cams=cams, rays=rays, neighbours=tail[0], pair_a=tail[1], pair_b=tail[2], grey=grey_d,
                          segments=segments, w2g=w2g, voxel_size=float(grid.voxel_size),
                          radius=int(options.patch_radius), min_ref_std=float(options.min_ref_std),
                          ncc_threshold=float(options.ncc_threshold), visibility_slack=tail[-1])

        def vote(slants, into, tilted, prior=None):
            """One plane's search; ``prior``: the fronto-parallel pass's depths, where the
            tilted search of "best" ends (tilted_window_voxels past them)."""
            window = float(options.tilted_window_voxels) if prior is not None else 0.0
            if search == "sweep":
                depth_end = tilted_depth_end(plan, grid, prior.numpy(), options) if window > 0 else None
                sweep_search(plan, grid, views, segments_h, slants, options, device, sweep_args, into, tilted=tilted,
                             depth_end=depth_end, check_cancel=check_cancel)
                return
            slants_d = wp.array(slants.astype(np.float32), dtype=wp.vec2, device=dev)
            prior_d = prior if window > 0 else wp.zeros(1, dtype=wp.float32, device=dev)
            launch_slabs(k.vote_rays, (num_rays,), device,
                         lambda r0: args + [r0] + tail + [slants_d, prior_d, window] + into,
                         check_cancel=check_cancel, batch_rows=VOTE_BATCH_GPU if device.is_cuda else VOTE_BATCH_CPU)

        planes = {"fronto": (None,), "hull": (entry,), "best": (None, entry)}[options.patch_plane]
        vote(patch_slants(plan, grid, occ, planes[0], options, views=views, device=device), outs, planes[0] is not None)
        if len(planes) > 1:
            # A second plane per ray: the ray keeps whichever found the higher NCC score.
            other = [wp.zeros_like(a) for a in outs]
            slants = patch_slants(plan, grid, occ, planes[1], options, views=views, device=device)
            check()
            vote(slants, other, True, prior=outs[0])
            wp.launch(k.keep_better_vote, dim=num_rays, device=dev, inputs=other + outs)
        # Launches one after another: atomics on CPU are only safe on one thread.
        launch_in_turn(k.scatter_votes, num_rays, device, lambda r0: [r0, outs[2], outs[3], wp.vec3i(*grid.shape), votes],
                       batch=VOTE_BATCH_GPU if device.is_cuda else 4 * VOTE_BATCH_CPU, check_cancel=check_cancel)
    free = wp.zeros(grid.num_voxels, dtype=wp.int64, device=dev)
    if num_rays:
        launch_in_turn(k.march_free_space, num_rays, device,
                       lambda r0: [r0, cams, rays, args[2], args[3], outs[0], occ_d, w2g, dims, float(grid.voxel_size),
                                   float(options.free_margin_voxels), free],
                       batch=VOTE_BATCH_GPU if device.is_cuda else 4 * VOTE_BATCH_CPU, check_cancel=check_cancel)
    check()
    votes_h, free_h = (_fixed_grid(a, grid, device) for a in (votes, free))
    rho = rho_from_votes(votes_h, mu=options.photo_mu, spread_voxels=options.spread_voxels)
    best_depth, best_score = outs[0].numpy(), outs[1].numpy()
    voted = np.count_nonzero(outs[3].numpy() > 0)
    stats = {
        "rays": int(num_rays),
        "rays_voted": int(voted),
        "ray_strides": plan.strides.tolist(),
        "search": search,
        "coarse_steps": options.coarse_steps if search == "sweep" else 1,
        "neighbours_mean": float((plan.neighbours >= 0).sum(axis=1).mean()),
        "voxels_voted": int(np.count_nonzero(votes_h)),
        "rho_min": float(rho.min()),
    }
    return PhotoMap(rho=rho, votes=votes_h, best_depth=best_depth, best_score=best_score,
                    vote_points=outs[2].numpy(), stats=stats, free=free_h)


def free_space_cost(free: np.ndarray, hull_occupancy: np.ndarray, *, weight: float, skin_voxels: float,
                    device: Device | None = None) -> np.ndarray:
    """The regional cost of filling each voxel: ``weight`` * (hull faces / hull voxels) per view
    that saw through it, zero within ``skin_voxels`` of the hull's boundary (rays that graze the
    hull vote a few voxels too deep, and would peel its skin off) and off the hull.

    The hull's area per voxel makes the cost a pressure against the surface term whatever the
    resolution, as the graph cut's balloon is. ``device``: where the skin is measured
    (:func:`deeper_than`)."""
    hull, free = _free_in_hull(free, hull_occupancy)
    deep = deeper_than(hull, skin_voxels, device=device)
    return np.where(deep, float(weight) * hull_area_per_voxel(hull) * free, 0.0)


def seen_through_voxels(free: np.ndarray, hull_occupancy: np.ndarray, *, min_views: float,
                        skin_voxels: float, device: Device | None = None) -> np.ndarray:
    """Hull voxels that at least ``min_views`` views saw through (:attr:`PhotoMap.free`), none
    within ``skin_voxels`` of the hull's boundary (0: the skin too); ``device`` as in
    :func:`deeper_than`."""
    # Compared only, so in the photo stage's float32: a float64 copy was 0.4 GB at 368^3.
    hull, free = _free_in_hull(free, hull_occupancy, np.float32)
    return hull & (free >= float(min_views)) & deeper_than(hull, skin_voxels, device=device)


def _free_in_hull(free, hull_occupancy, dtype=np.float64):
    hull = np.asarray(hull_occupancy, bool)
    free = np.asarray(free, dtype)
    if free.shape != hull.shape:
        raise InputError(f"free space has shape {free.shape}, the hull {hull.shape}")
    return hull, free


def deeper_than(hull: np.ndarray, skin_voxels: float, *, device: Device | None = None) -> np.ndarray:
    """Hull voxels more than ``skin_voxels`` (Euclidean, in voxels) from the nearest non-hull
    voxel of the grid (voxels past the grid do not count).

    ``device``: where the distances are measured, exactly, up to the skin's reach (Warp kernels,
    three separable passes); None: scipy's whole distance transform, the plain reference (6 s of
    a Space Carving run's host time at 368^3, where the kernels take milliseconds on a GPU)."""
    hull = np.asarray(hull, bool)
    if skin_voxels <= 0:
        return hull
    if device is None:
        from scipy.ndimage import distance_transform_edt

        return distance_transform_edt(hull) > float(skin_voxels)
    return _deeper_than_on(hull, float(skin_voxels), device)


def _deeper_than_on(hull: np.ndarray, skin_voxels: float, device: Device) -> np.ndarray:
    """:func:`deeper_than` on ``device``. The squared distance to the nearest non-hull voxel is
    measured where that voxel is at most ``reach = floor(skin_voxels)`` away along each axis (so
    every one within ``reach`` Euclidean); past that it reads larger than 3 reach^2: exact for the
    threshold. Only the answer, a byte a voxel, comes back (not the int32 distances)."""
    wp = warp()
    from .kernels import photo as k

    dev = device.name
    shape = hull.shape
    reach = int(np.floor(skin_voxels))
    hull_d = wp.array(np.ascontiguousarray(hull).view(np.uint8), dtype=wp.uint8, device=dev)
    a = wp.empty(shape, dtype=wp.int32, device=dev)
    b = wp.empty(shape, dtype=wp.int32, device=dev)
    launch_slabs(k.skin_first_pass, shape, device, lambda i0: [i0, hull_d, reach, a], cost_per_item=2 * reach + 1)
    launch_slabs(k.skin_next_pass, shape, device, lambda i0: [i0, a, 1, reach, b], cost_per_item=2 * reach + 1)
    launch_slabs(k.skin_next_pass, shape, device, lambda i0: [i0, b, 2, reach, a], cost_per_item=2 * reach + 1)
    # An integer squared distance d exceeds skin^2 exactly when it exceeds floor(skin^2).
    limit = int(np.floor(skin_voxels * skin_voxels))
    launch_slabs(k.skin_beyond, shape, device, lambda i0: [i0, a, limit, hull_d])
    return hull_d.numpy().view(bool)


TIE_NUDGE = 1e-6  # coarse voxels


def pooled_photo(votes: np.ndarray, free: np.ndarray, fine: Grid, coarse: Grid, *,
                 device: Device | None = None) -> tuple[np.ndarray, np.ndarray]:
    """A photo map's votes and free space (:class:`PhotoMap`) read on a coarser grid of the same
    box and orientation: each fine voxel goes to the coarse voxel holding its centre (those past
    the coarse grid to its edge voxel). Votes are summed and scaled by the voxels' area ratio (a
    view's rays through a coarse voxel are that many more, each weighing that much less), so a
    coarse voxel still takes about one vote per view that voted in it; free space, the views
    that saw through a voxel, is averaged.

    ``device``: where the pooling runs (a kernel; a GPU's host spent 0.5 s of a convex 256^3 run
    in numpy's); None: numpy, the plain reference.

    Returns
    -------
    (votes, free) : two float32 arrays of ``coarse.shape``
    """
    votes = np.asarray(votes, np.float32)
    free = np.asarray(free, np.float32)
    if votes.shape != tuple(fine.shape) or free.shape != tuple(fine.shape):
        raise InputError(f"votes {votes.shape} and free space {free.shape} must have the fine grid's shape "
                         f"{tuple(fine.shape)}")
    # Both grids share the box's axes, so the map from fine voxel centres to coarse grid
    # coordinates is affine along each axis on its own: pool one axis after another.
    fine_to_coarse = np.linalg.inv(coarse.grid_to_world) @ fine.grid_to_world
    if not np.allclose(fine_to_coarse[:3, :3], np.diag(np.diag(fine_to_coarse[:3, :3])), atol=1e-9):
        raise InputError("pooled_photo needs two grids with the same axes")
    runs = [_coarse_runs(fine_to_coarse, axis, int(fine.shape[axis]), int(coarse.shape[axis])) for axis in range(3)]
    area = np.float32((float(fine.voxel_size) / float(coarse.voxel_size)) ** 2)
    if device is not None:
        return _pooled_on(votes, free, runs, area, device)
    counts = np.ones((1, 1, 1), np.float32)  # fine voxels per coarse voxel: a product of the axes' runs
    for axis, (first, count) in enumerate(runs):
        shape = [1, 1, 1]
        shape[axis] = len(count)
        counts = counts * count.astype(np.float32).reshape(shape)
        filled = np.flatnonzero(count)
        pooled = [np.add.reduceat(a, first[filled], axis=axis) for a in (votes, free)]
        # Coarse voxels no fine centre falls in (none when coarse voxels are larger) stay empty.
        index = [slice(None)] * 3
        index[axis] = filled
        full = []
        for src in pooled:
            dst = np.zeros(src.shape[:axis] + (len(count),) + src.shape[axis + 1:], np.float32)
            dst[tuple(index)] = src
            full.append(dst)
        votes, free = full
    return votes * area, np.where(counts > 0, free / np.maximum(counts, 1.0), 0.0).astype(np.float32)


def _coarse_runs(fine_to_coarse: np.ndarray, axis: int, n_fine: int, n_coarse: int) -> tuple[np.ndarray, np.ndarray]:
    """Per coarse voxel along ``axis``: its first fine voxel and how many fine centres it holds
    (the fine voxels go to the coarse voxels in order)."""
    at = np.arange(n_fine) + 0.5
    # A fine centre on a coarse voxel's face (grids whose sizes round apart by a fine voxel
    # put every other one there) goes to the upper voxel, whatever the rounding says.
    cell = np.floor(fine_to_coarse[axis, axis] * at + fine_to_coarse[axis, 3] + TIE_NUDGE).astype(np.int64)
    cell = np.clip(cell, 0, n_coarse - 1)
    count = np.bincount(cell, minlength=n_coarse).astype(np.int32)
    first = (np.cumsum(count) - count).astype(np.int32)
    return first, count


def _pooled_on(votes: np.ndarray, free: np.ndarray, runs, area: np.float32, device: Device):
    wp = warp()
    from .kernels import photo as k

    dev = device.name
    shape = tuple(len(count) for _, count in runs)
    tables = [host_array_on(np.ascontiguousarray(a, np.int32), device, wp.int32) for run in runs for a in run]
    fine = [host_array_on(np.ascontiguousarray(a, np.float32), device, wp.float32) for a in (votes, free)]
    out = [wp.empty(shape, dtype=wp.float32, device=dev) for _ in range(2)]
    launch_slabs(k.pool_to_coarse, shape, device, lambda i0: [i0] + fine + tables + [float(area)] + out,
                 cost_per_item=8)
    return out[0].numpy(), out[1].numpy()


def hull_area_per_voxel(hull_occupancy: np.ndarray) -> float:
    """Voxel faces on the hull's boundary per hull voxel: about 6 / (the hull's thickness in voxels)."""
    hull = np.asarray(hull_occupancy, bool)
    faces = sum(int(np.count_nonzero(np.diff(hull, axis=a, prepend=False, append=False))) for a in range(3))
    return faces / max(int(hull.sum()), 1)


def _fixed_grid(fixed, grid: Grid, device: Device) -> np.ndarray:
    """A device fixed-point sum per voxel as a float32 grid on the host."""
    wp = warp()
    from .kernels import common

    out = wp.empty(grid.num_voxels, dtype=wp.float32, device=device.name)
    wp.launch(common.fixed_to_float, dim=grid.num_voxels, device=device.name, inputs=[fixed, out])
    return out.numpy().reshape(grid.shape)


# rho stays in (0, 1]: with mu 4, the rim of sample:cup at 128^3 gathered enough votes for
# exp(-mu * votes) to underflow to 0 in float32; a voxel whose neighbours and itself all have
# rho = 0 has no diffusivity to average with, and the SOR update (1 - omega) u clips it to 0.
RHO_FLOOR = 1e-6


def rho_from_votes(votes: np.ndarray, *, mu: float, spread_voxels: int) -> np.ndarray:
    """rho = exp(-mu * votes), at least RHO_FLOOR; votes first spread by a grey dilation of
    ``spread_voxels``."""
    if spread_voxels > 0:
        from scipy.ndimage import maximum_filter

        votes = maximum_filter(votes, size=2 * int(spread_voxels) + 1, mode="constant", cval=0.0)
    return np.maximum(np.exp(-mu * votes), RHO_FLOOR).astype(np.float32)


# ---------------------------------------------------------------- plain reference


def _box_spans_np(origin_g: np.ndarray, dir_g: np.ndarray, shape) -> tuple[np.ndarray, np.ndarray]:
    """Numpy twin of ``box_entry_exit`` for many grid-coordinate rays: (z0, z1), z0 >= z1 if none."""
    dims = np.array(shape, np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        ta = (0.0 - origin_g) / dir_g
        tb = (dims - origin_g) / dir_g
    lo = np.where(np.abs(dir_g) < 1e-12, np.where((origin_g < 0) | (origin_g > dims), np.inf, -np.inf),
                  np.minimum(ta, tb))
    hi = np.where(np.abs(dir_g) < 1e-12, np.where((origin_g < 0) | (origin_g > dims), -np.inf, np.inf),
                  np.maximum(ta, tb))
    return np.maximum(lo.max(axis=1), 1e-6), hi.min(axis=1)


def _first_segments_np(occ: np.ndarray, origin_g: np.ndarray, dir_g: np.ndarray, step_z: np.ndarray):
    """Numpy twin of ``first_segment`` for many rays (grid-coordinate origins and directions)."""
    z0, z1 = _box_spans_np(origin_g, dir_g, occ.shape)
    n = len(z0)
    z_in = np.zeros(n)
    z_out = np.zeros(n)
    state = np.zeros(n, int)  # 0 before, 1 inside, 2 done
    steps = np.where(z0 < z1, np.ceil((z1 - z0) / step_z), 0).astype(int)
    for s in range(int(steps.max(initial=0))):
        live = (s < steps) & (state < 2)
        if not live.any():
            break
        z = z0 + (s + 0.5) * step_z
        g = np.floor(origin_g + dir_g * z[:, None]).astype(int)
        inside = np.all((g >= 0) & (g < np.array(occ.shape)), axis=1)
        gi = np.where(inside[:, None], g, 0)
        o = inside & (occ[gi[:, 0], gi[:, 1], gi[:, 2]] != 0)
        enter = live & (state == 0) & o
        z_in[enter] = z[enter] - 0.5 * step_z[enter]
        leave = live & (state == 1) & ~o
        z_out[leave] = z[leave] - 0.5 * step_z[leave]
        state[enter] = 1
        state[leave] = 2
    still = state == 1
    z_out[still] = z1[still]
    return z_in, z_out


def _ray_geometry(plan: RayPlan, grid: Grid):
    """(px, py, world direction per unit depth, grid origin, grid direction, depth step) of rays."""
    c = plan.cams
    w2g = np.linalg.inv(grid.grid_to_world)

    def rays_of(view, index):
        st, rw = c["stride"][view], c["rays_w"][view]
        px = np.minimum((index % rw) * st + st // 2, c["width"][view] - 1)
        py = np.minimum((index // rw) * st + st // 2, c["height"][view] - 1)
        d = np.einsum("rij,rj->ri", c["rays"][view], np.stack([px + 0.5, py + 0.5, np.ones(len(px))], 1))
        origin_g = c["centre"][view] @ w2g[:3, :3].T + w2g[:3, 3]
        dir_g = d @ w2g[:3, :3].T
        return px, py, d, origin_g, dir_g, grid.voxel_size / np.linalg.norm(d, axis=1)

    return rays_of


def reference_segments(plan: RayPlan, grid: Grid, occupancy: np.ndarray):
    """Numpy twin of ``first_segments``: (z_in, z_out) of every block of every view."""
    per_view = plan.rays_shape.prod(axis=1)
    all_v = np.repeat(np.arange(len(per_view)), per_view)
    all_i = np.concatenate([np.arange(n) for n in per_view])
    _, _, _, og, dg, sz = _ray_geometry(plan, grid)(all_v, all_i)
    return _first_segments_np(np.asarray(occupancy, np.uint8), og, dg, sz)


def reference_votes(views: ViewSet, grid: Grid, hull_occupancy: np.ndarray, near_depth: np.ndarray,
                    *, options: PhotoOptions = PhotoOptions(), search: str = "rays"):
    """Numpy twin of the segment and vote kernels (small sizes) for the per-ray search or the
    sweep: per voting ray, the best depth and score, and the votes grid."""
    plan = plan_rays(views, grid, near_depth, options, search=search)
    c = plan.cams
    occ = np.asarray(hull_occupancy, np.uint8)
    rays_of = _ray_geometry(plan, grid)
    seg_in, seg_out = reference_segments(plan, grid, occ)
    rv, ri = plan.vote_view.astype(int), plan.vote_index.astype(int)
    px, py, d, og, dg, voxel_z = rays_of(rv, ri)
    step_z = float(options.depth_step_voxels) * voxel_z

    def best_of(slants, tilted, depth_end=None):
        """(score, sample, refined sample, first depth, depth step) per ray under one patch
        plane, searched no deeper than ``depth_end`` per ray (optional)."""
        if search == "sweep":
            def swept(**window):
                planes = sweep_planes(plan, grid, views, np.stack([seg_in, seg_out], axis=1), slants, options,
                                      tilted=tilted, **window)
                z0, dz, steps, slant = planes.depths()
                return _reference_best_samples(plan, grid, seg_in, seg_out, slant, options,
                                               depths=(z0, dz, steps)) + (z0, dz)

            factor = coarse_factors(plan, options, tilted=tilted)
            if factor.max(initial=1) <= 1:
                return swept(depth_end=depth_end)
            # As sweep_search: a coarse pass, a refining one near its depths, the coarse vote
            # where the refining one found none.
            segs = np.stack([seg_in, seg_out], axis=1)
            short = short_searches(plan, grid, segs, options, factor, depth_end)
            coarse = swept(depth_end=coarse_pass_end(short, depth_end), step_factor=factor)
            voted = coarse[1] >= 0
            begin, end = refining_pass_bounds(plan, grid, np.where(voted & (factor > 1),
                                                                   coarse[3] + coarse[2] * coarse[4], 0.0),
                                              short, depth_end, options)
            fine = swept(depth_end=end, depth_begin=begin)
            kept = (factor <= 1) | ((fine[1] < 0) & voted)
            return tuple(np.where(kept, c, f) for c, f in zip(coarse, fine))
        z_in = seg_in[plan.segment_offset[rv] + ri]
        return _reference_best_samples(plan, grid, seg_in, seg_out, slants, options, depth_end=depth_end) + (
            z_in, step_z)

    first_tilted = options.patch_plane == "hull"
    best, best_s, best_at, z0, dz = best_of(
        reference_patch_slants(plan, grid, occ, seg_in if first_tilted else None, options), first_tilted)
    if options.patch_plane == "best":
        # As the kernels: the second plane's sample replaces the first's where its score is higher.
        fronto_depth = np.where(best_s >= 0, z0 + best_at * dz, 0.0)
        other, other_s, other_at, z0_o, dz_o = best_of(reference_patch_slants(plan, grid, occ, seg_in, options), True,
                                                       tilted_depth_end(plan, grid, fronto_depth, options))
        better = other > best
        best, best_s = np.where(better, other, best), np.where(better, other_s, best_s)
        best_at = np.where(better, other_at, best_at)
        z0, dz = np.where(better, z0_o, z0), np.where(better, dz_o, dz)
    voted = best_s >= 0
    best_depth = np.where(voted, z0 + best_at * dz, 0.0)
    best_score = np.where(voted, best, 0.0)
    per_voxel = c["focal"][rv] * grid.voxel_size / (np.where(voted, best_depth, 1.0) * c["stride"][rv])
    weight = np.where(voted, best_score / np.maximum(per_voxel ** 2, 1.0), 0.0)
    return best_depth, best_score, splat_trilinear(og + dg * best_depth[:, None], weight, grid.shape)


def _reference_best_samples(plan: RayPlan, grid: Grid, seg_in, seg_out, slants, options: PhotoOptions,
                            depths=None, depth_end=None):
    """Per voting ray, the vote kernel's best Parzen score, its sample index (-1: no vote) and
    the refined sample (the Parzen-weighted mean of the maxima's parabola peaks there).
    ``depths``: (first depth, depth step, steps) per ray instead of ``depth_step_voxels`` steps
    from the hull's entry (the sweep's planes); ``depth_end``: per ray, the search's end where
    the segment's would be deeper."""
    c = plan.cams
    rays_of = _ray_geometry(plan, grid)
    rv, ri = plan.vote_view.astype(int), plan.vote_index.astype(int)
    n_r = len(rv)
    px, py, d, og, dg, voxel_z = rays_of(rv, ri)
    step_z = float(options.depth_step_voxels) * voxel_z
    z_in = seg_in[plan.segment_offset[rv] + ri]
    z_out = seg_out[plan.segment_offset[rv] + ri]
    if depth_end is not None:
        z_out = np.minimum(z_out, depth_end)
    if depths is not None:
        z_in, step_z, steps = (np.asarray(a) for a in depths)
        z_out = np.where(steps > 0, np.inf, -np.inf)
    r = options.patch_radius
    offs = np.arange(-r, r + 1)
    dxx, dyy = np.meshgrid(offs, offs)
    dxx = dxx.ravel()[None, :] * c["patch_step"][rv][:, None]  # (rays, patch) pixel offsets
    dyy = dyy.ravel()[None, :] * c["patch_step"][rv][:, None]
    ref = np.stack([plan.grey[v][np.clip(py[k] + dyy[k], 0, c["height"][v] - 1),
                                 np.clip(px[k] + dxx[k], 0, c["width"][v] - 1)] for k, v in enumerate(rv)]) \
        if n_r else np.zeros((0, dxx.shape[1]))
    ref = ref.astype(np.float64)
    ref_mean = ref.mean(axis=1)
    ref_var = (ref * ref).mean(axis=1) - ref_mean ** 2
    active = (z_in < z_out) & (ref_var >= options.min_ref_std ** 2)
    if depths is None:
        steps = np.ceil((z_out - z_in) / step_z)
    steps = np.where(active, steps, 0).astype(int)
    nbs = plan.neighbours[rv]
    num_nb = (nbs >= 0).sum(axis=1)
    prev2 = np.full((n_r, nbs.shape[1]), -1.0)
    prev1 = np.full((n_r, nbs.shape[1]), -1.0)
    acc = np.zeros((n_r, 3))
    at = np.zeros((n_r, 3))  # the Parzen sums' weighted maxima positions
    best = np.zeros(n_r)
    best_s = np.full(n_r, -1)
    best_at = np.zeros(n_r)
    uv1 = np.stack([px + 0.5, py + 0.5, np.ones(n_r)], 1)
    for s in range(int(steps.max(initial=0)) + 2):
        z = z_in + s * step_z
        for slot in range(nbs.shape[1]):
            cval = np.full(n_r, -1.0)
            todo = np.flatnonzero(active & (s < steps) & (slot < num_nb))
            for view_j in np.unique(nbs[todo, slot]):
                sel = todo[nbs[todo, slot] == view_j]
                a = plan.pair_a[rv[sel], slot]
                b = plan.pair_b[rv[sel], slot]
                q0 = np.einsum("rij,rj->ri", a, uv1[sel])
                centre = b + q0 * z[sel, None]
                cu, cy = centre[:, 0] / centre[:, 2], centre[:, 1] / centre[:, 2]
                w, h = c["width"][view_j], c["height"][view_j]
                st = c["stride"][view_j]
                inside = (centre[:, 2] > 1e-9) & (cu >= 0) & (cy >= 0) & (cu < w) & (cy < h)
                bx = np.minimum(np.clip(cu, 0, w - 1).astype(int) // st, c["rays_w"][view_j] - 1)
                by = np.minimum(np.clip(cy, 0, h - 1).astype(int) // st, c["rays_h"][view_j] - 1)
                exit_z = seg_out[plan.segment_offset[view_j] + by * c["rays_w"][view_j] + bx]
                ok = inside & (centre[:, 2] <= exit_z + options.visibility_slack_voxels * grid.voxel_size)
                z_k = z[sel, None] / (1.0 + dxx[sel] * slants[sel, 0:1] + dyy[sel] * slants[sel, 1:2])
                q = (b[:, None, :] + (q0[:, None, :] + a[:, None, :, 0] * dxx[sel, :, None]
                                      + a[:, None, :, 1] * dyy[sel, :, None]) * z_k[:, :, None])
                front = np.all(q[..., 2] > 1e-9, axis=1)
                safe = np.where(q[..., 2] > 1e-9, q[..., 2], 1.0)
                smp = bilinear(plan.grey[view_j], (q[..., 0] / safe - 0.5).ravel(),
                               (q[..., 1] / safe - 0.5).ravel()).reshape(q.shape[:2]).astype(np.float64)
                mean = smp.mean(axis=1)
                var = (smp * smp).mean(axis=1) - mean ** 2
                ncc = ((ref[sel] * smp).mean(axis=1) - ref_mean[sel] * mean) / np.sqrt(
                    np.maximum(ref_var[sel] * var, 1e-30))
                good = ok & front & (var >= 1e-8)
                cval[sel[good]] = ncc[good]
            m = prev1[:, slot]
            peak = (m > options.ncc_threshold) & (m > prev2[:, slot]) & (m >= cval)
            where = (s - 1) + _peak_offset(prev2[peak, slot], m[peak], cval[peak])
            for k, weight in enumerate((0.60653066, 1.0, 0.60653066)):
                acc[peak, k] += weight * m[peak]
                at[peak, k] += weight * m[peak] * where
            prev2[:, slot] = prev1[:, slot]
            prev1[:, slot] = cval
        if s >= 2:
            better = acc[:, 0] > best
            best[better] = acc[better, 0]
            best_s[better] = s - 2
            best_at[better] = at[better, 0] / acc[better, 0]
        acc = np.concatenate([acc[:, 1:], np.zeros((n_r, 1))], axis=1)
        at = np.concatenate([at[:, 1:], np.zeros((n_r, 1))], axis=1)
    return best, best_s, best_at


def _peak_offset(before, peak, after):
    """Numpy twin of the kernels' ``peak_offset``: where the parabola through three scores peaks,
    in samples from the middle one (0 where a side has no score)."""
    curve = before - 2.0 * peak + after
    ok = (before != -1.0) & (after != -1.0) & (curve < 0)
    return np.where(ok, np.clip(0.5 * (before - after) / np.where(ok, curve, -1.0), -0.5, 0.5), 0.0)


def reference_free_space(views: ViewSet, grid: Grid, hull_occupancy: np.ndarray, near_depth: np.ndarray,
                         best_depth: np.ndarray, *, options: PhotoOptions = PhotoOptions(),
                         search: str = "rays") -> np.ndarray:
    """Numpy twin of ``march_free_space``: per hull voxel, the views that saw through it, from
    each voting ray's best depth (as :func:`photo_consistency` returns them, with ``search``)."""
    plan = plan_rays(views, grid, near_depth, options, search=search)
    c = plan.cams
    occ = np.asarray(hull_occupancy, bool)
    rv, ri = plan.vote_view.astype(int), plan.vote_index.astype(int)
    z_best = np.asarray(best_depth, np.float64)
    keep = z_best > 0
    rv, ri, z_best = rv[keep], ri[keep], z_best[keep]
    _, _, _, og, dg, step_z = _ray_geometry(plan, grid)(rv, ri)
    z0, z1 = _box_spans_np(og, dg, grid.shape)
    z_end = np.minimum(z_best - options.free_margin_voxels * step_z, z1)
    per_voxel = c["focal"][rv] * grid.voxel_size / (z_best * c["stride"][rv])
    weight = 0.5 / np.maximum(per_voxel ** 2, 1.0)
    steps = np.where(z0 < z_end, np.ceil((z_end - z0) / (0.5 * step_z)), 0).astype(int)
    out = np.zeros(grid.shape)
    for s in range(int(steps.max(initial=0))):
        z = z0 + (s + 0.5) * 0.5 * step_z
        live = (s < steps) & (z < z_end)
        g = np.floor(og[live] + dg[live] * z[live, None]).astype(int)
        inside = np.all((g >= 0) & (g < np.array(grid.shape)), axis=1)
        g, w = g[inside], weight[live][inside]
        hit = occ[g[:, 0], g[:, 1], g[:, 2]]
        np.add.at(out, tuple(g[hit].T), w[hit])
    return out


def splat_trilinear(points: np.ndarray, weights: np.ndarray, shape) -> np.ndarray:
    """Numpy twin of ``scatter_votes``: weights spread over the 8 voxels around grid points."""
    out = np.zeros(shape)
    g = np.asarray(points, np.float64) - 0.5
    base = np.floor(g).astype(int)
    f = g - base
    for c in range(8):
        off = np.array([c // 4, (c // 2) % 2, c % 2])
        idx = base + off
        w = weights * np.prod(np.where(off == 1, f, 1.0 - f), axis=1)
        ok = (w > 0) & np.all((idx >= 0) & (idx < np.array(shape)), axis=1)
        np.add.at(out, tuple(idx[ok].T), w[ok])
    return out

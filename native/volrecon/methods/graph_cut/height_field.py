"""Graph-cut surface reconstruction (Paris, Sillion & Quan 2006, section IV): the open-surface
pipeline for cameras on one side of the object.

One pass (Fig. 7):

1. consistency: photo-consistency in HSV of every voxel of the surface layout (planes of
   constant depth from a scaling centre between two reference cameras, each plane a scaled copy
   of the first: the constant-footprint layout of section IV-A); thresholded, robustified by a
   closing then an opening, and reduced per column to the consistent run nearest the cameras.
   The domain D is, in each epipolar row (the rows of constant t contain the reference
   baseline), the columns between the left-most and right-most consistent ones (the extended
   vertex coordinate property).
2. discontinuities: each column's colour is the mean of its consistent voxels' colours;
   D_x, D_y of (6) and chi = [1 - D^2]^+ of (7) weight the smoothing, alpha = A chi, beta = B chi.
3. graph cut: the globally minimal height field of C + S + A on the convex graph
   (``surface_graph``), the cut kept inside the consistent run of each column.
4. visibility: the pass's surface is drawn into every view and the pixels it covers are
   flagged occluded, so the next pass reconstructs what lies behind it.

Passes repeat, front to back, until no domain is left; then each surface is smoothed by the
curvature PDE (8), which does not diffuse across the located discontinuities.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import ClassVar

import numpy as np

from ...device import Device, launch_slabs, warp, warp_mat44
from ...errors import InputError
from ...options import MethodOptions, option
from ...resident import upload_views
from ...timing import cancel_check_of
from .surface_graph import HeightFieldTerms, solve_height_field
from ...viewset import ViewSet

FORMULATIONS = ("auto", "height_field", "volumetric")


@dataclass(frozen=True)
class GraphCutOptions(MethodOptions):
    """Settings of the graph-cut surface (defaults tuned on sample:relief, see the bench)."""

    method_name: ClassVar[str] = "graph_cut"

    formulation: str = option("auto", choices=FORMULATIONS, shown=True,
                              help="height_field: an open surface seen from one side (section IV); volumetric: "
                                   "a closed surface around the object; auto: by where the cameras are")
    reference_cameras: tuple[int, int] | None = option(
        None, kind="pair", shown=True, label="Reference",
        help="the two views that set the voxel layout (None: the two farthest apart)")
    smoothing: str = option("convex", choices=("convex", "linear"), shown=True,
                            help="convex: smooth slopes without spurious steps (Fig. 5); linear: the plain "
                                 "first graph, slopes may come out as staircases (Fig. 3)")
    smoothing_strength: float = option(0.02, low=0.0, help="A: alpha where no discontinuity is detected")
    convex_weight: float = option(0.1, low=0.0, help="B / A: only needs to be small (section III-D)")
    consistency_threshold: float = option(0.12, low=0.0, low_open=True,
                                          help="voxels whose HSV spread is below it are consistent")
    discontinuities: bool = option(True, help="chi from the column colours; False: chi = 1 everywhere")
    discontinuity_floor: float = option(0.02, low=0.0,
                                        help="Gamma of (6): neighbourhoods with less colour spread show none")
    min_views: int = option(3, low=1, help="colours of fewer views agree by chance too often")
    max_passes: int = option(3, low=1, help="occlusion passes, front to back, at most")
    min_domain_fraction: float = option(0.02, low=0.0, high=1.0,
                                        help="a pass whose domain has fewer columns than this share ends the loop")
    smoothing_iterations: int = option(15, low=0, help="PDE (8) steps; 0 keeps the staircase of the discrete cut")
    engine: str = option("auto", choices=("auto", "bk", "push_relabel"),
                         help="max-flow engine: Boykov-Kolmogorov on the CPU, push-relabel on a GPU (auto: by device)")
    # The volumetric formulation (cameras all around): n-links rho dA, outside the visual hull
    # tied to the sink, and towards the source either a ballooning term or a core (hull voxels
    # deeper than ``core_voxels`` inside it). ``balloon`` is relative to the hull: each hull voxel
    # gets balloon * (hull faces / hull voxels), so emptying the hull saves balloon times its
    # area, whatever the resolution; above 1 the result is never empty (rho <= 1).
    volumetric_source: str = option("balloon", choices=("balloon", "core"),
                                    help="volumetric: what ties voxels to the source, a balloon term or a core")
    balloon: float = option(1.5, low=0.0, help="volumetric: the balloon's pressure, relative to the hull's area")
    core_voxels: float = option(4.0, low=0.0, low_open=True,
                                help="volumetric core: hull voxels deeper than this are the source")
    # A regional term from the photos (not in the paper): each hull voxel's tie to the sink is
    # free_space_weight * (hull faces / hull voxels) per view that saw through it (in front of
    # that view's voted depth), so a cavity the hull fills is cut open where the views see its
    # floor. Voxels within free_space_skin_voxels of the hull's boundary take none: rays that
    # graze the hull vote a few voxels too deep and would peel its skin off. 0: the balloon alone.
    free_space_weight: float = option(0.5, low=0.0,
                                      help="volumetric: cost of filling a voxel per view that saw through it, "
                                           "relative to the hull's area (0: none)")
    free_space_skin_voxels: float = option(2.5, low=0.0,
                                           help="volumetric: hull voxels this close to its boundary take no free-space cost")


# ---------------------------------------------------------------- the voxel layout (IV-A)


@dataclass(frozen=True)
class SurfaceLayout:
    """Voxel (i, j, k) sits at ``origin + d (s x_axis + t y_axis + z_axis)``: planes of constant
    depth d from the scaling centre, each a scaled copy of the first, so every voxel has the same
    footprint seen from the centre."""

    origin: np.ndarray
    axes: np.ndarray  # rows: x (along the reference baseline), y = z cross x, z (into the scene)
    s0: float
    t0: float
    d0: float
    ds: float
    dt: float
    dd: float
    shape: tuple[int, int, int]
    reference_cameras: tuple[int, int]

    def points(self, i, j, k) -> np.ndarray:
        """World positions at (continuous) voxel indices; integers give voxel centres."""
        i, j, k = (np.asarray(a, np.float64) for a in (i, j, k))
        d = self.d0 + k * self.dd
        s = self.s0 + i * self.ds
        t = self.t0 + j * self.dt
        x, y, z = self.axes
        return self.origin + d[..., None] * (s[..., None] * x + t[..., None] * y + z)

    def indices(self, points: np.ndarray) -> np.ndarray:
        """Continuous (i, j, k) of world points (the inverse of :meth:`points`)."""
        local = (np.asarray(points, np.float64) - self.origin) @ self.axes.T
        d = local[..., 2]
        return np.stack([(local[..., 0] / d - self.s0) / self.ds, (local[..., 1] / d - self.t0) / self.dt,
                         (d - self.d0) / self.dd], axis=-1)

    def kernel_struct(self, box_to_world: np.ndarray):
        from . import kernels as k

        wp = warp()
        g = k.SurfaceLayout()
        g.origin, g.x_axis, g.y_axis, g.z_axis = (wp.vec3(*np.asarray(v, np.float32).tolist())
                                                  for v in (self.origin, *self.axes))
        g.s0, g.t0, g.d0, g.ds, g.dt, g.dd = (float(v) for v in (self.s0, self.t0, self.d0, self.ds, self.dt, self.dd))
        g.dims = wp.vec3i(*self.shape)
        g.world_to_box = warp_mat44(np.linalg.inv(box_to_world))
        return g


def separating_frame(views: ViewSet, reference: tuple[int, int] | None = None):
    """Scaling centre, axes and reference pair: x along the pair's baseline, z the cameras' mean
    viewing direction made orthogonal to x, y = z cross x. ``None`` when no plane of constant z
    separates every camera from the box (cameras all around: use the volumetric formulation)."""
    centres = views.camera_centers()
    if reference is None:
        dist = np.linalg.norm(centres[:, None] - centres[None], axis=-1)
        a, b = np.unravel_index(int(np.argmax(dist)), dist.shape)
        reference = (int(min(a, b)), int(max(a, b)))
    a, b = (int(r) for r in reference)
    if not (0 <= a < len(views) and 0 <= b < len(views)) or a == b:
        raise InputError(f"reference_cameras must be two different views in [0, {len(views)}), got {reference}")
    baseline = centres[b] - centres[a]
    if np.linalg.norm(baseline) < 1e-9:
        raise InputError(f"reference cameras {views.view_name(a)} and {views.view_name(b)} share one centre")
    x = baseline / np.linalg.norm(baseline)
    look = views.world_to_cam[:, 2, :3].mean(axis=0)
    z = look - (look @ x) * x
    if np.linalg.norm(z) < 1e-6:
        return None
    z /= np.linalg.norm(z)
    y = np.cross(z, x)
    origin = 0.5 * (centres[a] + centres[b])
    box_depth = (views.box_corners() - origin) @ z
    camera_depth = (centres - origin) @ z
    if camera_depth.max() >= box_depth.min() or box_depth.min() <= 0:
        return None
    return origin, np.stack([x, y, z]), (a, b)


def surface_layout(views: ViewSet, resolution: int, *, reference: tuple[int, int] | None = None) -> SurfaceLayout:
    """The constant-footprint layout over the box, ``resolution`` voxels along its longest side."""
    frame = separating_frame(views, reference)
    if frame is None:
        raise InputError("no plane separates the cameras from the box (they surround it): the height-field "
                         "formulation needs every camera on one side; use formulation='volumetric'")
    origin, axes, pair = frame
    local = (views.box_corners() - origin) @ axes.T
    d = local[:, 2]
    s, t = local[:, 0] / d, local[:, 1] / d
    d_mid = 0.5 * (d.min() + d.max())
    extents = np.array([np.ptp(s) * d_mid, np.ptp(t) * d_mid, np.ptp(d)])
    h = extents.max() / int(resolution)
    shape = tuple(int(max(1, np.ceil(e / h))) for e in extents)
    ds, dt, dd = np.ptp(s) / shape[0], np.ptp(t) / shape[1], np.ptp(d) / shape[2]
    return SurfaceLayout(origin=origin, axes=axes, s0=s.min() + 0.5 * ds, t0=t.min() + 0.5 * dt,
                         d0=d.min() + 0.5 * dd, ds=ds, dt=dt, dd=dd, shape=shape, reference_cameras=pair)


# ---------------------------------------------------------------- step 1: consistency


@dataclass
class LayoutConsistency:
    c: np.ndarray  # (nx, ny, nz) float32 HSV spread; INCONSISTENT where ruled out or seen too little
    colour: np.ndarray  # (nx, ny, nz, 3) mean RGB of the views that see the voxel
    views: np.ndarray  # (nx, ny, nz) int32 views whose colour entered


def layout_consistency(views: ViewSet, layout: SurfaceLayout, device: Device, *, occluded: np.ndarray | None = None,
                       min_views: int = 2) -> LayoutConsistency:
    """Photo-consistency of every layout voxel (kernel ``consistency``).

    ``occluded``: flat uint8 per pixel of every view (the masks' layout), non-zero where an
    earlier pass's surface covers the pixel.
    """
    from . import kernels as k

    wp = warp()
    dev = device.name
    dv = upload_views(views, device)
    if occluded is None:
        occluded = np.zeros(dv.num_pixels, np.uint8)
    occ = wp.array(np.ascontiguousarray(occluded, np.uint8), dtype=wp.uint8, device=dev)
    c = wp.empty(layout.shape, dtype=wp.float32, device=dev)
    colour = wp.empty(layout.shape, dtype=wp.vec3, device=dev)
    seen = wp.empty(layout.shape, dtype=wp.int32, device=dev)
    images = dv.images

    def inputs(i0):
        # A slab starts at column i0: shift the layout so its index 0 is column i0.
        gs = layout.kernel_struct(views.box_to_world)
        gs.s0 = float(layout.s0 + i0 * layout.ds)
        return [gs, len(views), dv.cameras, dv.masks, occ, images, int(min_views),
                c[i0:], colour[i0:], seen[i0:]]

    launch_slabs(k.consistency, layout.shape, device, inputs, cost_per_item=len(views))
    return LayoutConsistency(c=c.numpy(), colour=colour.numpy(), views=seen.numpy())


def reference_layout_consistency(views: ViewSet, layout: SurfaceLayout, *, occluded=None, min_views: int = 2):
    """Numpy twin of the ``consistency`` kernel, HSV by ``skimage.color.rgb2hsv`` (for tests)."""
    from skimage.color import rgb2hsv

    from ...sampling import bilinear, project_points

    idx = np.stack(np.meshgrid(*[np.arange(n) for n in layout.shape], indexing="ij"), axis=-1).reshape(-1, 3)
    pts = layout.points(idx[:, 0], idx[:, 1], idx[:, 2])
    box = np.c_[pts, np.ones(len(pts))] @ np.linalg.inv(views.box_to_world).T
    inside = np.all(np.abs(box[:, :3]) <= 1.0, axis=1)
    n = np.zeros(len(pts), np.int32)
    q_sum = np.zeros((len(pts), 3))
    q_sq = np.zeros(len(pts))
    rgb_sum = np.zeros((len(pts), 3))
    ruled_out = ~inside
    offset = 0
    P = views.projection_matrices()
    for v in range(len(views)):
        mask = views.masks[v]
        h, w = mask.shape
        occ = np.zeros((h, w), bool) if occluded is None else np.asarray(occluded[offset:offset + h * w]).reshape(h, w) != 0
        offset += h * w
        u, y, _, front = project_points(P[v], pts, z_min=1e-6)
        hit = front & (u >= 0) & (y >= 0) & (u < w) & (y < h)
        px, py = np.clip(u.astype(int), 0, w - 1), np.clip(y.astype(int), 0, h - 1)
        ruled_out |= hit & (mask[py, px] == 0)
        use = hit & ~occ[py, px] & ~ruled_out
        rgb = bilinear(np.asarray(views.images[v], np.float64), u[use] - 0.5, y[use] - 0.5)
        hsv = rgb2hsv(rgb.reshape(-1, 1, 3)).reshape(-1, 3)
        q = np.stack([hsv[:, 1] * hsv[:, 2] * np.cos(2 * np.pi * hsv[:, 0]),
                      hsv[:, 1] * hsv[:, 2] * np.sin(2 * np.pi * hsv[:, 0]), hsv[:, 2]], axis=1)
        q_sum[use] += q
        q_sq[use] += np.sum(q * q, axis=1)
        rgb_sum[use] += rgb
        n[use] += 1
    n = np.where(ruled_out, 0, n)
    ok = n >= min_views
    safe = np.maximum(n, 1)[:, None]
    mean = q_sum / safe
    spread = np.sqrt(np.maximum(q_sq / safe[:, 0] - np.sum(mean * mean, axis=1), 0.0))
    c = np.where(ok, spread, 1e30).astype(np.float32)
    colour = np.where(ok[:, None], rgb_sum / safe, 0.0).astype(np.float32)
    return LayoutConsistency(c=c.reshape(layout.shape), colour=colour.reshape(layout.shape + (3,)),
                             views=n.reshape(layout.shape))


def nearest_consistent_run(c: np.ndarray, threshold: float, low: float | None = None, *,
                           min_share: float = 0.05) -> np.ndarray:
    """The consistent set nearest the cameras, as one run per column.

    Consistent: c below ``threshold``; a closing fills holes and an opening drops isolated
    voxels, as section IV-B does (voxels below ``low`` are kept through it). The set: of the connected regions holding at least
    ``min_share`` of the largest one's voxels, the nearest (least mean depth), so one object is
    reconstructed per pass. A column's run is its nearest run in that set that holds a voxel
    below ``low`` (default threshold / 2), so air voxels in front of the surface that only just
    pass the threshold do not stand for the object; a column with no such voxel keeps its
    nearest run.
    """
    from skimage.measure import label
    from skimage.morphology import ball, closing, opening

    c = np.asarray(c, np.float64)
    low = 0.5 * threshold if low is None else low
    # The opening also shaves the thin edge of a surface's sheet; voxels that agree clearly
    # (below ``low``) stay, or a column at the object's border loses its surface to the side
    # wall below it.
    consistent = opening(closing(c < threshold, ball(1)), ball(1)) | (c < low)
    labels, count = label(consistent, connectivity=1, return_num=True)
    if count > 1:
        sizes = np.bincount(labels.ravel(), minlength=count + 1)[1:]
        k_sum = np.bincount(labels.ravel(), weights=np.broadcast_to(np.arange(c.shape[2]), c.shape).ravel(),
                            minlength=count + 1)[1:]
        big = sizes >= min_share * sizes.max()
        mean_depth = np.where(big, k_sum / np.maximum(sizes, 1), np.inf)
        consistent = labels == (int(np.argmin(mean_depth)) + 1)
    starts = consistent & ~np.concatenate([np.zeros_like(consistent[..., :1]), consistent[..., :-1]], axis=2)
    run_id = np.cumsum(starts, axis=2) * consistent
    clear = consistent & (c < low)
    first = np.where(clear.any(axis=2), np.argmax(clear, axis=2), np.argmax(consistent, axis=2))
    chosen = np.take_along_axis(run_id, first[..., None], axis=2)
    return (run_id == chosen) & consistent


def epipolar_domain(has_run: np.ndarray) -> np.ndarray:
    """Columns between the left-most and right-most consistent column of each epipolar row
    (rows of constant j: the planes through the reference baseline)."""
    nx, ny = has_run.shape
    i = np.arange(nx)[:, None]
    any_row = has_run.any(axis=0)
    left = np.where(any_row, np.argmax(has_run, axis=0), nx)
    right = np.where(any_row, nx - 1 - np.argmax(has_run[::-1], axis=0), -1)
    return (i >= left[None, :]) & (i <= right[None, :])


def discontinuity_factors(colour: np.ndarray, domain: np.ndarray, floor: float) -> tuple[np.ndarray, np.ndarray]:
    """chi_x, chi_y of (7) from the column colours: D of (6) is the colour distance to the next
    column over the colour spread gamma of the 6x5 (x) or 5x6 (y) columns around the pair, 0
    where gamma < ``floor``; chi = [1 - D^2]^+, and 0 where a pair leaves the domain."""
    from scipy.ndimage import uniform_filter

    col = np.where(domain[..., None], colour, 0.0).astype(np.float64)
    w = domain.astype(np.float64)
    chis = []
    for axis, size in ((0, (6, 5)), (1, (5, 6))):
        # Even windows centred between column i and i + 1: origin -1 on the even axis.
        origin = (-1, 0) if axis == 0 else (0, -1)

        def box(a):
            return uniform_filter(a, size=size, origin=origin, mode="constant")

        n = box(w)
        safe = np.maximum(n, 1e-12)
        mean = np.stack([box(col[..., ch]) for ch in range(3)], axis=-1) / safe[..., None]
        sq = box(np.sum(col * col, axis=-1)) / safe
        gamma = np.sqrt(np.maximum(sq - np.sum(mean * mean, axis=-1), 0.0))
        nxt = np.roll(col, -1, axis=axis)
        dist = np.linalg.norm(nxt - col, axis=-1)
        d = np.where(gamma < floor, 0.0, dist / np.maximum(gamma, 1e-12))
        chi = np.maximum(1.0 - d * d, 0.0)
        both = domain & np.roll(domain, -1, axis=axis)
        if axis == 0:
            both[-1, :] = False
        else:
            both[:, -1] = False
        chis.append(np.where(both, chi, 0.0))
    return chis[0], chis[1]


def column_terms(cons: LayoutConsistency, options: GraphCutOptions):
    """Step 1-2 of a pass: the functional's terms on the layout, its domain and the column colours."""
    run = nearest_consistent_run(cons.c, float(options.consistency_threshold))
    has_run = run.any(axis=2)
    domain = epipolar_domain(has_run)
    counts = np.maximum(run.sum(axis=2), 1)[..., None]
    colour = np.sum(np.where(run[..., None], cons.colour, 0.0), axis=2) / counts
    # A domain column without a consistent run (a hole the closing left) may be crossed anywhere,
    # at the threshold's cost, so the smoothing places it; outside the domain the cut is free.
    # Voxels the closing added count as just consistent.
    z_cap = np.where(run, np.minimum(cons.c.astype(np.float64), float(options.consistency_threshold)), np.inf)
    z_cap = np.where((domain & ~has_run)[..., None], float(options.consistency_threshold), z_cap)
    z_cap = np.where(domain[..., None], z_cap, 0.0)
    if options.discontinuities:
        chi_x, chi_y = discontinuity_factors(colour, domain, float(options.discontinuity_floor))
    else:
        chi_x = (domain & np.roll(domain, -1, axis=0)).astype(np.float64)
        chi_y = (domain & np.roll(domain, -1, axis=1)).astype(np.float64)
        chi_x[-1, :] = chi_y[:, -1] = 0.0
    a, b = float(options.smoothing_strength), float(options.smoothing_strength) * float(options.convex_weight)
    terms = HeightFieldTerms(consistency=z_cap, alpha_x=a * chi_x, alpha_y=a * chi_y, beta_x=b * chi_x,
                             beta_y=b * chi_y)
    return terms, domain, colour, (chi_x, chi_y), run


def crop_to_runs(terms: HeightFieldTerms, run: np.ndarray):
    """The terms on the depths the consistent runs span, and that range [k_lo, k_hi): the cut
    stays in the runs (condition 1 of III-B), so the graph needs no other depth."""
    depths = np.flatnonzero(run.any(axis=(0, 1)))
    k_lo, k_hi = (int(depths[0]), int(depths[-1]) + 1) if len(depths) else (0, run.shape[2])
    return replace(terms, consistency=terms.consistency[:, :, k_lo:k_hi]), (k_lo, k_hi)


# ---------------------------------------------------------------- post-process: the PDE (8)


def smooth_height(f: np.ndarray, domain: np.ndarray, chi_x: np.ndarray, chi_y: np.ndarray, *, iterations: int,
                  step: float = 0.2, sigma: float = 1.0, curvature_scale: float = 0.05) -> np.ndarray:
    """Evolve the height field by (8): df/dt = sum over the principal directions theta_i of
    chi_theta_i g(kappa~_i) kappa_i, with kappa_i the second derivative of f along theta_i, the
    directions and kappa~ from the Gaussian-filtered surface, g(k) = 1 / (1 + (k / K)^2) the
    stopping function that keeps real curvature, and chi_theta = cos^2 chi^_x + sin^2 chi^_y
    the column-centred discontinuity factors, so nothing diffuses across a located edge."""
    from scipy.ndimage import distance_transform_edt, gaussian_filter

    f = np.asarray(f, np.float64).copy()
    if iterations == 0 or not domain.any():
        return f
    # Columns outside the domain copy their nearest domain column, so differences at its border are one-sided.
    nearest = distance_transform_edt(~domain, return_distances=False, return_indices=True)
    chi_hat_x = 0.5 * (chi_x + np.roll(chi_x, 1, axis=0))
    chi_hat_y = 0.5 * (chi_y + np.roll(chi_y, 1, axis=1))
    chi_hat_x[0, :] = chi_x[0, :]
    chi_hat_y[:, 0] = chi_y[:, 0]

    def hessian(a):
        ax = np.gradient(a, axis=0)
        ay = np.gradient(a, axis=1)
        return ax, ay, np.gradient(ax, axis=0), np.gradient(ay, axis=1), np.gradient(ax, axis=1)

    for _ in range(int(iterations)):
        f = f[nearest[0], nearest[1]]
        _, _, fxx, fyy, fxy = hessian(f)
        gx, gy, gxx, gyy, gxy = hessian(gaussian_filter(f, sigma))
        norm = (1.0 + gx * gx + gy * gy) ** 1.5
        # Principal directions of the filtered surface: the eigenvectors of its Hessian.
        theta1 = 0.5 * np.arctan2(2.0 * gxy, gxx - gyy)
        update = np.zeros_like(f)
        for theta in (theta1, theta1 + 0.5 * np.pi):
            c, s = np.cos(theta), np.sin(theta)
            kappa_smooth = (c * c * gxx + 2 * c * s * gxy + s * s * gyy) / norm
            kappa = (c * c * fxx + 2 * c * s * fxy + s * s * fyy)
            g = 1.0 / (1.0 + (kappa_smooth / curvature_scale) ** 2)
            update += (c * c * chi_hat_x + s * s * chi_hat_y) * g * kappa
        f = np.where(domain, f + step * update, f)
    return f


# ---------------------------------------------------------------- the surface mesh


def height_field_mesh(layout: SurfaceLayout, f: np.ndarray, domain: np.ndarray, chi_x: np.ndarray,
                      chi_y: np.ndarray, *, jump_voxels: float | None = 2.0):
    """Triangles over the domain's columns, vertices at depth f, facing the cameras; quads that
    straddle a located discontinuity (chi = 0) with a depth jump above ``jump_voxels`` are left
    open, so the surface breaks where the object does (None keeps them: the occluder's extent)."""
    nx, ny = f.shape
    ids = -np.ones((nx, ny), np.int64)
    ii, jj = np.nonzero(domain)
    ids[ii, jj] = np.arange(len(ii))
    vertices = layout.points(ii, jj, f[ii, jj]).astype(np.float32)
    if nx < 2 or ny < 2:
        return vertices, np.zeros((0, 3), np.int32)
    a, b, c, d = ids[:-1, :-1], ids[1:, :-1], ids[1:, 1:], ids[:-1, 1:]
    quad = (a >= 0) & (b >= 0) & (c >= 0) & (d >= 0)
    for (p, q, chi) in ((f[:-1, :-1], f[1:, :-1], chi_x[:-1, :-1]), (f[:-1, 1:], f[1:, 1:], chi_x[:-1, 1:]),
                        (f[:-1, :-1], f[:-1, 1:], chi_y[:-1, :-1]), (f[1:, :-1], f[1:, 1:], chi_y[1:, :-1])):
        if jump_voxels is not None:
            quad &= ~((chi <= 0) & (np.abs(p - q) > jump_voxels))
    a, b, c, d = a[quad], b[quad], c[quad], d[quad]
    # x cross y points into the scene, so (a, d, c) turns towards the cameras.
    faces = np.concatenate([np.stack([a, d, c], 1), np.stack([a, c, b], 1)]).astype(np.int32)
    return vertices, faces


# ---------------------------------------------------------------- the passes


@dataclass
class SurfacePass:
    """One pass: the height field over its domain and what the cut cost."""

    height: np.ndarray  # (nx, ny) voxel depth index, smoothed (float)
    cut_height: np.ndarray  # (nx, ny) int: the cut's, before smoothing
    domain: np.ndarray  # (nx, ny) bool
    chi: tuple[np.ndarray, np.ndarray]
    vertices: np.ndarray
    faces: np.ndarray
    report: dict = field(default_factory=dict)


def height_field_surfaces(views: ViewSet, layout: SurfaceLayout, device: Device, *, options: GraphCutOptions,
                          clock=None) -> list[SurfacePass]:
    """Passes front to back (Fig. 7) until no domain is left or ``max_passes`` ran."""
    from scipy.ndimage import binary_closing, binary_dilation

    from ...mesh import depth_buffers
    from .surface_graph import functional

    if views.images is None:
        raise InputError("graph_cut needs the views' photos: its consistency compares their colours")
    dv = upload_views(views, device)
    occluded = np.zeros(dv.num_pixels, np.uint8)
    columns = layout.shape[0] * layout.shape[1]
    passes = []
    for p in range(int(options.max_passes)):
        if clock is not None:
            clock.check_cancel()
        cons = layout_consistency(views, layout, device, occluded=occluded, min_views=options.min_views)
        terms, domain, _, chi, run = column_terms(cons, options)
        if domain.sum() < max(1, options.min_domain_fraction * columns):
            break
        cropped, (k_lo, k_hi) = crop_to_runs(terms, run)
        f, cut = solve_height_field(cropped, smoothing=options.smoothing, engine=options.engine, device=device,
                                    check_cancel=cancel_check_of(clock))
        energy = functional(cropped, f, smoothing=options.smoothing)
        f = f + k_lo
        # A surface is an object when its voxels agree clearly (the hysteresis level of the runs);
        # what later passes find with a poorer mean is what was seen only at grazing angles
        # (the sides of the objects in front), not an object behind them.
        mean_c = energy["C"] / max(int(domain.sum()), 1)
        seen_by = np.take_along_axis(cons.views, np.clip(f, 0, layout.shape[2] - 1)[..., None], axis=2)[..., 0]
        mean_views = float(seen_by[domain].mean()) if domain.any() else 0.0
        # An object behind the first is seen by most views past its occluders; what later passes
        # find through a few views only (inside a solid, through its sides) agrees by chance.
        if p > 0 and (mean_c > 0.5 * float(options.consistency_threshold) or mean_views < 0.5 * len(views)):
            break
        smooth = smooth_height(f, domain, *chi, iterations=options.smoothing_iterations)
        # The mesh covers the columns whose run was seen (small holes among them closed): a
        # domain column with no consistent voxel only carries the smoothing across, and at the
        # object's border it would hang a curtain where nothing was seen.
        seen = domain & binary_closing(run.any(axis=2), iterations=2)
        vertices, faces = height_field_mesh(layout, smooth, seen, *chi)
        passes.append(SurfacePass(height=smooth, cut_height=f, domain=domain, chi=chi, vertices=vertices, faces=faces,
                                  report={"domain_columns": int(domain.sum()), "flow": cut.flow, "engine": cut.engine,
                                          "mean_consistency": mean_c, "mean_views": mean_views,
                                          "depth_range": [k_lo, k_hi],
                                          "energy": energy, "cut_seconds": cut.seconds,
                                          "consistent_voxels": int(np.count_nonzero(cons.c < options.consistency_threshold)),
                                          "discontinuity_pairs": int(np.count_nonzero(domain) * 2
                                                                     - np.count_nonzero(chi[0]) - np.count_nonzero(chi[1]))}))
        if len(faces) == 0:
            break
        # Step 4: what this surface covers is occluded for the passes behind it: the whole
        # surface, its breaks at discontinuities closed, and a pixel more around its outline
        # (the pixels it only partly covers).
        blocker = height_field_mesh(layout, smooth, domain, *chi, jump_voxels=None)
        maps = depth_buffers(views, *blocker, device)
        occluded |= np.concatenate([binary_dilation(np.isfinite(m)).ravel() for m in maps]).astype(np.uint8)
    return passes


# ---------------------------------------------------------------- the regular grid's view of a height field


def occupancy_behind(grid, layout: SurfaceLayout, passes: list[SurfacePass], *, device: Device | None = None) -> np.ndarray:
    """Regular-grid voxels behind a pass's surface (farther from the cameras, inside its domain):
    the solid the open surface bounds, as the Result's occupancy. With ``device`` a Warp kernel
    finds them there (at 256^3 on this project's two CPU cores 0.22 s, numpy 2.3 s); without,
    numpy, the plain reference."""
    if device is not None and passes:
        return occupancy_behind_on(grid, layout, passes, device)
    occ = np.zeros(grid.shape, bool)
    if not passes:
        return occ
    centres = grid.voxel_centers().reshape(-1, 3)
    ijk = layout.indices(centres)
    i, j = np.rint(ijk[:, 0]).astype(np.int64), np.rint(ijk[:, 1]).astype(np.int64)
    inside = (i >= 0) & (j >= 0) & (i < layout.shape[0]) & (j < layout.shape[1])
    flat = np.zeros(len(centres), bool)
    for p in passes:
        ii, jj = np.clip(i, 0, layout.shape[0] - 1), np.clip(j, 0, layout.shape[1] - 1)
        flat |= inside & p.domain[ii, jj] & (ijk[:, 2] >= p.height[ii, jj])
    return flat.reshape(grid.shape)


def occupancy_behind_on(grid, layout: SurfaceLayout, passes: list[SurfacePass], device: Device) -> np.ndarray:
    """:func:`occupancy_behind` by the Warp kernel on ``device`` (any device: the tests')."""
    from . import kernels as k

    wp = warp()
    dev = device.name
    g2w, axes = np.asarray(grid.grid_to_world, np.float64), np.asarray(layout.axes, np.float64)
    # The centre of voxel (i, j, k) in the layout's frame is affine in (i, j, k).
    first = axes @ (g2w[:3, :3] @ np.full(3, 0.5) + g2w[:3, 3] - np.asarray(layout.origin, np.float64))
    steps = [wp.vec3d(*(axes @ g2w[:3, c]).tolist()) for c in range(3)]
    domains = wp.array(np.stack([p.domain for p in passes]).astype(np.uint8), dtype=wp.uint8, device=dev)
    heights = wp.array(np.stack([p.height for p in passes]).astype(np.float64), dtype=wp.float64, device=dev)
    out = wp.empty(tuple(grid.shape), dtype=wp.uint8, device=dev)
    layout_first = wp.vec3d(float(layout.s0), float(layout.t0), float(layout.d0))
    layout_step = wp.vec3d(float(layout.ds), float(layout.dt), float(layout.dd))
    launch_slabs(k.behind_passes, tuple(grid.shape), device,
                 lambda i0: [i0, wp.vec3d(*first.tolist())] + steps + [layout_first, layout_step, domains, heights, out],
                 cost_per_item=len(passes))
    return out.numpy().view(bool)

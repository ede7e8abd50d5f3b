"""Convex silhouette and stereo fusion (Kolev & Cremers, PAMI 2011).

Minimise E(u) = sum rho |grad u| over u: V -> [0, 1] subject to the silhouette constraints (9):
rays through certain-background pixels integrate to 0 (u is held at 0 off the domain: the
visual hull less every voxel that projects into a certain-background block), rays through
certain-object pixels integrate to at least 1, unknown pixels constrain nothing.

A constraint ray is the set of domain voxels whose centres project into one block of pixels
(about a voxel's footprint, the paper's "subsampling the input silhouettes" when voxels are
coarser than pixels), so the rays of one view hold disjoint voxels and a whole view projects in
parallel. The solver is section 5.2's lagged-diffusivity fixed point with red-black SOR, started
from the visual hull; after every diffusivity update the iterate is projected onto the
constraints, either by section 4.2's simple sequential projection or by Dykstra's algorithm (17)
cycling over the views and the box [0, 1] with one increment per ray. The binary solution is the
threshold mu of (12), which makes every object ray meet an occupied voxel (Proposition 3).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from ...device import Device, Replay, launch_slabs, warp, warp_mat44
from ...errors import InputError
from ...grid import Grid
from ...hull import pixels_per_voxel
from ...mesh import touches
from ...resident import upload_views
from ...options import MethodOptions, option
from ...viewset import BACKGROUND, OBJECT, ViewSet

PROJECTIONS = ("euclidean", "iterative")
STALL_ITERATIONS = 10  # updates without a lower energy that end the optimisation
# Block status values, as the kernels read them.
BLOCK_BACKGROUND, BLOCK_OBJECT, BLOCK_FREE = 0, 1, 2


@dataclass(frozen=True)
class ConvexOptions(MethodOptions):
    """Settings of the optimisation (defaults from the paper where it gives them)."""

    method_name: ClassVar[str] = "convex"

    projection: str = option("euclidean", choices=PROJECTIONS, shown=True,
                             help="how u is kept silhouette-consistent: Dykstra's exact projection (euclidean) "
                                  "or the faster sequential one (iterative)")
    constraint_fraction: float = option(1.0, low=0.0, high=1.0,
                                        help="share of the object constraints kept (section 6.6)")
    seed: int = option(0, help="which object constraints are dropped when constraint_fraction < 1")
    omega: float = option(1.3, low=0.0, high=2.0, low_open=True, high_open=True,
                          help="SOR over-relaxation (in (0, 2) for SOR to converge)")
    epsilon: float = option(1e-3, low=0.0, low_open=True, help="the diffusivity's regularisation of |grad u|")
    # Continuation: solve with this epsilon until the energy settles, then with a tenth of it,
    # down to ``epsilon``. It reaches the minimiser of the relaxed problem (8) in far fewer
    # iterations, but on our scenes that minimiser is a faint "fog" spread along the rays, whose
    # threshold (12) keeps little of the shape (sample:sphere IoU 0.30 at 64^3). None, the
    # default, is the paper's scheme: epsilon fixed, from the visual hull, until the decay stops.
    epsilon_start: float | None = option(None, kind="float", low=0.0, low_open=True,
                                         help="continuation: start epsilon, divided by 10 down to epsilon "
                                              "(None: epsilon fixed, the paper's scheme)")
    sweeps_per_update: int = option(10, low=1, help="SOR sweeps between diffusivity updates")
    max_iterations: int = option(400, low=1, help="diffusivity updates at most")
    tolerance: float = option(1e-4, low=0.0, help="relative energy decay that ends the optimisation")
    dykstra_cycles: int = option(3, low=1, help="Dykstra cycles over the views per projection")
    thickness_voxels: float = option(1.0, low=0.0, low_open=True,
                                     help="delta of (7): material along a ray below which an object is see-through")
    block_pixels: int | None = option(None, kind="int", low=1,
                                      help="constraint block edge in pixels (None: about a voxel's footprint)")
    # "closest": mu of (12); "lowest_energy": the level <= mu whose binary solution has the least
    # energy (the alternative of the paper's footnote 2). Both keep every silhouette.
    threshold: str = option("closest", choices=("closest", "lowest_energy"),
                            help="how u is made binary: mu of (12), or the lowest-energy level below it")
    # Coarse-to-fine: solve the same problem on a grid half as fine first (recursively, this many
    # times; its photo map is this grid's, pooled) and start from its solution read at this
    # grid's voxels. The relaxed problem is convex, so the minimiser stays; the run gets there
    # sooner. At 128^3 from 36 views of 1024x768 (two CPU cores), one level against none (0: from
    # the visual hull, as the paper does): IoU cup 0.9286 / 0.9283, carved_box 0.9610 / 0.9606,
    # torus 0.9819 / 0.9820, bowl 0.8835 / 0.8836; the cup's optimisation 2.4 + 8.5 s against
    # 54 s, carved_box's 4.0 + 13.3 s against 13.6 s, torus 0.6 + 1.3 against 1.8, bowl 0.7 + 1.4
    # against 3.3.
    coarse_levels: int = option(1, low=0, help="solve on grids this many times coarser first, each starting the next")
    # A regional term from the photos (not in the paper): sum f u with f = free_space_weight *
    # (hull faces / hull voxels) per view that saw through the voxel in front of its voted depth
    # (:func:`~volrecon.photo.free_space_cost`). It makes the fog that meets every ray's sum >= 1
    # cheaply inside a cavity cost what the views say; the constraint set is untouched, so the
    # threshold (12) still keeps every silhouette. 0: the paper's energy.
    free_space_weight: float = option(1.0, low=0.0,
                                      help="cost of filling a voxel per view that saw through it, relative to "
                                           "the hull's area (0: the paper's energy)")
    free_space_skin_voxels: float = option(2.5, low=0.0,
                                           help="hull voxels this close to its boundary take no free-space cost")
    # With the free-space cost, an inflating pressure: f less balloon * (hull faces / hull
    # voxels) everywhere in the hull, as the volumetric graph cut's balloon. Without it the walls
    # stay a fog (nothing asks them to be full, only each ray's sum to reach 1). At 64^3, balloon
    # 1.5 with weight 0.5 cost the sphere 0.006 of IoU against the hull (its outer layer follows
    # rho's low band inward) and 3 with 1.0 cost it 0.004; the cup at 128^3 kept 0.900 / 0.897.
    balloon: float = option(3.0, low=0.0, help="with the free-space cost: the inflating pressure, relative to "
                                               "the hull's area")

    def _check(self) -> None:
        if self.epsilon_start is not None and self.epsilon_start < self.epsilon:
            raise InputError(f"convex option epsilon_start ({self.epsilon_start}) must not be below "
                             f"epsilon ({self.epsilon})")


def block_status(mask: np.ndarray, block: int) -> np.ndarray:
    """(blocks_h, blocks_w) status of a mask's blocks: background when every pixel is, object
    when every pixel is, free otherwise (also partial blocks at the border)."""
    h, w = mask.shape
    bh, bw = -(-h // block), -(-w // block)
    if bh * block == h and bw * block == w:
        padded = np.ascontiguousarray(mask, np.uint8)
    else:
        padded = np.full((bh * block, bw * block), 128, np.uint8)
        padded[:h, :w] = mask
    if block == 1:
        lo = hi = padded
    else:  # rows of blocks first, then across: one reduction over two far-apart axes was 2-4x slower
        rows = padded.reshape(bh, block, bw * block)
        lo = rows.min(axis=1).reshape(bh, bw, block).min(axis=2)
        hi = rows.max(axis=1).reshape(bh, bw, block).max(axis=2)
    status = np.full((bh, bw), BLOCK_FREE, np.uint8)
    status[hi == BACKGROUND] = BLOCK_BACKGROUND
    status[lo == OBJECT] = BLOCK_OBJECT
    return status


@dataclass
class Constraints:
    """The silhouette constraints of a view set on a grid, resident on a device."""

    device: Device
    grid: Grid
    block: np.ndarray  # (V,) block edge in pixels
    blocks_shape: np.ndarray  # (V, 2) blocks_w, blocks_h
    block_offset: np.ndarray  # (V,)
    status: np.ndarray  # flat over all views' blocks
    domain: np.ndarray  # (nx, ny, nz) bool
    dom: object  # device int32 flat indices of domain voxels
    # Each block's domain voxels (flat grid indices) as one run of ``members``, from
    # ray_start[b] to ray_start[b + 1]: empty for blocks without a constraint.
    members: object  # device int32
    ray_start: object  # device int32, one more than the blocks
    counts: np.ndarray  # (host) domain voxels per block
    cams: object
    stats: dict
    # The blocks whose ray holds a domain voxel, view after view (flat block indices), and
    # where each view's run of them starts: a projection visits only these. Most blocks hold
    # none (off the object, or not certain-object), and a launch over every block spent most
    # of its time on them.
    rays: object = None  # device int32
    rays_offset: np.ndarray = None  # (V + 1,) host

    def __post_init__(self):
        if self.rays is None:
            active = np.flatnonzero(np.asarray(self.counts) > 0).astype(np.int32)
            self.rays_offset = np.searchsorted(active, np.append(self.block_offset, len(self.status)))
            self.rays = warp().array(active if len(active) else np.zeros(1, np.int32), dtype=warp().int32,
                                     device=self.device.name)

    @property
    def num_views(self) -> int:
        return len(self.block)

    @property
    def num_domain(self) -> int:
        return int(self.dom.shape[0])

    def view_rays(self, v: int) -> tuple[int, int]:
        """(first, count): view ``v``'s run of :attr:`rays`."""
        return int(self.rays_offset[v]), int(self.rays_offset[v + 1] - self.rays_offset[v])

    def ray_table(self) -> np.ndarray:
        """(V, n_dom) host table: per view, the constraint ray (flat block) of each domain voxel
        in ``dom`` order, -1 for none (as :func:`reference_rays` gives it)."""
        start, members = self.ray_start.numpy().astype(np.int64), self.members.numpy()
        dom = self.dom.numpy()
        table = np.full((self.num_views, self.num_domain), -1, np.int64)
        block_of_member = np.repeat(np.arange(len(start) - 1), np.diff(start))
        view_of_block = np.searchsorted(self.block_offset, block_of_member, side="right") - 1
        table[view_of_block, np.searchsorted(dom, members)] = block_of_member
        return table


def _block_views(views: ViewSet, block: np.ndarray, blocks_shape: np.ndarray, block_offset: np.ndarray, device):
    """Each view's constraint blocks as the kernels read them, beside the view set's Camera array."""
    wp = warp()
    from .kernels import BlockView

    out = np.zeros(len(views), dtype=np.dtype(BlockView.numpy_dtype()))
    out["block"] = block
    out["blocks_w"], out["blocks_h"] = blocks_shape[:, 0], blocks_shape[:, 1]
    out["block_offset"] = block_offset
    return wp.array(out, dtype=BlockView, device=device.name)


def _check_memory(device: Device, num_views: int, num_domain: int, grid: Grid) -> None:
    """Refuse a solve whose constraint rays and fields would not fit on the device."""
    from ...device import free_memory
    from ...grid import _format_bytes

    # A ray index per view and domain voxel, four float fields, Dykstra's box increments.
    need = 4 * num_views * num_domain + 16 * grid.num_voxels + 8 * num_domain
    have = free_memory(device)
    if need > have:
        raise InputError(f"the convex solve at {'x'.join(map(str, grid.shape))} with {num_views} views needs about "
                         f"{_format_bytes(need)} on {device.name} but {_format_bytes(have)} is free: lower the "
                         "resolution or use fewer views")


def build_constraints(views: ViewSet, grid: Grid, hull_occupancy: np.ndarray, device: Device,
                      near_depth: np.ndarray, *, options: ConvexOptions) -> Constraints:
    """Blocks, domain and per-view constraint rays of every domain voxel."""
    wp = warp()
    from . import kernels as k

    dev = device.name
    if options.block_pixels is not None:
        block = np.full(len(views), int(options.block_pixels), np.int64)
    else:
        block = np.maximum(1, np.floor(pixels_per_voxel(views, grid, near_depth))).astype(np.int64)
    per_view = [block_status(m, int(b)) for m, b in zip(views.masks, block)]
    blocks_shape = np.array([[s.shape[1], s.shape[0]] for s in per_view], np.int64)
    counts_v = blocks_shape.prod(axis=1)
    block_offset = np.concatenate([[0], np.cumsum(counts_v)[:-1]]).astype(np.int64)
    status = np.concatenate([s.ravel() for s in per_view])
    object_blocks = np.flatnonzero(status == BLOCK_OBJECT)
    dropped = 0
    if options.constraint_fraction < 1.0:
        rng = np.random.default_rng(options.seed)
        keep = int(round(options.constraint_fraction * len(object_blocks)))
        drop = rng.permutation(object_blocks)[keep:]
        status[drop] = BLOCK_FREE
        dropped = len(drop)
    cams = upload_views(views, device).cameras
    blocks = _block_views(views, block, blocks_shape, block_offset, device)
    g2w = warp_mat44(grid.grid_to_world)
    dims = wp.vec3i(*grid.shape)
    status_d = wp.array(status, dtype=wp.uint8, device=dev)
    hull_d = wp.array(np.ascontiguousarray(hull_occupancy, np.uint8).ravel(), dtype=wp.uint8, device=dev)
    domain_d = wp.empty(grid.num_voxels, dtype=wp.uint8, device=dev)
    launch_slabs(k.domain_mask, (grid.num_voxels,), device,
                 lambda n0: [n0, hull_d, dims, g2w, len(views), cams, blocks, status_d, domain_d])
    domain = domain_d.numpy().reshape(grid.shape).astype(bool)
    dom_h = np.flatnonzero(domain.ravel()).astype(np.int32)
    if len(dom_h) == 0:
        raise InputError("the convex domain is empty: no visual-hull voxel avoids every view's certain "
                         "background (check the masks and the box)")
    _check_memory(device, len(views), len(dom_h), grid)
    dom = wp.array(dom_h, dtype=wp.int32, device=dev)
    members, ray_start = _ray_members(views, dom, dims, g2w, cams, blocks, status_d, block_offset, device)
    counts_h = np.diff(ray_start.numpy())
    kept = status == BLOCK_OBJECT
    stats = {
        "block_pixels": block.tolist(),
        "domain_voxels": int(len(dom_h)),
        "object_rays": int(np.count_nonzero(kept & (counts_h > 0))),
        # Object blocks no domain voxel projects into: no voxel can satisfy them.
        "object_rays_empty": int(np.count_nonzero(kept & (counts_h == 0))),
        "object_rays_dropped": int(dropped),
        "background_rays": int(np.count_nonzero(status == BLOCK_BACKGROUND)),
        "voxels_per_ray_mean": float(counts_h[kept & (counts_h > 0)].mean()) if np.any(kept & (counts_h > 0)) else 0.0,
    }
    return Constraints(device=device, grid=grid, block=block, blocks_shape=blocks_shape, block_offset=block_offset,
                       status=status, domain=domain, dom=dom, members=members, ray_start=ray_start, counts=counts_h,
                       cams=cams, stats=stats)


def _ray_members(views: ViewSet, dom, dims, g2w, cams, blocks, status_d, block_offset: np.ndarray, device: Device):
    """(members, ray_start): each certain-object block's domain voxels as one run of a flat
    array, by a counting sort of each view's voxel-to-block table in turn. A view's blocks come
    after the earlier views' in the flat block order, so its runs start where theirs end: one
    table is made and held at a time, and ``members`` is made for the most it can take, each
    domain voxel once per view (inside the hull nearly every one meets an object block in
    every view: 99 % of that on sample:cup at 128^3). Making each table twice, once to count
    and once to list, took half the constraints' time."""
    wp = warp()
    from . import kernels as k

    dev, n_dom, total = device.name, int(dom.shape[0]), int(status_d.shape[0])
    most = len(views) * n_dom
    if most >= 2 ** 31:
        raise InputError(f"the convex constraints may hold {most} voxel-ray pairs (each of {n_dom} domain voxels in "
                         f"each of {len(views)} views), more than a 32-bit index reaches: lower the resolution or "
                         "use fewer views")
    ray_of = wp.empty(n_dom, dtype=wp.int32, device=dev)
    counts = wp.zeros(total, dtype=wp.int32, device=dev)
    cursor = wp.empty(total, dtype=wp.int32, device=dev)
    members = wp.empty(max(most, 1), dtype=wp.int32, device=dev)
    start_h = np.zeros(total + 1, np.int64)
    bounds = np.append(np.asarray(block_offset, np.int64), total)
    for v in range(len(views)):
        b0, b1 = int(bounds[v]), int(bounds[v + 1])
        launch_slabs(k.assign_rays, (n_dom,), device,
                     lambda n0, v=v: [n0, v, dom, dims, g2w, cams, blocks, status_d, ray_of])
        wp.launch(k.count_ray_voxels, dim=n_dom, device=dev, inputs=[ray_of, counts])
        start_h[b0 + 1:b1 + 1] = start_h[b0] + np.cumsum(counts[b0:b1].numpy(), dtype=np.int64)
        wp.copy(cursor[b0:b1], wp.array(start_h[b0:b1].astype(np.int32), dtype=wp.int32, device=dev))
        wp.launch(k.list_ray_voxels, dim=n_dom, device=dev, inputs=[dom, ray_of, cursor, members])
    used = int(start_h[-1])
    return members[:max(used, 1)], wp.array(start_h.astype(np.int32), dtype=wp.int32, device=dev)


class Projector:
    """Projection of u onto the silhouette constraints, on the constraints' device."""

    def __init__(self, cons: Constraints, projection: str, *, cycles: int, thickness: float = 1.0):
        wp = warp()
        dev = cons.device.name
        self.cons = cons
        self.projection = projection
        self.cycles = cycles
        self.thickness = float(thickness)
        self.ray_kept = wp.zeros(len(cons.status), dtype=wp.float32, device=dev)
        self.box_kept = wp.zeros(cons.num_domain, dtype=wp.float32, device=dev)
        self.changed = wp.zeros(1, dtype=wp.int32, device=dev)  # set by a Dykstra step that moved anything
        self.cycles_run = 0  # Dykstra cycles run, over every call
        self._replays = {}  # per (u, Dykstra or not): a pass's launches as one CUDA graph
        # On the CPU, Dykstra's steps of rays sure to be met are skipped. A GPU steps every ray
        # (its pass replays as one graph of a launch per view; a skip there is untried).
        self.met = MetRays(cons) if projection == "euclidean" and MetRays.serves(cons) else None

    def _views(self, u, dykstra: int, check_cancel) -> None:
        wp = warp()
        from . import kernels as k

        c = self.cons
        if dykstra and self.met is not None:
            self.met.project_views(u, self.ray_kept, self.thickness, self.changed, check_cancel)
            return
        for v in range(c.num_views):
            if check_cancel is not None:
                check_cancel()
            t0, nr = c.view_rays(v)
            if nr == 0:
                continue
            inputs = [c.rays, u, c.members, c.ray_start, self.ray_kept, dykstra, self.thickness, self.changed]
            if c.device.is_cuda:
                wp.launch(k.project_rays_lanes, dim=(nr, k.PROJECT_LANES), device=c.device.name, inputs=[t0] + inputs,
                          block_dim=k.PROJECT_LANES)
            else:
                launch_slabs(k.project_rays, (nr,), c.device, lambda i0, t0=t0: [t0 + i0] + inputs, cost_per_item=64)

    def _box(self, u, dykstra: int) -> None:
        from . import kernels as k

        c = self.cons
        launch_slabs(k.box_project, (c.num_domain,), c.device,
                     lambda n0: [n0, u, c.dom, self.box_kept, dykstra, self.changed])

    def _pass(self, u, dykstra: int, check_cancel) -> None:
        """One projection onto every set: (Dykstra) the box, then each view's rays, noting in
        ``changed`` whether a kept increment moved; (iterative) the views, then the box."""
        if dykstra:
            self.changed.zero_()
            self._box(u, 1)
            if self.met is not None:
                self.met.note_moves(u)
            self._views(u, 1, check_cancel)
        else:
            self._views(u, 0, check_cancel)
            self._box(u, 0)

    def _run_pass(self, u, dykstra: int, check_cancel) -> None:
        if not self.cons.device.is_cuda:
            self._pass(u, dykstra, check_cancel)
            return
        # A pass is a launch per view: 32,000 launches in a 256^3 solve, whose Python cost was
        # 1.9 s of its 3.9 s on the H100 machine; replayed as a graph, cancel is heard per pass.
        if check_cancel is not None:
            check_cancel()
        key = (u.ptr, dykstra)
        if key not in self._replays:
            self._replays[key] = Replay(self.cons.device, lambda: self._pass(u, dykstra, None))
        self._replays[key]()

    def __call__(self, u, *, check_cancel=None) -> None:
        """Project ``u`` in place; ``check_cancel`` is called before each view's step on the CPU,
        each pass on a GPU (it raises to stop, leaving ``u`` part-way, which a cancelled run
        throws away)."""
        if self.projection == "iterative":
            self._run_pass(u, 0, check_cancel)
            return
        self.ray_kept.zero_()
        self.box_kept.zero_()
        for _ in range(self.cycles):
            self._run_pass(u, 1, check_cancel)
            self.cycles_run += 1
            # A cycle is a function of (u, the kept increments): one that moved none of them
            # leaves every later cycle nothing to do, so stopping gives the same u to the bit.
            if not self.changed.numpy()[0]:
                break


class MetRays:
    """The CPU's skip of Dykstra steps that would move nothing (the same u to the bit).

    In a solve nearly every object ray is met by a wide margin and keeps no increment, so its
    step only reads its voxels: on sample:cup at 128^3 (36 views) 99.9 % of the rays in every
    projection, their sums 1 or more above the thickness, while u moved by 3e-7 a voxel on
    average. Per ray, the slack (its sum less the thickness) after its last step is kept; per
    block of BLOCK_EDGE^3 voxels, a running bound on how far any of its voxels has moved since
    the solve began (the SOR sweeps' and the box's moves, measured before each pass's views;
    the rays' own steps, added as they move). A ray whose slack exceeds the moves of its
    voxels since its last step, as its blocks bound them, is still met: its step is skipped.
    A bound per block, not per voxel: a ray meets about an eighth as many blocks as voxels (14
    against 107 on that run), and the blocks' bounds stay in the core's first cache. On that
    run 1.3 % of the fine level's steps ran (the report's ``ray_steps_skipped``: 0.987)."""

    def __init__(self, cons: Constraints):
        wp = warp()
        from . import kernels as k

        self.cons = cons
        dev, device = cons.device.name, cons.device
        edge = int(k.BLOCK_EDGE)
        dims = np.asarray(cons.grid.shape, np.int64)
        blocks = -(-dims // edge)
        self.num_rays = int(cons.rays_offset[-1])
        dims_w, blocks_w = wp.vec3i(*dims.tolist()), wp.vec3i(*blocks.tolist())
        block_of = wp.empty(cons.grid.num_voxels, dtype=wp.int32, device=dev)
        launch_slabs(k.voxel_blocks, (cons.grid.num_voxels,), device, lambda n0: [n0, dims_w, blocks_w, block_of])
        run_count = wp.zeros(max(self.num_rays, 1), dtype=wp.int32, device=dev)
        none = wp.zeros(0, dtype=wp.int32, device=dev)
        slab_blocks = int(blocks[1] * blocks[2])
        inputs = lambda p0, start, runs: [p0, cons.rays, cons.members, cons.ray_start, block_of, slab_blocks, start,
                                          runs, run_count]
        launch_slabs(k.list_block_runs, (self.num_rays,), device, lambda p0: inputs(p0, run_count, none),
                     cost_per_item=64)
        start_h = np.zeros(self.num_rays + 1, np.int64)
        np.cumsum(run_count.numpy()[:self.num_rays], out=start_h[1:])
        self.run_start = wp.array(start_h.astype(np.int32), dtype=wp.int32, device=dev)
        self.runs = wp.empty(max(int(start_h[-1]), 1), dtype=wp.int32, device=dev)
        launch_slabs(k.list_block_runs, (self.num_rays,), device, lambda p0: inputs(p0, self.run_start, self.runs),
                     cost_per_item=64)
        # The domain voxels block by block, for the moves between two passes.
        dom = cons.dom.numpy().astype(np.int64)
        block_of_dom = block_of.numpy()[dom]  # on the CPU the array itself
        order = np.argsort(block_of_dom, kind="stable")
        active, first = np.unique(block_of_dom[order], return_index=True)
        as_i32 = lambda a: wp.array(np.ascontiguousarray(a, np.int32), dtype=wp.int32, device=dev)
        self.active = as_i32(active)
        self.block_dom_start = as_i32(np.append(first, len(dom)))
        self.dom_by_block = as_i32(dom[order])
        # The domain's u at the last pass, in dom_by_block order (the first pass steps every ray,
        # whatever the moves from these zeros).
        self.u_then = wp.zeros(len(dom), dtype=wp.float32, device=dev)
        self.block_moves = wp.zeros(int(blocks.prod()), dtype=wp.float64, device=dev)
        self.slack = wp.full(max(self.num_rays, 1), -1.0e30, dtype=wp.float32, device=dev)  # none met yet
        self.moves_then = wp.zeros(max(self.num_rays, 1), dtype=wp.float64, device=dev)
        self.moving = wp.zeros(max(self.num_rays, 1), dtype=wp.int32, device=dev)  # a step to take
        self.view_moving = wp.zeros(cons.num_views, dtype=wp.int32, device=dev)
        self.ray_view = as_i32(np.repeat(np.arange(cons.num_views), np.diff(cons.rays_offset)))
        self.steps = 0  # rays stepped, over every pass
        self.ray_passes = 0  # rays stepped or skipped

    @staticmethod
    def serves(cons: Constraints) -> bool:
        """On the CPU, a grid whose blocks a packed run can name (block * 256 + count < 2^31)."""
        from . import kernels as k

        blocks = -(-np.asarray(cons.grid.shape, np.int64) // int(k.BLOCK_EDGE))
        return not cons.device.is_cuda and int(blocks.prod()) < 2 ** 23

    def note_moves(self, u) -> None:
        """Before a pass's views: the moves of every domain voxel since the last pass into its
        block's bound."""
        from . import kernels as k

        launch_slabs(k.add_block_moves, (self.active.shape[0],), self.cons.device,
                     lambda t0: [t0, self.active, self.block_dom_start, self.dom_by_block, u, self.u_then,
                                 self.block_moves], cost_per_item=64)

    def project_views(self, u, kept, thickness: float, changed, check_cancel) -> None:
        """Dykstra's step of every view's rays in turn, those sure to be met skipped. The views
        up to the first whose step moves u go in one launch; that view's moves are made, and the
        views after it go again (in a solve's late passes a ray or two moves: a few launches a
        pass, not one a view, each of which cost about 0.3 ms on two cores before any work)."""
        wp = warp()
        from . import kernels as k

        c = self.cons
        dev = c.device.name
        offsets = c.rays_offset
        view_moving = self.view_moving.numpy()  # on the CPU the array itself
        first_view = 0
        while first_view < c.num_views:
            if check_cancel is not None:
                check_cancel()
            p0, p1 = int(offsets[first_view]), int(offsets[-1])
            if p1 <= p0:
                return
            view_moving[:] = 0
            launch_slabs(k.step_rays_unless_met, (p1 - p0,), c.device,
                         lambda i0: [p0 + i0, c.rays, self.ray_view, u, c.members, c.ray_start, kept, thickness,
                                     self.run_start, self.runs, self.block_moves, self.slack, self.moves_then,
                                     self.moving, self.view_moving], cost_per_item=16)
            later = np.flatnonzero(view_moving[first_view:])
            v = first_view + int(later[0]) if len(later) else c.num_views - 1
            self.steps += int(np.count_nonzero(self.moving.numpy()[p0:int(offsets[v + 1])]))
            self.ray_passes += int(offsets[v + 1]) - p0
            if len(later) == 0:
                return
            t0, nr = c.view_rays(v)
            wp.launch(k.move_rays, dim=nr, device=dev,
                      inputs=[t0, c.rays, u, c.members, c.ray_start, kept, thickness, changed, self.run_start, self.runs,
                              self.block_moves, self.slack, self.moves_then, self.moving])
            first_view = v + 1


def _regional_args(regional, device: Device) -> list:
    """(array, flag) as the kernels take an optional regional term."""
    if regional is None:
        return [warp().zeros(1, dtype=warp().float32, device=device.name), 0]
    return [regional, 1]


def energy(u, rho, grid: Grid, device: Device, regional=None, *, diffusivity_into=None, epsilon: float = 0.0,
           support=None) -> float:
    """sum rho |grad u| (mean of forward and backward differences, zero beyond the grid) of flat
    device fields, plus sum f u with a regional term ``regional`` (f). With ``diffusivity_into``
    (a flat device field) u's diffusivity for ``epsilon`` is written there in the same pass, as
    :func:`update_diffusivity` writes it. ``support`` (:func:`support_columns`): the voxels
    outside which u and its neighbours are 0 (None: every voxel); the diffusivity is written
    only inside."""
    return float(_energy_columns(u, rho, grid, device, regional, diffusivity_into, epsilon, support).numpy().sum())


def column_ranges(mask: np.ndarray, device: Device):
    """The (i, j) columns that hold voxels of ``mask``, each as (i * ny + j, first k, last k + 1)
    of them, as a device vec3i array."""
    wp = warp()
    nx, ny, nz = mask.shape
    by_column = np.asarray(mask, bool).reshape(nx * ny, nz)
    filled = np.flatnonzero(by_column.any(axis=1))
    first = np.argmax(by_column[filled], axis=1)
    end = nz - np.argmax(by_column[filled, ::-1], axis=1)
    columns = np.stack([filled, first, end], axis=1).astype(np.int32)
    return wp.array(columns.reshape(-1, 3), dtype=wp.vec3i, device=device.name)


def support_columns(grid: Grid, device: Device, domain: np.ndarray | None = None):
    """The columns the energy visits (:func:`column_ranges`): the domain's voxels and their six
    neighbours (u is 0 off the domain, so elsewhere every term is 0 and no SOR update reads the
    diffusivity), or every voxel without ``domain``. On sample:cup at 128^3 the columns hold
    0.79 M of the grid's 1.72 M voxels."""
    if domain is None:
        return column_ranges(np.ones(tuple(int(n) for n in grid.shape), bool), device)
    domain = np.asarray(domain, bool)
    return column_ranges(domain | touches(domain), device)


def _energy_columns(u, rho, grid: Grid, device: Device, regional, g, epsilon: float, support=None):
    """The energy's column sums on the device (not read back), and u's diffusivity into ``g``
    where it is given: one kernel holds both formulas."""
    wp = warp()
    from . import kernels as k

    columns = support if support is not None else support_columns(grid, device)
    out = wp.zeros(grid.shape[:2], dtype=wp.float64, device=device.name)
    dims = wp.vec3i(*grid.shape)
    extra = _regional_args(regional, device)
    g = g if g is not None else wp.empty(0, dtype=wp.float32, device=device.name)
    if columns.shape[0]:
        launch_slabs(k.energy_columns, (columns.shape[0],), device,
                     lambda t0: [t0, columns, u, rho, dims] + extra + [float(epsilon), g, out],
                     cost_per_item=int(grid.shape[2]))
    return out


@dataclass
class ConvexSolution:
    u: np.ndarray  # (nx, ny, nz) relaxed minimiser
    occupancy: np.ndarray  # thresholded at mu
    field: np.ndarray  # mu - u: negative inside
    mu: float
    rho: np.ndarray
    report: dict


@dataclass
class RedBlack:
    """The domain's voxels in the order red-black SOR visits them on one device.

    A GPU takes the red and the black voxels ((i + j + k) even / odd) as two lists of flat
    indices, a thread per voxel. The CPU takes the domain's (i, j) columns, each as (i * ny + j,
    first k, last k + 1) of its domain voxels, with the domain as bytes: a thread walks one
    column's voxels of a colour.
    """

    colours: tuple | None  # (red, black) device int32 lists, on a GPU
    columns: object | None  # device vec3i, on the CPU
    domain: object | None  # device uint8 over the grid, on the CPU


def colour_classes(domain: np.ndarray, device: Device) -> RedBlack:
    """The red and the black domain voxels as ``device``'s SOR half-sweeps read them
    (:class:`RedBlack`); a half-sweep updates one colour, whose voxels are never neighbours."""
    wp = warp()
    domain = np.asarray(domain, bool)
    nx, ny, nz = domain.shape
    if not device.is_cuda:
        return RedBlack(colours=None, columns=column_ranges(domain, device),
                        domain=wp.array(domain.ravel().view(np.uint8), dtype=wp.uint8, device=device.name))
    # The parity as a byte grid (broadcast sums): dividing every domain voxel's flat index back
    # into (i, j, k) took 0.3 s at 256^3.
    odd = ((np.arange(nx, dtype=np.uint8)[:, None, None] + np.arange(ny, dtype=np.uint8)[None, :, None]
            + np.arange(nz, dtype=np.uint8)[None, None, :]) & np.uint8(1)).astype(bool)
    return RedBlack(colours=tuple(wp.array(np.flatnonzero(domain & (odd == bool(c))).astype(np.int32),
                                           dtype=wp.int32, device=device.name) for c in (0, 1)),
                    columns=None, domain=None)


def sor_sweeps(u, g, order: RedBlack, grid: Grid, device: Device, *, omega: float, sweeps: int, regional=None,
               check_cancel=None) -> None:
    """Red-black SOR sweeps of (18) on flat device fields, clipped to [0, 1], in ``order``
    (:func:`colour_classes` of the domain); ``regional`` (f, optional) adds sum f u to the
    energy. ``check_cancel`` is called before each sweep."""
    wp = warp()
    from . import kernels as k

    dims = wp.vec3i(*grid.shape)
    extra = _regional_args(regional, device)
    for _ in range(sweeps):
        if check_cancel is not None:
            check_cancel()
        if order.columns is not None:
            for colour in (0, 1):
                if order.columns.shape[0]:
                    launch_slabs(k.sor_columns, (order.columns.shape[0],), device,
                                 lambda c0, colour=colour: [c0, order.columns, colour, order.domain, u, g, dims,
                                                            float(omega)] + extra, cost_per_item=int(grid.shape[2]))
            continue
        for voxels in order.colours:
            if voxels.shape[0]:
                launch_slabs(k.sor_update, (voxels.shape[0],), device,
                             lambda t0, voxels=voxels: [t0, voxels, u, g, dims, float(omega)] + extra)


def update_diffusivity(u, rho, g, grid: Grid, device: Device, *, epsilon: float, support=None) -> None:
    """u's diffusivity rho / |grad u|_epsilon into ``g`` (the energy's pass, its sums unread),
    inside ``support`` (as :func:`energy` takes it)."""
    _energy_columns(u, rho, grid, device, None, g, epsilon, support)


def ray_maxima(cons: Constraints, u) -> np.ndarray:
    """Per block, the largest u over its domain voxels (-1 for blocks without constraint)."""
    wp = warp()
    from . import kernels as k

    maxima = wp.empty(len(cons.status), dtype=wp.float32, device=cons.device.name)
    launch_slabs(k.ray_max, (len(cons.status),), cons.device,
                 lambda r0: [r0, u, cons.members, cons.ray_start, maxima])
    return maxima.numpy()


def solve(cons: Constraints, rho: np.ndarray, *, options: ConvexOptions, start: np.ndarray | None = None,
          clock=None, progress_span: tuple[float, float] = (0.0, 1.0), regional: np.ndarray | None = None) -> ConvexSolution:
    """Minimise the weighted TV energy over the silhouette-consistent set, then threshold.

    Parameters
    ----------
    cons : Constraints
    rho : (nx, ny, nz) float array in (0, 1]
        The photo-consistency map.
    options : ConvexOptions
    start : (nx, ny, nz) float array, optional
        Where the iteration starts (default the visual hull); clipped to [0, 1] and zero off the
        domain. The relaxed problem is convex: the start changes how soon the run stops and where
        an early stop lands, not the minimiser.
    clock : StageClock, optional
        Asked for cancellation and told the progress every outer iteration.
    progress_span : (start, end)
        The share of the whole run's progress bar this optimisation fills.
    regional : (nx, ny, nz) float array, optional
        A regional term f: the energy gains sum f u (f > 0 where the photos say empty). The set
        of silhouette-consistent u is unchanged, so Proposition 3 still holds.
    """
    wp = warp()
    grid, device = cons.grid, cons.device
    dev = device.name
    rho = np.asarray(rho, np.float32)
    if rho.shape != tuple(grid.shape):
        raise InputError(f"rho has shape {rho.shape}, the grid {tuple(grid.shape)}")
    rho_d = wp.array(rho.ravel(), dtype=wp.float32, device=dev)
    regional_d = None
    if regional is not None:
        regional = np.asarray(regional, np.float32)
        if regional.shape != tuple(grid.shape):
            raise InputError(f"regional has shape {regional.shape}, the grid {tuple(grid.shape)}")
        regional_d = wp.array(regional.ravel(), dtype=wp.float32, device=dev)
    # sum f u with f < 0 somewhere can be negative; the energies reported (and the gap) add
    # sum max(-f, 0), a constant, so that each is >= 0 as a cut's cost is.
    offset = float(np.maximum(-regional, 0.0).sum(dtype=np.float64)) if regional is not None else 0.0
    if start is None:
        start = cons.domain  # the visual hull less the background-projecting voxels
    start = np.asarray(start, dtype=np.float32)
    if start.shape != tuple(grid.shape):
        raise InputError(f"start has shape {start.shape}, the grid {tuple(grid.shape)}")
    u = wp.array(np.where(cons.domain, np.clip(start, 0.0, 1.0), 0.0).astype(np.float32).ravel(),
                 dtype=wp.float32, device=dev)
    g = wp.empty(grid.num_voxels, dtype=wp.float32, device=dev)
    colours = colour_classes(cons.domain, device)
    project = Projector(cons, options.projection, cycles=int(options.dykstra_cycles),
                        thickness=float(options.thickness_voxels))
    eps = float(options.epsilon_start or options.epsilon)
    # g holds the diffusivity of u for eps (the energy's pass writes it; an eps step rewrites it).
    support = support_columns(grid, device, cons.domain)
    trace = [energy(u, rho_d, grid, device, regional_d, diffusivity_into=g, epsilon=eps, support=support) + offset]
    converged = False
    best = (trace[0], -1)  # the lowest energy since epsilon last changed, and its iteration
    stalls = 0  # epsilon steps that ended by STALL_ITERATIONS
    epsilon_steps = []  # (epsilon, outer iterations done when it settled)
    # On a loaded CPU one outer iteration of a 96^3 grid took 0.4 s: Esc is heard within it too.
    check = clock.check_cancel if clock is not None else None
    # On a GPU the sweeps between two diffusivity updates replay as one graph.
    sweeps = Replay(device, lambda: sor_sweeps(u, g, colours, grid, device, omega=options.omega,
                                               sweeps=int(options.sweeps_per_update), regional=regional_d))
    for it in range(int(options.max_iterations)):
        if clock is not None:
            clock.check_cancel()
            a, b = progress_span
            clock.tell("optimize", a + (b - a) * it / options.max_iterations)
        if device.is_cuda:
            if check is not None:
                check()
            sweeps()
        else:
            sor_sweeps(u, g, colours, grid, device, omega=options.omega, sweeps=int(options.sweeps_per_update),
                       regional=regional_d, check_cancel=check)
        project(u, check_cancel=check)
        trace.append(energy(u, rho_d, grid, device, regional_d, diffusivity_into=g, epsilon=eps, support=support)
                     + offset)
        if trace[-1] < best[0]:
            best = (trace[-1], it)
        # The decay stops: one step changes the energy by less than the tolerance, or (where the
        # fixed point cycles instead: a coarse level of the carved box rose and fell by 0.1 % for
        # 360 updates) no step has lowered it for STALL_ITERATIONS.
        stalled = it - best[1] >= STALL_ITERATIONS
        if stalled or abs(trace[-2] - trace[-1]) <= options.tolerance * max(abs(trace[-2]), 1e-30):
            epsilon_steps.append((eps, it + 1))
            stalls += int(stalled)
            if eps <= options.epsilon * (1 + 1e-9):
                converged = True
                break
            eps = max(float(options.epsilon), eps * 0.1)
            if eps < options.epsilon * 1.001:  # a tenth at a time lands a rounding error off
                eps = float(options.epsilon)
            update_diffusivity(u, rho_d, g, grid, device, epsilon=eps, support=support)
            best = (trace[-1], it)
    if clock is not None:
        clock.check_cancel()
    maxima = ray_maxima(cons, u)
    constrained = (cons.status == BLOCK_OBJECT) & (cons.counts > 0)
    mu = float(min(maxima[constrained].min(), 0.5)) if np.any(constrained) else 0.5
    u_h = u.numpy().reshape(grid.shape)

    def binary_energy(level):
        occ = cons.domain & (u_h >= level)
        return occ, energy(wp.array(occ.ravel().astype(np.float32), dtype=wp.float32, device=dev), rho_d, grid, device,
                           regional_d, support=support) + offset

    occupancy, e_after = binary_energy(mu)
    closest = {"mu": mu, "after_threshold": e_after}
    if options.threshold == "lowest_energy":
        # Footnote 2: the silhouette-consistent thresholding of lowest energy, over levels <= mu.
        for level in mu * np.linspace(0.05, 1.0, 20)[:-1]:
            if clock is not None:  # twenty energies: together a good part of the stage
                clock.check_cancel()
            occ, e = binary_energy(float(level))
            if e < e_after:
                occupancy, e_after, mu = occ, e, float(level)
    e_before = trace[-1]
    report = {
        "projection": options.projection,
        "dykstra_cycles_run": project.cycles_run,
        # The CPU's Dykstra: the share of the rays' steps skipped as sure to be met (MetRays).
        "ray_steps_skipped": (1.0 - project.met.steps / project.met.ray_passes
                              if project.met is not None and project.met.ray_passes else None),
        "trace": trace,
        "iterations": len(trace) - 1,
        "converged": converged,
        "stalled": stalls,  # of the epsilon steps: ended without a lower energy for STALL_ITERATIONS
        "epsilon_settled": epsilon_steps,
        "before_threshold": e_before,
        "after_threshold": e_after,
        "gap": e_after / e_before if e_before > 0 else float("inf"),
        "mu": mu,
        "threshold": options.threshold,
        "closest_threshold": closest,
        "constraint_fraction": float(options.constraint_fraction),
        **cons.stats,
    }
    field = (mu - u_h).astype(np.float32)
    return ConvexSolution(u=u_h, occupancy=occupancy, field=field, mu=mu, rho=rho, report=report)


def resample(u: np.ndarray, source: Grid, target: Grid, device: Device) -> np.ndarray:
    """``u`` on grid ``source`` read trilinearly at the voxel centres of ``target`` (same box)."""
    wp = warp()
    from . import kernels as k

    u = np.ascontiguousarray(u, dtype=np.float32)
    if u.shape != tuple(source.shape):
        raise InputError(f"u has shape {u.shape}, its grid {tuple(source.shape)}")
    dev = device.name
    out = wp.empty(target.num_voxels, dtype=wp.float32, device=dev)
    fine_to_coarse = warp_mat44(np.linalg.inv(source.grid_to_world) @ target.grid_to_world)
    u_d = wp.array(u.ravel(), dtype=wp.float32, device=dev)
    launch_slabs(k.resample_trilinear, (target.num_voxels,), device,
                 lambda n0: [n0, u_d, wp.vec3i(*source.shape), wp.vec3i(*target.shape), fine_to_coarse, out])
    return out.numpy().reshape(target.shape)


# ---------------------------------------------------------------- plain reference


def reference_resample(u: np.ndarray, source: Grid, target: Grid) -> np.ndarray:
    from scipy.ndimage import map_coordinates

    g = source.to_grid(target.voxel_centers().reshape(-1, 3)) - 0.5
    g = np.clip(g, 0, np.array(source.shape) - 1)
    return map_coordinates(np.asarray(u, np.float64), g.T, order=1, mode="nearest").reshape(target.shape)


def _shifted(u: np.ndarray, axis: int, step: int) -> np.ndarray:
    """u at (index + step) along axis, zero beyond the grid."""
    out = np.zeros_like(u)
    src = [slice(None)] * 3
    dst = [slice(None)] * 3
    if step > 0:
        src[axis], dst[axis] = slice(step, None), slice(None, -step)
    else:
        src[axis], dst[axis] = slice(None, step), slice(-step, None)
    out[tuple(dst)] = u[tuple(src)]
    return out


def reference_diffusivity(u: np.ndarray, rho: np.ndarray, epsilon: float) -> np.ndarray:
    grad2 = sum((0.5 * (_shifted(u, a, 1) - _shifted(u, a, -1))) ** 2 for a in range(3))
    return rho / np.sqrt(grad2 + epsilon ** 2)


def reference_sor_half_sweep(u: np.ndarray, g: np.ndarray, domain: np.ndarray, colour: int, omega: float,
                             regional: np.ndarray | None = None) -> np.ndarray:
    """One colour of the red-black SOR update (18) with the kernels' boundary rule."""
    idx = np.indices(u.shape).sum(axis=0) % 2 == colour
    num = np.zeros_like(u, dtype=np.float64)
    den = np.zeros_like(u, dtype=np.float64)
    for a in range(3):
        for step in (1, -1):
            valid = _shifted(np.ones_like(u), a, step) > 0
            gj = np.where(valid, _shifted(g, a, step), g)
            w = 0.5 * (g + gj)
            num += w * _shifted(u, a, step)
            den += w
    if regional is not None:
        num = num - regional
    new = (1 - omega) * u + omega * np.where(den > 0, num / np.where(den > 0, den, 1), 0)
    out = u.astype(np.float64).copy()
    sel = idx & domain
    out[sel] = np.clip(new[sel], 0, 1)
    return out


def reference_energy(u: np.ndarray, rho: np.ndarray, regional: np.ndarray | None = None) -> float:
    forward = np.sqrt(sum((_shifted(u, a, 1) - u) ** 2 for a in range(3)))
    backward = np.sqrt(sum((u - _shifted(u, a, -1)) ** 2 for a in range(3)))
    extra = 0.0 if regional is None else float((regional * u).sum())
    return float((0.5 * rho * (forward + backward)).sum()) + extra


def reference_rays(views: ViewSet, grid: Grid, cons: Constraints) -> np.ndarray:
    """(V, n_dom) block of each domain voxel per view (-1: no constraint), projected in numpy."""
    dom = np.flatnonzero(cons.domain.ravel())
    centres = grid.voxel_centers(np.stack(np.unravel_index(dom, grid.shape), axis=1))
    P = views.projection_matrices()
    out = np.full((len(views), len(dom)), -1, np.int64)
    for v in range(len(views)):
        q = centres @ P[v, :, :3].T + P[v, :, 3]
        z = q[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            x, y = q[:, 0] / z, q[:, 1] / z
        w, h = views.image_sizes[v]
        ok = (z > 1e-9) & (x >= 0) & (y >= 0) & (x < w) & (y < h)
        b = int(cons.block[v])
        bw, bh = cons.blocks_shape[v]
        bx = np.minimum(np.where(ok, x, 0).astype(int) // b, bw - 1)
        by = np.minimum(np.where(ok, y, 0).astype(int) // b, bh - 1)
        flat = cons.block_offset[v] + by * bw + bx
        ok &= cons.status[flat] == BLOCK_OBJECT
        out[v, ok] = flat[ok]
    return out


def reference_project(u_dom: np.ndarray, rays: np.ndarray, projection: str, *, cycles: int,
                      thickness: float = 1.0) -> np.ndarray:
    """Numpy twin of :class:`Projector` on the compact domain values ``u_dom``."""
    u = u_dom.astype(np.float64).copy()
    total = int(rays.max(initial=-1)) + 1
    counts = np.zeros(total)
    for v in range(rays.shape[0]):
        ok = rays[v] >= 0
        counts += np.bincount(rays[v, ok], minlength=total)

    def views(kept):
        for v in range(rays.shape[0]):
            ok = rays[v] >= 0
            r = rays[v, ok]
            sums = np.bincount(r, weights=u[ok], minlength=total)
            q = kept if kept is not None else np.zeros(total)
            with np.errstate(divide="ignore", invalid="ignore"):
                a = np.where(counts > 0, np.maximum(0.0, (thickness - (sums - counts * q)) / counts), 0.0)
            present = np.zeros(total, bool)
            present[r] = True
            d = np.where(present & (counts > 0), a - q, 0.0)
            if kept is not None:
                kept[present & (counts > 0)] = a[present & (counts > 0)]
            u[ok] += d[r]

    if projection == "iterative":
        views(None)
        np.clip(u, 0, 1, out=u)
        return u
    ray_kept = np.zeros(total)
    box_kept = np.zeros_like(u)
    for _ in range(cycles):
        y = u - box_kept
        c = np.clip(y, 0, 1)
        box_kept = c - y
        u[:] = c
        views(ray_kept)
    return u


# ---------------------------------------------------------------- certified reference


@dataclass
class PrimalDualResult:
    """A Chambolle-Pock solve of the relaxed problem: the primal iterate, the energy of its
    projection onto the constraints (feasible: an upper bound on the relaxed minimum), the dual
    value (a lower bound on it), and what the primal iterate itself violates."""

    u: np.ndarray
    upper: float
    lower: float
    violation: float  # largest thickness - ray sum over the object rays, before the projection
    trace: list  # (iteration, upper, lower)

    @property
    def gap(self) -> float:
        return self.upper - self.lower


def _forward_diff(u: np.ndarray) -> np.ndarray:
    return np.stack([_shifted(u, a, 1) - u for a in range(3)], axis=-1)


def _backward_diff(u: np.ndarray) -> np.ndarray:
    return np.stack([u - _shifted(u, a, -1) for a in range(3)], axis=-1)


def _forward_diff_t(p: np.ndarray) -> np.ndarray:
    return sum(_shifted(p[..., a], a, -1) - p[..., a] for a in range(3))


def _backward_diff_t(q: np.ndarray) -> np.ndarray:
    return sum(q[..., a] - _shifted(q[..., a], a, 1) for a in range(3))


def reference_primal_dual(rho: np.ndarray, domain: np.ndarray, rays: np.ndarray, *, regional=None,
                          thickness: float = 1.0, iterations: int = 3000, report_every: int = 250,
                          projection_cycles: int = 20) -> PrimalDualResult:
    """The relaxed problem solved by a method whose convergence is certified, for small grids.

    Minimises :func:`reference_energy` (rho-weighted forward and backward difference norms, plus
    sum f u) over u in [0, 1] on ``domain`` (0 off it), subject to every object ray's sum >= 
    ``thickness``. Chambolle & Pock's primal-dual algorithm with Pock & Chambolle's diagonal
    preconditioning (alpha = 1) on K = (D+, D-, A), A the ray sums: the dual variables of the
    rays are the constraints' multipliers (<= 0). The dual value bounds the relaxed minimum from
    below; the primal iterate, projected onto the constraints (Dykstra, ``projection_cycles``),
    from above; their difference is the certificate.

    Parameters
    ----------
    rho, domain : (nx, ny, nz) arrays
    rays : (V, n_domain) int array
        Per view, the object ray (block) of each domain voxel in ``np.flatnonzero(domain)``
        order, -1 for none (:func:`reference_rays`).
    regional : (nx, ny, nz) array, optional
    """
    rho = np.asarray(rho, np.float64)
    dom = np.asarray(domain, bool)
    f = np.zeros(rho.shape) if regional is None else np.asarray(regional, np.float64)
    flat = np.flatnonzero(dom)
    rays = np.asarray(rays)
    total = int(rays.max(initial=-1)) + 1
    ok = rays >= 0
    voxel_of = np.broadcast_to(np.arange(len(flat)), rays.shape)[ok]
    ray_ids = rays[ok]
    length = np.bincount(ray_ids, minlength=total).astype(np.float64)
    present = length > 0

    def ray_sums(u):
        return np.bincount(ray_ids, weights=u.ravel()[flat][voxel_of], minlength=total)

    def ray_scatter(lam):
        out = np.zeros(rho.size)
        np.add.at(out, flat, np.bincount(voxel_of, weights=lam[ray_ids], minlength=len(flat)))
        return out.reshape(rho.shape)

    # Diagonal preconditioning: tau_n = 1 / (column sum of |K|), sigma_i = 1 / (row sum of |K|).
    per_voxel = np.zeros(rho.size)
    per_voxel[flat] = np.bincount(voxel_of, minlength=len(flat))
    tau = np.where(dom, 1.0 / (12.0 + per_voxel.reshape(rho.shape)), 0.0)
    sigma_grad = 0.5
    sigma_ray = np.where(present, 1.0 / np.maximum(length, 1.0), 0.0)
    radius = 0.5 * rho[..., None]

    def clip_ball(p):
        n = np.sqrt((p * p).sum(-1, keepdims=True))
        return p * np.minimum(1.0, radius / np.maximum(n, 1e-300))

    u = dom.astype(np.float64)
    u_bar = u.copy()
    p = np.zeros(rho.shape + (3,))
    q = np.zeros(rho.shape + (3,))
    lam = np.zeros(total)
    trace = []

    def bounds(u, p, q, lam):
        kt = _forward_diff_t(p) + _backward_diff_t(q) + ray_scatter(lam) + f
        lower = float(np.minimum(kt[dom], 0.0).sum() - thickness * lam[present].sum())
        feasible = np.zeros(rho.size)
        feasible[flat] = reference_project(u.ravel()[flat], rays, "euclidean", cycles=projection_cycles,
                                           thickness=thickness)
        upper = reference_energy(feasible.reshape(rho.shape), rho, f)
        return upper, lower, feasible.reshape(rho.shape)

    for it in range(1, int(iterations) + 1):
        p = clip_ball(p + sigma_grad * _forward_diff(u_bar))
        q = clip_ball(q + sigma_grad * _backward_diff(u_bar))
        lam = np.minimum(lam + sigma_ray * (ray_sums(u_bar) - thickness), 0.0)
        kt = _forward_diff_t(p) + _backward_diff_t(q) + ray_scatter(lam) + f
        u_new = np.where(dom, np.clip(u - tau * kt, 0.0, 1.0), 0.0)
        u_bar = 2.0 * u_new - u
        u = u_new
        if it % report_every == 0 or it == iterations:
            upper, lower, _ = bounds(u, p, q, lam)
            trace.append((it, upper, lower))
    upper, lower, feasible = bounds(u, p, q, lam)
    violation = float(np.maximum(thickness - ray_sums(u)[present], 0.0).max(initial=0.0))
    return PrimalDualResult(u=feasible, upper=upper, lower=lower, violation=violation, trace=trace)

"""Space Carving (Kutulakos & Seitz 2000, section 5): the photo hull, coloured, by multi-sweep.

A round sweeps a plane through the grid along the six principal directions (+x, -x, +y, -y,
+z, -z). On each plane, every surface voxel is judged from the cameras of its pyramidal beam
(Fig. 6) whose pixel under it no kept voxel of an earlier plane has marked; inconsistent voxels
are carved, kept voxels mark their pixels. The beams split the cameras into six disjoint sets,
so over one round each camera adds its colour to a voxel at most once; the running sums (sum,
sum of squares, count: eq. 2) carry across the round's sweeps, which replaces step 3 of the
multi-sweep algorithm (section 5.4). Rounds repeat until one carves nothing; the last round's
sums are then the colours of every camera that sees each voxel of the final shape.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from ...device import Device, RecordedSlabs, graphs_on, host_array_on, launch_slabs, warp, warp_mat44
from ...errors import InputError
from ...grid import Grid
from ...mesh import surface_voxels  # noqa: F401 (the sweeps' surface, as the tests read it)
from ...options import MethodOptions, option
from ...photo import deeper_than, seen_through_voxels
from ...resident import upload_views
from ...sampling import project_points
from ...viewset import BACKGROUND, OBJECT, ViewSet

# (axis, sign): the plane moves towards +axis (sign 1) or -axis (sign -1).
SWEEPS = ((0, 1), (0, -1), (1, 1), (1, -1), (2, 1), (2, -1))
CONSISTENCY = ("std", "chi2", "adaptive")
STARTS = ("hull", "box")
FOOTPRINT_SAMPLES = 8  # as kernels.carving.FOOTPRINT_SAMPLES
UNSEEN_COLOUR = (0.5, 0.5, 0.5)  # voxels no camera saw: no colour can be known (section 6.2)


@dataclass(frozen=True)
class CarvingOptions(MethodOptions):
    """Settings of Space Carving.

    ``threshold`` is the colours' standard deviation per channel (sRGB, 0-1) above which a voxel
    is carved. The paper used 6 % on the gargoyle and the hand; on our synthetic scenes 6 %
    carves everything (sample:sphere at 32^3 from 24 views of 320x240, sample:cup at 64^3 and
    128^3): a voxel cut by an edge holds two differently lit faces and each camera sees a
    different mix, one true voxel carved exposes the next, and the holes run through. Inside the
    cup, air voxels' colours differ about as much (std 0.10 at 64^3). sample:cup at 128^3 from
    36 views of 1024x768: 0.15 gives IoU 0.380 (hull 0.370) and loses no true voxel; 0.14 gives
    0.388 and loses 3 % of them, 0.13 gives 0.417 and loses 24 %; 0.1 carves the walls away
    (IoU 0.002), as 0.12 does at 96^3. (Those figures are of the paper's sweeps alone,
    ``cover_silhouettes=False``, ``consistency="std"``.)

    ``consistency``: "adaptive" (the default) adds to the threshold the footprints' own colour
    spread: a voxel whose footprint holds an edge or a texture stripe may differ by more. Beside
    "std" at 0.15, both with the cover test (64^3 from 36 views of 400x300 unless said): the NeRF
    lego's test-view silhouette IoU 0.971 against 0.949 (hull 0.987), one piece against six;
    the Middlebury dino at 96^3 0.984 against 0.983, one piece against three; sample:bowl two
    pieces against 15; sample:cup IoU 0.358 against 0.368 (hull 0.354). With ``consistency="chi2"`` the test is the likelihood
    ratio of eq. (1), lambda = (K - 1) sigma^2 / sigma_0^2 (summed over the three channels),
    against the chi-square quantile ``confidence`` with 3 (K - 1) degrees of freedom;
    ``sigma0`` is the sensor noise.

    ``min_cameras``: a voxel seen by fewer cameras is kept. Two, because one colour is always
    consistent with itself (the Lambertian check needs K = 2, section 2.2).

    ``cover_silhouettes``: Definition 2 of the paper asks every non-background pixel to be the
    projection of a point of the shape, so a voxel that is the last one left on an object pixel's
    ray belongs to every photo-consistent subset of the volume; keeping it keeps the photo hull.
    The sweeps alone do not ask it, and one wrongly carved voxel exposes the next: without it
    (std 0.15) the dino's mean silhouette IoU is 0.948 at 96^3 and the lego's test views 0.012
    at 64^3; with it 0.983 and 0.949.

    ``start``: "hull" carves the visual hull (masks used: a footprint's colour is the mean of
    its unmarked non-background pixels); "box" carves the whole box from the photos alone, the masks
    ignored, which segments the object from a background that changes between views
    (section 6.1).
    """

    method_name: ClassVar[str] = "space_carving"

    consistency: str = option("adaptive", choices=CONSISTENCY,
                              help="the colour test: standard deviation per channel (std), the likelihood "
                                   "ratio of eq. (1) (chi2), or the standard deviation against the threshold "
                                   "plus the footprints' own spread (adaptive)")
    threshold: float = option(0.15, low=0.0, low_open=True, shown=True, label="Color Threshold",
                              help="a voxel whose colours differ by more than this standard deviation (per "
                                   "channel, 0-1) between the cameras that see it is carved")
    sigma0: float = option(0.02, low=0.0, low_open=True, help="chi2: the sensor noise, per channel (0-1)")
    confidence: float = option(0.99, low=0.0, high=1.0, low_open=True, high_open=True,
                               help="chi2: the chi-square quantile a consistent voxel stays under")
    min_cameras: int = option(2, low=2, help="a voxel seen by fewer cameras is kept (one colour always agrees "
                                             "with itself)")
    start: str = option("hull", choices=STARTS, shown=True,
                        help="carve the visual hull (masks used), or the whole box from the photos alone")
    cover_silhouettes: bool = option(True,
                                     help="with masks, an inconsistent voxel that is the last one on an object "
                                          "pixel's ray is kept (Definition 2: every object pixel shows the shape)")
    # Not in the paper: the stereo's free space (photo-consistency's rays, which saw through the
    # hull voxels in front of their best NCC depth) as a second consistency test. A voxel that
    # this many views saw through shows them something behind it, whatever its colours; the
    # cover test still keeps the one an object pixel needs. On sample:cup at 128^3 the colours
    # alone cannot tell the cavity's air from its walls (see the README).
    free_space_views: float = option(3.0, low=0.0,
                                     help="with masks: voxels this many views' stereo rays saw through are "
                                          "inconsistent (0: colours alone, the paper's test)")
    free_space_factor: float = option(0.5, low=0.0, high=1.0,
                                      help="voxels the stereo saw through in the hull's skin are judged against "
                                           "this share of the threshold (or of sigma0)")
    free_space_skin_voxels: float = option(2.5, low=0.0,
                                           help="the hull's skin, in voxels: deeper voxels the stereo saw through "
                                                "are carved whatever their colours")
    max_rounds: int = option(50, low=1, help="rounds of six sweeps at most")
    # Not in the paper: cameras more than this angle off the shape's normal at a voxel (from its
    # 3x3x3 neighbourhood) do not judge it. A grazing camera sees the voxel through the
    # staircase of its neighbours, a point of the true surface a voxel or more away, and on
    # sample:cup at 64^3 the true shape itself is not photo-consistent with them at std 0.05.
    max_view_angle_deg: float = option(180.0, low=0.0, high=180.0,
                                       help="cameras further than this off the surface normal at a voxel do not "
                                            "judge it (180: every camera, the paper's test)")
    texture_factor: float = option(1.0, low=0.0,
                                   help="adaptive: how much of the footprints' own colour spread a voxel's "
                                        "colours may differ by, beyond the threshold")

    @property
    def uses_free_space(self) -> bool:
        """Whether the run needs the photo stage's free space (carving the hull, the option on)."""
        return self.start == "hull" and self.free_space_views > 0

    @property
    def min_cos(self) -> float:
        """The cosine the kernels compare against; -2 turns the normal test off."""
        return -2.0 if self.max_view_angle_deg >= 180.0 else float(np.cos(np.radians(self.max_view_angle_deg)))

    @property
    def test_scale(self) -> float:
        """What the kernels compare against: the threshold (std, adaptive) or sigma_0 (chi2)."""
        return float(self.sigma0 if self.consistency == "chi2" else self.threshold)


def chi2_limits(num_views: int, confidence: float) -> np.ndarray:
    """chi2_limits[K]: the ``confidence`` quantile of chi-square with 3 (K - 1) degrees of freedom,
    2 P^-1(df / 2, confidence) with P the regularised lower incomplete gamma function (what
    ``scipy.stats.chi2.ppf`` computes; importing scipy.stats took 0.9 s of a first run)."""
    from scipy.special import gammaincinv

    limits = np.zeros(num_views + 1, np.float32)
    k = np.arange(2, num_views + 1)
    limits[2:] = 2.0 * gammaincinv(1.5 * (k - 1), confidence)
    return limits


class CarvedVoxels:
    """The photo hull on the grid: occupancy and each kept voxel's colour statistics.

    The colour grids (``colour_sum``, ``colour_sq``: (nx, ny, nz, 3) float32 of the last round;
    ``colour_n``: (nx, ny, nz) int32, the cameras that saw each voxel in it) may be given as
    numpy arrays or as Warp arrays where the sweeps left them: on a GPU they stay there (at 368^3
    the three are 1.4 GB, and copying them to the host and back for the colours took most of
    a second), and each property brings its grid to the host the first time it is read."""

    def __init__(self, *, occupancy: np.ndarray, colour_sum, colour_sq, colour_n, report: dict):
        self.occupancy, self.report = occupancy, report
        self._grids = {"colour_sum": colour_sum, "colour_sq": colour_sq, "colour_n": colour_n}

    def _host(self, name: str) -> np.ndarray:
        grid = self._grids[name]
        if not isinstance(grid, np.ndarray):
            grid = self._grids[name] = grid.numpy()
        return grid

    @property
    def colour_sum(self) -> np.ndarray:
        return self._host("colour_sum")

    @property
    def colour_sq(self) -> np.ndarray:
        return self._host("colour_sq")

    @property
    def colour_n(self) -> np.ndarray:
        return self._host("colour_n")

    def on_device(self, name: str, device: Device, dtype):
        """Grid ``name`` as a Warp array on ``device``: the one the sweeps left there, or the
        host's (the CPU reads it in place; a GPU gets a copy)."""
        grid = self._grids[name]
        if not isinstance(grid, np.ndarray) and str(grid.device) == device.name:
            return grid
        return host_array_on(np.ascontiguousarray(self._host(name)), device, dtype)

    def mean_colours(self, indices: np.ndarray, *, device: Device | None = None) -> np.ndarray:
        """(n, 3) mean colour of the voxels at ``indices`` (n, 3), grey where no camera saw one.
        Only there: at 368^3 a grid of every voxel's mean is 0.6 GB, and filling it took 1.8 s.
        With ``device`` a kernel gathers them there; else numpy, the plain reference."""
        indices = np.asarray(indices, np.int64).reshape(-1, 3)
        if device is not None:
            return _mean_colours_on(self, indices, device)
        idx = tuple(indices.T)
        counts = self.colour_n[idx]
        means = np.empty((len(counts), 3), np.float32)
        means[...] = np.asarray(UNSEEN_COLOUR, np.float32)
        seen = counts > 0
        means[seen] = self.colour_sum[idx][seen] / counts[seen, None].astype(np.float32)
        return means


def _mean_colours_on(voxels: CarvedVoxels, indices: np.ndarray, device: Device) -> np.ndarray:
    from . import kernels as k

    wp = warp()
    out = wp.empty(len(indices), dtype=wp.vec3, device=device.name)
    if len(indices):
        idx_d = wp.array(indices.astype(np.int32), dtype=wp.vec3i, device=device.name)
        grids = [voxels.on_device("colour_n", device, wp.int32), voxels.on_device("colour_sum", device, wp.vec3)]
        launch_slabs(k.voxel_mean_colours, (len(indices),), device,
                     lambda i0: [i0, idx_d] + grids + [wp.vec3(*UNSEEN_COLOUR), out])
    return out.numpy()


class _SweepViews:
    """The views as the carving kernels read them, on one device."""

    def __init__(self, views: ViewSet, grid: Grid, device: Device, use_masks: bool):
        wp = warp()
        self.dv = upload_views(views, device)
        self.num_pixels = self.dv.num_pixels
        self.cam_grid_host = grid.to_grid(views.camera_centers())
        self.cam_grid = wp.array(self.cam_grid_host.astype(np.float32), dtype=wp.vec3, device=device.name)
        self.images = self.dv.images
        self.use_masks = int(use_masks)
        self.num_views = len(views)

    def sweep_cameras(self, grid: Grid, occupied_lo, occupied_hi):
        """The kernels' SweepCameras, the start's occupied voxels in [occupied_lo, occupied_hi)."""
        from . import kernels as k

        wp = warp()
        cams = k.SweepCameras()
        cams.g2w = warp_mat44(grid.grid_to_world)
        cams.w2g = warp_mat44(np.linalg.inv(grid.grid_to_world))
        cams.voxel_size = float(grid.voxel_size)
        cams.num_views = self.num_views
        cams.cameras, cams.cam_grid = self.dv.cameras, self.cam_grid
        cams.occupied_lo, cams.occupied_hi = wp.vec3i(*occupied_lo), wp.vec3i(*occupied_hi)
        return cams


def carve(views: ViewSet, grid: Grid, start: np.ndarray, device: Device, *, options: CarvingOptions,
          seen_through: np.ndarray | None = None, clock=None,
          progress_span: tuple[float, float] = (0.0, 1.0)) -> CarvedVoxels:
    """Carve ``start`` down to the photo hull of ``views``.

    Parameters
    ----------
    views : ViewSet
        With photos.
    grid : Grid
    start : (nx, ny, nz) bool array
        The initial volume (the visual hull, or the whole box); not changed.
    device : Device
    options : CarvingOptions
    seen_through : (nx, ny, nz) uint8 array, optional
        Voxels that stereo rays saw through (:func:`seen_through_classes`): SEEN_DEEP ones are
        inconsistent whatever their colours (carved once they are on the surface, unless the cover
        test keeps them), SEEN_SKIN ones judged against ``free_space_factor`` of the threshold.
    clock : StageClock, optional
        Asked for cancellation and told the progress after every sweep.
    progress_span : (start, end)
        The share of the whole run's progress bar the carving fills.

    Returns
    -------
    CarvedVoxels
    """
    if views.images is None:
        raise InputError("Space Carving needs the views' photos; this view set has masks only")
    start = np.asarray(start)
    if start.shape != tuple(grid.shape):
        raise InputError(f"start has shape {start.shape}, the grid {tuple(grid.shape)}")
    seen = _seen_through_grid(seen_through, grid)
    wp = warp()
    dev = device.name
    sv = _SweepViews(views, grid, device, use_masks=(options.start == "hull"))
    shape = tuple(int(n) for n in grid.shape)
    occupancy = wp.array(np.ascontiguousarray(start, dtype=bool).view(np.uint8), dtype=wp.uint8, device=dev)
    colour_sum = wp.zeros(shape, dtype=wp.vec3, device=dev)
    colour_sq = wp.zeros(shape, dtype=wp.vec3, device=dev)
    colour_texture = wp.zeros(shape, dtype=wp.float32, device=dev)
    colour_n = wp.zeros(shape, dtype=wp.int32, device=dev)
    seen_d = wp.array(seen, dtype=wp.uint8, device=dev)
    marks = wp.zeros(sv.num_pixels, dtype=wp.uint8, device=dev)
    cells = wp.zeros(max(shape[0] * shape[1], shape[1] * shape[2], shape[0] * shape[2]), dtype=wp.uint8, device=dev)
    carved = wp.zeros(len(SWEEPS), dtype=wp.int32, device=dev)  # per sweep of a round
    kept_lone = wp.zeros(len(SWEEPS), dtype=wp.int32, device=dev)
    cover = bool(options.cover_silhouettes and sv.use_masks)
    skip_hidden = int(skips_hidden_marks(device))
    limits = wp.array(chi2_limits(len(views), options.confidence), dtype=wp.float32, device=dev)
    from . import kernels as k

    mode = CONSISTENCY.index(options.consistency)
    start_lo, start_hi = _occupied_range(occupancy)
    cams = sv.sweep_cameras(grid, start_lo, start_hi)
    marking = wp.array(beam_views(sv.cam_grid_host, start_lo, start_hi), dtype=wp.uint8, device=dev)

    # On the CPU the plane's slabs run on several threads, where Warp's atomics lose counts:
    # there the host counts each plane's cells instead (a view of the same memory, no copy).
    cells_host = None if device.is_cuda else cells.numpy()
    host_carved, host_lone = np.zeros(len(SWEEPS), np.int64), np.zeros(len(SWEEPS), np.int64)

    no_list = wp.zeros(1, dtype=wp.int32, device=dev)
    occupied_cells = None  # per axis, the occupied voxels' cells plane by plane (CPU)
    listed_voxels = 0

    def sweep(s: int, axis: int, sign: int, lo, hi) -> None:
        marks.zero_()
        nb = shape[(axis + 1) % 3]
        n_cells = nb * shape[(axis + 2) % 3]
        plane = sweep_plane(axis, sign, 0, nb)
        # Every plane's launches differ only in the plane (the kernels' second input).
        listed = occupied_cells[axis] if occupied_cells is not None else None
        cell_list = listed.cells if listed is not None else no_list
        cost = len(views) * (OCCUPIED_CELL_COST if listed is not None else 1)
        test = RecordedSlabs(k.test_plane, (n_cells,), device, [
            plane, cams, occupancy, sv.dv.masks, sv.use_masks, sv.images, marks, mode, options.test_scale,
            float(options.texture_factor), options.min_cos, int(options.min_cameras), limits, colour_sum, colour_sq,
            colour_texture, colour_n, seen_d, float(options.free_space_factor), cells, cell_list, -1],
            cost_per_item=cost)
        cover_cells = RecordedSlabs(k.cover_object_pixels, (n_cells,), device, [
            plane, cams, occupancy, sv.dv.masks, cells, COVER_SHORTCUT, cell_list, -1], cost_per_item=cost)
        apply = RecordedSlabs(k.apply_plane, (n_cells,), device, [
            plane, cams, marking[s], cells, occupancy, marks, carved[s:s + 1], kept_lone[s:s + 1], skip_hidden,
            cell_list, -1], cost_per_item=cost)
        # The position of list_first among each kernel's inputs (its first row counted 0).
        test_first, cover_first, apply_first = len(test.inputs), len(cover_cells.inputs), len(apply.inputs)
        planes = range(lo[axis], hi[axis]) if sign > 0 else range(hi[axis] - 1, lo[axis] - 1, -1)
        for index in planes:
            plane = sweep_plane(axis, sign, index, nb)
            if listed is not None:
                # Only the plane's occupied cells launch: the others stay CELL_EMPTY.
                first, rows = int(listed.starts[index]), int(listed.starts[index + 1] - listed.starts[index])
                if rows == 0:
                    continue
                cells_host[:n_cells] = CELL_EMPTY
                test({1: plane, test_first: first}, rows=rows)
                if cover and np.any(cells_host[:n_cells] == CELL_CARVE):
                    cover_cells({1: plane, cover_first: first}, rows=rows)
                apply({1: plane, apply_first: first}, rows=rows)
            else:
                this_plane = {1: plane}
                test(this_plane)
                if cover and cover_by_view(device):
                    wp.launch(k.cover_object_pixels_by_view, dim=(n_cells, len(views)), device=dev,
                              inputs=[0, plane, cams, occupancy, sv.dv.masks, cells])
                elif cover and (cells_host is None or np.any(cells_host[:n_cells] == CELL_CARVE)):
                    # (On the CPU a plane without an inconsistent voxel skips the launch: in the late
                    # rounds most planes, and a launch on two threads costs 0.3 ms before any work.)
                    cover_cells(this_plane)
                apply(this_plane)
            if cells_host is not None:
                host_carved[s] += np.count_nonzero(cells_host[:n_cells] == CELL_CARVE)
                host_lone[s] += np.count_nonzero(cells_host[:n_cells] == CELL_LONE)

    # A sweep is hundreds of small launches; on a GPU their Python cost outweighs their work, so
    # each sweep is captured once as a CUDA graph (over the planes the start occupies: carving
    # only shrinks that range) and replayed every round.
    graphs = None
    if graphs_on(device):
        lo, hi = start_lo, start_hi
        graphs = []
        for s, (axis, sign) in enumerate(SWEEPS):
            with wp.ScopedCapture(device=dev, force_module_load=True) as capture:
                sweep(s, axis, sign, lo, hi)
            graphs.append(capture.graph)

    per_round, lone_per_round = [], []
    converged = False
    start_count = int(np.count_nonzero(start))
    for r in range(int(options.max_rounds)):
        colour_sum.zero_()
        colour_sq.zero_()
        colour_texture.zero_()
        colour_n.zero_()
        carved.zero_()
        kept_lone.zero_()
        host_carved[:], host_lone[:] = 0, 0
        if graphs is None:
            lo, hi = _occupied_range(occupancy)
        if lists_cells(device):
            occ_now = occupancy.numpy().view(bool).reshape(shape)
            occupied = int(np.count_nonzero(occ_now))
            # Carving only empties cells: the lists stay whole until enough of them are empty.
            if occupied_cells is None or occupied < RELIST_SHARE * listed_voxels:
                occupied_cells = [_PlaneCells.of(occ_now, axis, device) for axis in range(3)]
                listed_voxels = occupied
        for s, (axis, sign) in enumerate(SWEEPS):
            if clock is not None:
                clock.check_cancel()
                a, b = progress_span
                clock.tell("sweeps", a + (b - a) * min(1.0, (6 * r + s) / (6.0 * 4)))  # as if 4 rounds
            if graphs is None:
                sweep(s, axis, sign, lo, hi)
            else:
                wp.capture_launch(graphs[s])
        counts = [int(c) for c in (carved.numpy() if cells_host is None else host_carved)]
        per_round.append(counts)
        lone_per_round.append(int((kept_lone.numpy() if cells_host is None else host_lone).sum()))
        if sum(counts) == 0:
            converged = True
            break
    occ = occupancy.numpy().view(bool).reshape(shape)
    report = {
        "start": options.start,
        "consistency": options.consistency,
        "threshold": float(options.threshold),
        "texture_factor": float(options.texture_factor) if options.consistency == "adaptive" else None,
        "sigma0": float(options.sigma0) if options.consistency == "chi2" else None,
        "confidence": float(options.confidence) if options.consistency == "chi2" else None,
        "min_cameras": int(options.min_cameras),
        "cover_silhouettes": cover,
        # inconsistent voxels kept in the last round because an object pixel's ray held nothing else
        "kept_covering": lone_per_round[-1] if lone_per_round else 0,
        "start_voxels": start_count,
        # start voxels the stereo saw through: in the hull's skin, and deeper
        "seen_through_voxels": [int(np.count_nonzero((seen == c) & np.asarray(start, bool)))
                                for c in (SEEN_SKIN, SEEN_DEEP)],
        "kept_voxels": int(np.count_nonzero(occ)),
        "carved_voxels": int(sum(map(sum, per_round))),
        "per_sweep": per_round,  # per round: carved in the +x, -x, +y, -y, +z, -z sweeps
        "sweep_order": ["+x", "-x", "+y", "-y", "+z", "-z"],
        "rounds": len(per_round),
        "converged": converged,
        "seen_voxels": _seen_voxels(occupancy, colour_n, int(options.min_cameras), device),
    }
    if not device.is_cuda:  # the CPU's arrays are the host's: views, no copies
        colour_sum, colour_sq, colour_n = colour_sum.numpy(), colour_sq.numpy(), colour_n.numpy()
    return CarvedVoxels(occupancy=occ, colour_sum=colour_sum, colour_sq=colour_sq, colour_n=colour_n, report=report)


def _seen_voxels(occupancy, colour_n, min_cameras: int, device: Device) -> int:
    """Kept voxels seen by at least ``min_cameras`` cameras, counted where the grids are (one
    launch: on the CPU its atomics run on one thread)."""
    from . import kernels as k

    wp = warp()
    total = wp.zeros(1, dtype=wp.int32, device=device.name)
    wp.launch(k.count_seen_voxels, dim=tuple(occupancy.shape), device=device.name,
              inputs=[occupancy, colour_n, min_cameras, total])
    return int(total.numpy()[0])


def sweep_plane(axis: int, sign: int, index: int, nb: int):
    """The kernels' SweepPlane: plane ``index`` across ``axis``, swept towards ``sign``, ``nb``
    cells along its first in-plane axis."""
    from . import kernels as k

    plane = k.SweepPlane()
    plane.axis, plane.sign, plane.index, plane.nb = axis, sign, index, nb
    return plane


def lists_cells(device: Device) -> bool:
    """Whether a plane's launches run over its occupied cells alone (the CPU's): after the first
    rounds of sample:cup at 128^3 a sixth of the cells, the others empty voxels read across the
    grid's rows. The sweeps alone from the same start took 8.8-10.6 s against 9.9-11.3 s (three
    runs in turn, bench/results/space_carving_sweeps_listed_128-cpu-9345625-e7d0c70.jsonl). A GPU
    keeps its graphs of whole planes."""
    return not device.is_cuda


# The occupied cells are listed again once fewer than this share of the listed ones stay.
RELIST_SHARE = 0.9
# An occupied cell's work in a plane's launches, in cells of a plane's full scan (most of which
# read one empty voxel), for the choice of one thread or several: a listed plane of sample:cup at
# 128^3 holds about 2,600 cells, and on one thread a late round's apply launches took 0.56 s
# against 0.33 s on two.
OCCUPIED_CELL_COST = 16


@dataclass
class _PlaneCells:
    """The occupied voxels of a grid as the planes across one axis hold them: their plane cells
    (as kernels.plane_cell numbers them, ascending) plane by plane, plane p's from starts[p]."""

    cells: object  # device int32
    starts: np.ndarray  # (planes + 1,) int64

    @staticmethod
    def of(occupancy: np.ndarray, axis: int, device: Device) -> "_PlaneCells":
        b, c = (axis + 1) % 3, (axis + 2) % 3
        p, vc, vb = np.nonzero(occupancy.transpose(axis, c, b))  # by plane, then cell
        cells = (vc.astype(np.int64) * occupancy.shape[b] + vb).astype(np.int32)
        starts = np.searchsorted(p, np.arange(occupancy.shape[axis] + 1))
        return _PlaneCells(cells=warp().array(cells if len(cells) else np.zeros(1, np.int32), dtype=warp().int32,
                                              device=device.name), starts=starts)


def skips_hidden_marks(device: Device) -> bool:
    """Whether kept voxels hidden behind others skip marking their footprints
    (``kernels.hidden_behind_kept_voxels``): on the CPU, where marking the whole shape's footprints
    was most of a sweep's time (sample:cup at 128^3, 36 views of 1024x768: the sweeps 19.0 s
    against 21.9 s, the same voxels). On an H100 the test cost more than the marks it saved
    (Space Carving 368^3 x 16: the sweeps 5.19-5.42 s against 4.69-4.97 s)."""
    return not device.is_cuda


def cover_by_view(device: Device) -> bool:
    """Whether the cover test runs a thread per (cell, view) (a GPU's) or per cell (the CPU's)."""
    return device.is_cuda


SEEN_NONE, SEEN_SKIN, SEEN_DEEP = 0, 1, 2  # as kernels.carving's
# The CPU's cover test skips the walks of a view whose footprint's rays all meet voxels that
# stay beside the voxel (the same answer: tests.solver.test_carving).
COVER_SHORTCUT = 1
CELL_EMPTY, CELL_CARVE, CELL_LONE = 0, 2, 3  # as kernels.carving's
HIDDEN_REACH = 2  # as kernels.carving's


def beam_views(cam_grid: np.ndarray, lo, hi) -> np.ndarray:
    """(len(SWEEPS), V) uint8: 1 where view v can be in sweep s's beam for some voxel of the
    box of voxels ``lo`` .. ``hi`` (exclusive): the plane's side of it, and the sweep's axis the
    largest component of its direction from the voxel (as ``kernels.beam_axis``, ties kept).

    Only a beam view's marks are read (a voxel's colour in a sweep comes from its beam views),
    so a kept voxel marks its footprint in these views alone. The direction's components vary
    with independent coordinates of the voxel, so each is taken at its best for the beam apart:
    the view is in the beam somewhere exactly when it is there."""
    cam_grid = np.asarray(cam_grid, np.float64)
    lo_c = np.asarray(lo, np.float64) + 0.5  # voxel centres
    hi_c = np.asarray(hi, np.float64) - 0.5
    d_lo, d_hi = cam_grid - hi_c, cam_grid - lo_c  # each component's range over the box
    nearest_zero = np.where((d_lo <= 0) & (d_hi >= 0), 0.0, np.minimum(np.abs(d_lo), np.abs(d_hi)))
    out = np.zeros((len(SWEEPS), len(cam_grid)), np.uint8)
    for s, (axis, sign) in enumerate(SWEEPS):
        # The plane has passed the camera's side where d[axis] * sign < 0: |d[axis]| at its largest there.
        along = -d_lo[:, axis] if sign > 0 else d_hi[:, axis]
        others = [a for a in range(3) if a != axis]
        ok = (along > 0) & np.all(along[:, None] >= nearest_zero[:, others], axis=1)
        out[s] = ok
    return out


def seen_through_classes(free: np.ndarray, hull_occupancy: np.ndarray, options: CarvingOptions, *,
                         device: Device | None = None) -> np.ndarray:
    """Per voxel, SEEN_DEEP where ``free_space_views`` views saw through it (photo-consistency's
    free space) deeper than ``free_space_skin_voxels`` inside the hull, SEEN_SKIN where they did
    in that skin, else SEEN_NONE (uint8). ``device``: where the skin is measured (None: numpy)."""
    seen = seen_through_voxels(free, hull_occupancy, min_views=options.free_space_views, skin_voxels=0.0)
    deep = seen & deeper_than(hull_occupancy, options.free_space_skin_voxels, device=device)
    return np.where(deep, SEEN_DEEP, np.where(seen, SEEN_SKIN, SEEN_NONE)).astype(np.uint8)


def _seen_through_grid(seen_through, grid: Grid) -> np.ndarray:
    if seen_through is None:
        return np.zeros(tuple(grid.shape), np.uint8)
    seen = np.ascontiguousarray(seen_through, dtype=np.uint8)
    if seen.shape != tuple(grid.shape) or seen.max(initial=0) > SEEN_DEEP:
        raise InputError(f"seen_through must be a {tuple(grid.shape)} array of SEEN_NONE, SEEN_SKIN or SEEN_DEEP, "
                         f"got shape {seen.shape}")
    return seen


def _occupied_range(occupancy) -> tuple[list[int], list[int]]:
    """Per axis, [lo, hi): the planes that hold occupied voxels (planes outside need no sweep)."""
    occ = occupancy.numpy()
    lo, hi = [0, 0, 0], [0, 0, 0]
    for axis in range(3):
        rest = tuple(a for a in range(3) if a != axis)
        filled = np.flatnonzero(occ.any(axis=rest))
        if len(filled):
            lo[axis], hi[axis] = int(filled[0]), int(filled[-1]) + 1
    return lo, hi


# ---------------------------------------------------------------- output


def colours_at(points: np.ndarray, grid: Grid, voxels: CarvedVoxels, min_cameras: int = 1) -> np.ndarray:
    """Colour at world points: the trilinear mean of the colours of the kept, seen voxels among
    the eight around each point (grey where none of them was seen)."""
    return colour_lookup(grid, voxels, min_cameras)(points)


def colour_lookup(grid: Grid, voxels: CarvedVoxels, min_cameras: int = 1, *, device: Device | None = None):
    """:func:`colours_at` as a function of the points alone (a colour error drawn into every
    view asks it once per view). Each voxel's mean comes from its sums where a point needs it:
    no grid of means (0.6 GB at 368^3). With ``device`` the lookups run there (a Warp kernel;
    the grids go there once, and the CPU reads the host's in place); else numpy, the plain
    reference."""
    if device is None:
        return lambda points: _trilinear_seen(points, grid, voxels, min_cameras)
    wp = warp()
    from . import kernels as k

    dev = device.name
    grids = [host_array_on(np.ascontiguousarray(voxels.occupancy, bool).view(np.uint8), device, wp.uint8),
             voxels.on_device("colour_n", device, wp.int32), voxels.on_device("colour_sum", device, wp.vec3)]
    w2g = warp_mat44(np.linalg.inv(grid.grid_to_world))

    def lookup(points: np.ndarray) -> np.ndarray:
        points_d = wp.array(np.ascontiguousarray(points, np.float32).reshape(-1, 3), dtype=wp.vec3, device=dev)
        out = wp.empty(len(points_d), dtype=wp.vec3, device=dev)
        if len(points_d):
            launch_slabs(k.trilinear_seen_colours, (len(points_d),), device,
                         lambda p0: [p0, points_d, w2g] + grids + [int(min_cameras), wp.vec3(*UNSEEN_COLOUR), out])
        return out.numpy()

    return lookup


def _trilinear_seen(points: np.ndarray, grid: Grid, voxels: CarvedVoxels, min_cameras: int) -> np.ndarray:
    g = grid.to_grid(np.asarray(points, np.float64)) - 0.5
    base = np.floor(g).astype(np.int64)
    frac = g - base
    total = np.zeros((len(g), 3))
    weight = np.zeros(len(g))
    shape = np.array(grid.shape)
    for corner in range(8):
        off = np.array([(corner >> 0) & 1, (corner >> 1) & 1, (corner >> 2) & 1])
        idx = base + off
        w = np.prod(np.where(off, frac, 1 - frac), axis=1)
        inside = np.all((idx >= 0) & (idx < shape), axis=1)
        ii = tuple(np.where(inside[:, None], idx, 0).T)
        counts = voxels.colour_n[ii]
        ok = inside & voxels.occupancy[ii] & (counts >= min_cameras)
        w = np.where(ok, w + 1e-6, 0.0)  # a seen voxel counts even at zero trilinear weight
        means = np.where(counts[:, None] > 0, voxels.colour_sum[ii] / np.maximum(counts, 1)[:, None].astype(np.float32),
                         np.asarray(UNSEEN_COLOUR, np.float32))
        total += w[:, None] * means
        weight += w
    out = np.where(weight[:, None] > 0, total / np.maximum(weight, 1e-12)[:, None], np.array(UNSEEN_COLOUR))
    return np.clip(out, 0, 1).astype(np.float32)


# ---------------------------------------------------------------- numpy reference


def reference_carve(views: ViewSet, grid: Grid, start: np.ndarray, options: CarvingOptions,
                    seen_through: np.ndarray | None = None, *, skip_hidden: bool = True,
                    every_mark: bool = False) -> CarvedVoxels:
    """Voxel by voxel, in numpy: the same multi-sweep algorithm, for tests on small grids.
    ``skip_hidden``: as :func:`skips_hidden_marks` answers for the device compared with.
    ``every_mark``: kept voxels mark every view on the swept side, not only those whose marks a
    later voxel may read (the kernels' ``read_in_beam``): the same carving, more marks."""
    occ = np.array(start, dtype=bool)
    seen = _seen_through_grid(seen_through, grid)
    shape = occ.shape
    P = views.projection_matrices().astype(np.float32)
    cams = grid.to_grid(views.camera_centers()).astype(np.float32)
    focal = np.sqrt(views.K[:, 0, 0] * views.K[:, 1, 1]).astype(np.float32)  # as the Camera struct holds it
    use_masks = options.start == "hull"
    cover = bool(options.cover_silhouettes and use_masks)
    limits = chi2_limits(len(views), options.confidence)
    g2w = grid.grid_to_world.astype(np.float32)
    w2g = np.linalg.inv(grid.grid_to_world).astype(np.float32)
    R = views.world_to_cam[:, :3, :3]
    rays = np.einsum("vji,vjk->vik", R, np.linalg.inv(views.K)).astype(np.float32)
    centres = views.camera_centers().astype(np.float32)
    per_round, converged = [], False
    s_sum = np.zeros(shape + (3,))
    for _ in range(int(options.max_rounds)):
        s_sum = np.zeros(shape + (3,))
        s_sq = np.zeros(shape + (3,))
        s_tex = np.zeros(shape)
        s_n = np.zeros(shape, np.int32)
        counts = []
        kept_lone = 0
        for axis, sign in SWEEPS:
            marks = [np.zeros((h, w), bool) for w, h in views.image_sizes]
            carved = 0
            order = range(shape[axis]) if sign > 0 else range(shape[axis] - 1, -1, -1)
            for index in order:
                plane = [v for v in np.argwhere(occ) if v[axis] == index]
                decisions = []
                for v in plane:
                    if not _reference_is_surface(occ, v):
                        decisions.append((v, True))
                        continue
                    pg = v.astype(np.float32) + np.float32(0.5)
                    pw = g2w[:3, :3] @ pg + g2w[:3, 3]
                    normal = _reference_normal(occ, v)
                    for cam in range(len(views)):
                        d = cams[cam] - pg
                        if int(np.argmax(np.abs(d))) != axis or d[axis] * sign >= 0:
                            continue
                        if (options.min_cos > -1.0 and np.linalg.norm(normal) > 0
                                and normal @ (d / np.linalg.norm(d)) < options.min_cos):
                            continue
                        hit = _reference_pixel(P[cam], pw, views.image_sizes[cam])
                        if hit is None or marks[cam][int(hit[1]), int(hit[0])]:
                            continue
                        fp = _reference_footprint(hit, 0.5 * focal[cam] * grid.voxel_size / hit[2],
                                                  views.image_sizes[cam])
                        c, texture = _reference_colour(views.images[cam], views.masks[cam], use_masks, fp,
                                                       marks[cam], (int(hit[0]), int(hit[1])))
                        s_sum[tuple(v)] += c
                        s_sq[tuple(v)] += c * c
                        s_tex[tuple(v)] += texture
                        s_n[tuple(v)] += 1
                    scale = options.test_scale * (options.free_space_factor if seen[tuple(v)] == SEEN_SKIN else 1.0)
                    decisions.append((v, seen[tuple(v)] != SEEN_DEEP and _reference_consistent(
                        s_sum[tuple(v)], s_sq[tuple(v)], s_tex[tuple(v)], s_n[tuple(v)], options, limits, scale)))
                # as the kernels: the plane's inconsistent voxels all count as carved while judged
                stays = occ.copy()
                for v, keep in decisions:
                    stays[tuple(v)] = keep
                if cover:
                    lone = [not keep and _reference_leaves_pixel_bare(v, stays, views, grid, P, g2w, w2g, rays,
                                                                      centres, cams, focal) for v, keep in decisions]
                    kept_lone += sum(lone)
                    decisions = [(v, keep or bare) for (v, keep), bare in zip(decisions, lone)]
                for v, keep in decisions:
                    if not keep:
                        occ[tuple(v)] = False
                        carved += 1
                        continue
                    if not (skip_hidden and _reference_hidden(stays, v, axis, sign)):
                        _reference_mark(marks, v, axis, sign, views, grid, P, g2w, cams, focal, every_mark)
            counts.append(carved)
        per_round.append(counts)
        if sum(counts) == 0:
            converged = True
            break
    report = {"per_sweep": per_round, "rounds": len(per_round), "converged": converged,
              "kept_voxels": int(occ.sum()), "kept_covering": kept_lone}
    return CarvedVoxels(occupancy=occ, colour_sum=s_sum.astype(np.float32), colour_sq=s_sq.astype(np.float32),
                        colour_n=s_n, report=report)


def _reference_mark(marks: list[np.ndarray], v, axis: int, sign: int, views: ViewSet, grid: Grid, P, g2w, cams,
                    focal, every_mark: bool = False) -> None:
    """The apply kernel's marks of kept voxel ``v``: its footprint in every view on the swept side
    whose marks a later voxel may read (``kernels.read_in_beam``; ``marks``: per view an (H, W)
    array, set in place)."""
    pg = np.asarray(v).astype(np.float32) + np.float32(0.5)
    pw = g2w[:3, :3] @ pg + g2w[:3, 3]
    for cam in range(len(views)):
        if (cams[cam][axis] - pg[axis]) * sign >= 0:
            continue
        hit = _reference_pixel(P[cam], pw, views.image_sizes[cam])
        if hit is None:
            continue
        radius = 0.5 * focal[cam] * grid.voxel_size / hit[2]
        d = np.abs(cams[cam] - pg)
        if not every_mark and d[axis] - max(d[(axis + 1) % 3], d[(axis + 2) % 3]) < -(2.5 + 1.0 / max(radius, 1e-6)):
            continue
        x0, x1, y0, y1 = _reference_footprint(hit, radius, views.image_sizes[cam])
        marks[cam][y0:y1 + 1, x0:x1 + 1] = True


def _reference_hidden(stays: np.ndarray, v, axis: int, sign: int, reach: int = HIDDEN_REACH) -> bool:
    """The apply kernel's test: every voxel within ``reach`` of ``v`` on its plane and the
    ``reach`` planes before it stays (``stays``: the plane as judged, before the cover test), the
    block inside the grid."""
    v = np.asarray(v)
    if np.any(v - reach < 0) or np.any(v + reach >= stays.shape):
        return False
    lo, hi = v - reach, v + reach + 1
    if sign > 0:
        lo[axis], hi[axis] = v[axis] - reach, v[axis] + 1
    else:
        lo[axis], hi[axis] = v[axis], v[axis] + reach + 1
    return bool(stays[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]].all())


def _reference_leaves_pixel_bare(v, stays, views: ViewSet, grid: Grid, P, g2w, w2g, rays, centres, cams,
                                 focal) -> bool:
    """The cover kernel's test: whether carving ``v`` leaves an object pixel of its footprint (the
    pixel under its centre, the footprint's sampled pixels) in some view with no voxel of
    ``stays`` on its ray."""
    pg = v.astype(np.float32) + np.float32(0.5)
    pw = g2w[:3, :3] @ pg + g2w[:3, 3]
    for cam in range(len(views)):
        hit = _reference_pixel(P[cam], pw, views.image_sizes[cam])
        if hit is None:
            continue
        x0, x1, y0, y1 = _reference_footprint(hit, 0.5 * focal[cam] * grid.voxel_size / hit[2], views.image_sizes[cam])
        step = -(-max(x1 - x0 + 1, y1 - y0 + 1) // FOOTPRINT_SAMPLES)
        samples = [(px, py) for py in range(y0, y1 + 1, step) for px in range(x0, x1 + 1, step)]
        for px, py in [(int(hit[0]), int(hit[1]))] + samples:
            if views.masks[cam][py, px] != OBJECT:
                continue
            ray = rays[cam] @ np.array([px + 0.5, py + 0.5, 1.0], np.float32)
            p = w2g[:3, :3] @ (centres[cam] + ray * np.float32(hit[2])) + w2g[:3, 3]
            d = p - cams[cam]
            if not _reference_ray_meets(stays, v, p, d) and not _reference_ray_meets(stays, v, p, -d):
                return True
    return False


def _reference_ray_meets(stays: np.ndarray, v, p: np.ndarray, d: np.ndarray) -> bool:
    """Whether the half-line from ``p`` along ``d`` crosses a voxel of ``stays`` other than ``v``."""
    cur = np.floor(p).astype(np.int64)
    step = np.sign(d).astype(np.int64)
    with np.errstate(divide="ignore"):
        lo = cur.astype(np.float32)
        t_max = np.where(d > 0, (lo + np.float32(1) - p) / d, np.where(d < 0, (lo - p) / d, np.float32(1e30)))
        t_delta = np.where(d != 0, np.float32(1) / np.abs(d), np.float32(1e30)).astype(np.float32)
    for _ in range(sum(stays.shape) + 3):
        if np.any(cur < 0) or np.any(cur >= stays.shape):
            return False
        if tuple(cur) != tuple(v) and stays[tuple(cur)]:
            return True
        a = 0 if t_max[0] <= t_max[1] and t_max[0] <= t_max[2] else (1 if t_max[1] <= t_max[2] else 2)
        cur[a] += step[a]
        t_max[a] = t_max[a] + t_delta[a]
    return False


def _reference_normal(occ: np.ndarray, v: np.ndarray) -> np.ndarray:
    """The kernel's occupancy normal: the unit sum of the directions to the empty voxels around."""
    n = np.zeros(3)
    for off in np.ndindex(3, 3, 3):
        o = np.array(off) - 1
        w = v + o
        if np.any(w < 0) or np.any(w >= occ.shape) or not occ[tuple(w)]:
            n += o
    length = np.linalg.norm(n)
    return n / length if length > 0 else n


def _reference_is_surface(occ: np.ndarray, v: np.ndarray) -> bool:
    for axis in range(3):
        for step in (-1, 1):
            w = v.copy()
            w[axis] += step
            if w[axis] < 0 or w[axis] >= occ.shape[axis] or not occ[tuple(w)]:
                return True
    return False


def _reference_pixel(P: np.ndarray, pw: np.ndarray, size):
    u, y, z, front = project_points(P.astype(np.float64), pw[None].astype(np.float64), z_min=0.0)
    w, h = size
    if not front[0] or u[0] < 0 or y[0] < 0 or u[0] >= w or y[0] >= h:
        return None
    return float(u[0]), float(y[0]), float(z[0])


def _reference_footprint(hit, radius: float, size):
    u, y, _ = hit
    w, h = size
    x0 = min(int(np.ceil(u - radius - 0.5)), int(u))
    x1 = max(int(np.floor(u + radius - 0.5)), int(u))
    y0 = min(int(np.ceil(y - radius - 0.5)), int(y))
    y1 = max(int(np.floor(y + radius - 0.5)), int(y))
    return (int(np.clip(x0, 0, w - 1)), int(np.clip(x1, 0, w - 1)), int(np.clip(y0, 0, h - 1)),
            int(np.clip(y1, 0, h - 1)))


def _reference_colour(image: np.ndarray, mask: np.ndarray, use_masks: bool, fp, hidden: np.ndarray,
                      centre: tuple[int, int]) -> np.ndarray:
    """The kernel's footprint colour and texture (largest channel's variance): unmarked object
    pixels, else unmarked ones, else the centre. ``hidden`` (H, W) bool: the pixels kept voxels
    of earlier planes have marked."""
    x0, x1, y0, y1 = fp
    step = -(-max(x1 - x0 + 1, y1 - y0 + 1) // FOOTPRINT_SAMPLES)
    patch = image[y0:y1 + 1:step, x0:x1 + 1:step].reshape(-1, 3).astype(np.float64)
    open_ = ~hidden[y0:y1 + 1:step, x0:x1 + 1:step].ravel()
    obj = open_ & ((mask[y0:y1 + 1:step, x0:x1 + 1:step].ravel() != BACKGROUND) if use_masks else True)
    for chosen in (obj, open_):
        if chosen.any():
            return patch[chosen].mean(axis=0), float(max(patch[chosen].var(axis=0).max(), 0.0))
    return image[centre[1], centre[0]].astype(np.float64), 0.0


def _reference_consistent(s, q, texture, n, options: CarvingOptions, limits, scale: float) -> bool:
    """The kernel's test; ``scale`` is the threshold (std, adaptive) or sigma_0 (chi2) it applies."""
    if n < max(int(options.min_cameras), 2):
        return True
    var = np.maximum(q - s * s / n, 0.0) / (n - 1)
    if options.consistency == "std":
        return bool(var.max() <= scale ** 2)
    if options.consistency == "adaptive":
        return bool(var.max() <= (scale + options.texture_factor * np.sqrt(texture / n)) ** 2)
    return bool((n - 1) * var.sum() / max(scale ** 2, 1e-30) <= limits[n])

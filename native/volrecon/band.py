"""The visual hull's surface without a dense grid: 1024^3 and 2048^3 on one GPU.

The classification passes decide most finest cells (4 voxels on a side) outside or inside; the
level set is computed only at the undecided cells' voxels (the band), and marching cubes runs
only on the cubes whose corners differ in sign. Memory grows with the surface, not the volume:
per finest cell a status byte, a band slot and the views bit set, and 64 floats per band cell.
The mesh is the one :func:`volrecon.mesh.extract_surface` makes of the dense field, to rounding:
the same level set, the same outside padding past the grid, Warp's marching-cubes tables
instead of scikit-image's. Vertices are shared without sorting corners: each crossing edge
belongs to the listed cube at its lower end, found from a bit per cube of its owner.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import hull
from .device import Device, launch_slabs, warp, warp_mat44
from .grid import Grid
from .resident import upload_views
from .timing import StageClock
from .viewset import ViewSet

CELL = 4  # the finest cells' edge in voxels (hull.cell_sizes always ends at 4)


@dataclass
class Band:
    """The hull's band on a device: the status of every finest cell, the undecided ones' slots and
    their voxels' level set."""

    status: object  # wp.array uint8, every level's cells (the finest from finest_offset)
    finest_offset: int
    cells_shape: tuple[int, int, int]
    band_slot: object  # wp.array int32 per finest cell: its slot among the undecided cells, or -1
    band_cells: object  # wp.array int32: the undecided cells, in order
    values: object  # wp.array float32, 64 per undecided cell
    count: int  # undecided cells
    edge_views: object = None  # wp.array2d uint32: per finest cell, the views it still projects into
    _counted: tuple | None = None  # (grid, levels, the edge views' sum on the device) for the stats

    @property
    def stats(self) -> dict:
        """How much the coarse passes decided (:func:`hull.counted_hull_stats`). The sum they need
        is read from the device here, when asked, so that the hull's kernels and the mesh's run on
        without the host waiting for it between them."""
        grid, levels, total = self._counted
        return hull.counted_hull_stats(grid, self.count, int(total.numpy()[0]), levels)


def hull_band(views: ViewSet, grid: Grid, device: Device, clock: StageClock | None = None) -> Band:
    """Classify the grid's cells and compute the level set in the band (carving again at finer
    levels of detail when the hull's depth shows them needed, as :func:`hull.visual_hull` does)."""
    clock = clock or StageClock(device)
    with clock.stage("upload"):
        dv = upload_views(views, device)
    with clock.stage("prepare"):
        _, near, levels = hull.prepare_levels(views, grid, device)
        pyr = hull.build_pyramid(views, dv, levels)
    with clock.stage("carve"):
        band = _carve_band(dv, pyr, grid)
    seen_near = hull.device_blocks_near_depth(_occupied_cells(band, device), grid.grid_to_world, dv)
    if np.isfinite(seen_near).any():
        sharper = hull.sharper_levels(views, grid, near, levels, seen_near)
        if sharper is not None:
            near, levels = sharper
            with clock.stage("prepare"):
                pyr = hull.build_pyramid(views, dv, levels)
            with clock.stage("carve"):
                band = _carve_band(dv, pyr, grid)
    # Once, for the band kept: a recarve's first band needs none.
    band._counted = (grid, levels, _edge_views_sum(band, device))
    return band


def _carve_band(dv, pyr, grid: Grid) -> Band:
    wp = warp()
    from .kernels import band as k

    dev = dv.device.name
    status, level_offset, level_shape, edge_views = hull.classify(dv, pyr, grid)
    cells_shape = tuple(int(x) for x in level_shape[-1])
    n_cells = int(np.prod(cells_shape))
    finest_offset = int(level_offset[-1])
    flags = wp.empty(n_cells, dtype=wp.int32, device=dev)
    wp.launch(k.flag_band, dim=n_cells, device=dev, inputs=[status, finest_offset, flags])
    ends = wp.empty(n_cells, dtype=wp.int32, device=dev)
    wp.utils.array_scan(flags, ends, inclusive=True)
    (count,) = _read_entries((ends, n_cells - 1))
    band_cells = wp.empty(max(count, 1), dtype=wp.int32, device=dev)
    band_slot = wp.empty(n_cells, dtype=wp.int32, device=dev)
    wp.launch(k.list_band, dim=n_cells, device=dev, inputs=[flags, ends, band_cells, band_slot])
    values = wp.empty(max(count, 1) * CELL ** 3, dtype=wp.float32, device=dev)
    if count:
        launch_slabs(k.band_field, (count, CELL ** 3), dv.device,
                     lambda b0: [b0, band_cells, wp.vec3i(*cells_shape), wp.vec3i(*grid.shape), status, finest_offset,
                                 warp_mat44(grid.grid_to_world), float(grid.voxel_size), dv.num_views, pyr.cams,
                                 pyr.covers, pyr.coverage, edge_views, values],
                     cost_per_item=dv.num_views)
    return Band(status=status, finest_offset=finest_offset, cells_shape=cells_shape, band_slot=band_slot,
                band_cells=band_cells, values=values, count=count, edge_views=edge_views)


def _edge_views_sum(band: Band, device: Device):
    """The views the undecided cells still project into, summed over them (a device array of one)."""
    wp = warp()
    from .kernels import band as k

    total = wp.zeros(1, dtype=wp.int64, device=device.name)
    # One launch even on the CPU: its atomics are safe only so (a few ms over the band's cells).
    wp.launch(k.edge_views_sum, dim=band.count, device=device.name, inputs=[band.band_cells, band.edge_views, total])
    return total


def _occupied_cells(band: Band, device: Device) -> np.ndarray:
    """Which finest cells hold an occupied voxel (device, uint8 of cells_shape)."""
    wp = warp()
    from .kernels import band as k

    n_cells = int(np.prod(band.cells_shape))
    occupied = wp.empty(n_cells, dtype=wp.uint8, device=device.name)
    wp.launch(k.occupied_cells, dim=n_cells, device=device.name,
              inputs=[band.status, band.finest_offset, band.band_slot, band.values, occupied])
    return occupied.reshape(band.cells_shape)


def band_surface(band: Band, grid: Grid, device: Device, *, keep_on_device: bool = False):
    """The hull's surface from its band: (vertices (n, 3) float32 world, faces (m, 3) int32),
    closed and facing outward; device arrays with ``keep_on_device``."""
    wp = warp()
    empty_field = wp.empty((0, 0, 0), dtype=wp.float32, device=device.name)
    return _marching_cubes(grid, device, band.cells_shape, band.status, band.finest_offset, band.band_slot,
                           band.values, empty_field, keep_on_device)


def dense_surface(field, grid: Grid, device: Device, *, keep_on_device: bool = False):
    """The zero level of a level set on the whole grid (a device array or numpy, negative inside),
    outside past the grid's end: what :func:`volrecon.mesh.extract_surface` makes on the host, made
    on ``device`` (Warp's marching cubes on the cubes whose corners differ in sign)."""
    wp = warp()
    dev = device.name
    if not isinstance(field, wp.array):
        field = wp.array(np.ascontiguousarray(field, dtype=np.float32), dtype=wp.float32, device=dev)
    cells_shape = tuple(-(-n // CELL) for n in grid.shape)
    none_u8 = wp.empty(0, dtype=wp.uint8, device=dev)
    none_i32 = wp.empty(0, dtype=wp.int32, device=dev)
    none_f32 = wp.empty(0, dtype=wp.float32, device=dev)
    return _marching_cubes(grid, device, cells_shape, none_u8, 0, none_i32, none_f32, field, keep_on_device)


def _marching_cubes(grid: Grid, device: Device, cells_shape, status, finest_offset: int, band_slot, values, dense,
                    keep_on_device: bool):
    wp = warp()
    from .kernels import band as k

    dev = device.name
    owners = tuple(-(-(n + 1) // CELL) for n in grid.shape)  # first corners -1 .. n - 1 on each axis
    args = [wp.vec3i(*grid.shape), wp.vec3i(*cells_shape), status, int(finest_offset), band_slot, values, dense]
    crossing = wp.empty(owners, dtype=wp.uint64, device=dev)
    ends = wp.empty(owners, dtype=wp.int32, device=dev)
    counts = wp.empty(owners, dtype=wp.int32, device=dev)
    tables = _marching_cubes_tables(dev)
    # A GPU counts and lists the owners with crossing cubes by atomics; the CPU's slabs share no
    # atomics, and numpy lists them from the host's array.
    tally = wp.zeros(2 if device.is_cuda else 0, dtype=wp.int32, device=dev)
    launch_slabs(k.owned_cubes, owners, device, lambda o0: [o0] + args + [crossing, counts, tally], cost_per_item=8)
    wp.utils.array_scan(counts.flatten(), ends.flatten(), inclusive=True)
    del counts
    # The cubes' total and (on a GPU) the owners that hold any, in one read.
    total, *n_listed = _read_entries((ends.flatten(), ends.size - 1), *([(tally, 0)] if device.is_cuda else []))
    if total == 0:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32)
    if device.is_cuda:
        listed = wp.empty(n_listed[0], dtype=wp.int32, device=dev)
        wp.launch(k.list_owners, dim=int(np.prod(owners)), device=dev, inputs=[crossing.flatten(), tally, listed])
    else:
        listed = wp.array(np.flatnonzero(crossing.numpy()).astype(np.int32), dtype=wp.int32, device=dev)
    cubes = wp.empty(total, dtype=wp.vec3i, device=dev)
    corner_values = wp.empty(8 * total, dtype=wp.float32, device=dev)
    own_vertices = wp.empty(total, dtype=wp.int32, device=dev)
    triangles = wp.empty(total, dtype=wp.int32, device=dev)
    launch_slabs(k.listed_owner_cubes, (len(listed), 64), device,
                 lambda l0: [l0, listed] + args + [crossing, ends, cubes, corner_values, tables["case_tri_range"],
                                                   own_vertices, triangles],
                 cost_per_item=8)
    vertex_ends = wp.empty(total, dtype=wp.int32, device=dev)
    triangle_ends = wp.empty(total, dtype=wp.int32, device=dev)
    wp.utils.array_scan(own_vertices, vertex_ends, inclusive=True)
    wp.utils.array_scan(triangles, triangle_ends, inclusive=True)
    del own_vertices, triangles
    n_vertices, n_triangles = _read_entries((vertex_ends, total - 1), (triangle_ends, total - 1))
    vertices = wp.empty(n_vertices, dtype=wp.vec3, device=dev)
    indices = wp.empty(3 * n_triangles, dtype=wp.int32, device=dev)
    launch_slabs(k.emit_mesh, (total,), device,
                 lambda c0: [c0, cubes, corner_values, crossing, ends, vertex_ends, triangle_ends,
                             tables["case_tri_range"], tables["tri_edges"], tables["edge_owner"], tables["edge_axis"],
                             warp_mat44(grid.grid_to_world), vertices, indices],
                 cost_per_item=16)
    faces = indices.reshape((-1, 3))
    if keep_on_device:
        return vertices, faces
    return vertices.numpy().astype(np.float32), np.ascontiguousarray(faces.numpy(), dtype=np.int32)


def _read_entries(*entries) -> list[int]:
    """The int32 entries ``(array, index)`` of 1-D device arrays, read back in one copy: each read
    waits for the device, so the counts a step needs come back together."""
    wp = warp()
    out = wp.empty(len(entries), dtype=wp.int32, device=entries[0][0].device)
    for slot, (array, index) in enumerate(entries):
        wp.copy(out, array, slot, int(index), 1)
    return [int(x) for x in out.numpy()]


_MC_TABLES: dict = {}


def _marching_cubes_tables(dev: str) -> dict:
    """Warp's marching-cubes tables on ``dev``, and per cube edge the cube that owns its vertex
    (the offset of the edge's lower end) and its axis."""
    if dev not in _MC_TABLES:
        wp = warp()
        import warp.geometry as wg

        mc = wg.IsoSurfaceMarchingCubes
        corners = np.array(mc.CUBE_CORNER_OFFSETS, np.int32)
        owner, axis = [], []
        for a, b in mc.EDGE_TO_CORNERS:
            step = corners[b] - corners[a]
            axis.append(int(np.flatnonzero(step)[0]))
            owner.append(np.minimum(corners[a], corners[b]))
        _MC_TABLES[dev] = {
            "case_tri_range": wp.array(np.array(mc.CASE_TO_TRI_RANGE, np.int32), dtype=wp.int32, device=dev),
            "tri_edges": wp.array(np.array(mc.TRI_LOCAL_INDICES, np.int32), dtype=wp.int32, device=dev),
            "edge_owner": wp.array(np.array(owner, np.int32), dtype=wp.vec3i, device=dev),
            "edge_axis": wp.array(np.array(axis, np.int32), dtype=wp.int32, device=dev),
        }
    return _MC_TABLES[dev]


def hull_surface(views: ViewSet, grid: Grid, device: Device, clock: StageClock | None = None):
    """The visual hull's surface, no dense grid made: (vertices, faces, band stats)."""
    clock = clock or StageClock(device)
    band = hull_band(views, grid, device, clock)
    with clock.stage("mesh"):
        vertices, faces = band_surface(band, grid, device)
    return vertices, faces, band.stats

"""The volumetric graph cut for cameras all around an object: the minimal rho-weighted closed
surface inside the visual hull, cut by :mod:`.maxflow`."""

from __future__ import annotations

import numpy as np

from ...device import Device
from ...errors import InputError
from ...photo import free_space_cost, hull_area_per_voxel
from ...timing import cancel_check_of
from .height_field import GraphCutOptions


def volumetric_cut(rho: np.ndarray, hull_occupancy: np.ndarray, *, options: GraphCutOptions, device: Device,
                   clock=None, free: np.ndarray | None = None):
    """The minimal rho-weighted surface around the object, for cameras all around it.

    Nodes are voxels; each 6-neighbour pair is joined by the mean rho of its two voxels (the
    face's area is one voxel face), so the cut runs where the photos agree. Voxels outside the
    visual hull are tied to the sink. Towards the source, ``balloon`` ties every hull voxel (an
    inflating pressure against the surface's cost, relative to the hull's area per voxel), or
    ``core`` ties the hull voxels deeper than ``core_voxels`` inside it. With
    ``free_space_weight``, ``free`` (views that saw through each voxel) ties hull voxels deeper
    than ``free_space_skin_voxels`` to the sink.

    Returns
    -------
    occupancy : (nx, ny, nz) bool
        The source side.
    report : dict
    """
    from scipy.ndimage import distance_transform_edt

    from .maxflow import GridGraph, min_cut

    hull_occ = np.asarray(hull_occupancy, bool)
    rho = np.asarray(rho, np.float64)
    shape = hull_occ.shape
    source = np.zeros((1,) + shape)
    sink = np.where(hull_occ, 0.0, np.inf)[None]
    area_per_voxel = hull_area_per_voxel(hull_occ)
    charged = 0
    if options.free_space_weight > 0:
        if free is None:
            raise InputError("the free-space term needs the photo stage's free-space grid")
        cost = free_space_cost(free, hull_occ, weight=options.free_space_weight,
                               skin_voxels=options.free_space_skin_voxels, device=device)
        sink[0] = np.where(hull_occ, cost, sink[0])
        charged = int(np.count_nonzero(cost))
    if options.volumetric_source == "balloon":
        per_voxel = float(options.balloon) * area_per_voxel
        source[0] = np.where(hull_occ, per_voxel, 0.0)
    else:
        depth = distance_transform_edt(hull_occ)
        core = depth > float(options.core_voxels)
        if not core.any():
            raise InputError(f"no hull voxel lies deeper than core_voxels={options.core_voxels}: lower it or "
                             "raise the resolution")
        source[0] = np.where(core, np.inf, 0.0)
    g = GridGraph(shape, 1, source, sink)
    for axis in range(3):
        offset = tuple(int(a == axis) for a in range(3))
        g.add_edges(0, 0, offset, 0.5 * (rho + np.roll(rho, -1, axis=axis)))
    cut = min_cut(g, engine=options.engine, device=device,
                  check_cancel=cancel_check_of(clock))
    occupancy = cut.source_side[0] & hull_occ
    report = {"formulation": "volumetric", "source": options.volumetric_source, "flow": cut.flow,
              "engine": cut.engine, "cut_seconds": cut.seconds, "kept_voxels": int(occupancy.sum()),
              "hull_voxels": int(hull_occ.sum())}
    if options.free_space_weight > 0:
        report["free_space_weight"] = float(options.free_space_weight)
        report["free_space_voxels"] = charged
    if options.volumetric_source == "balloon":
        report["balloon"] = float(options.balloon)
        report["balloon_per_voxel"] = per_voxel
    else:
        report["core_voxels"] = float(options.core_voxels)
    return occupancy, report

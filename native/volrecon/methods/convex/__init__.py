"""Convex silhouette and stereo fusion (Kolev & Cremers 2011): the minimum of a photo-consistency
weighted TV energy over the convex set of silhouette-consistent shapes."""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import ClassVar

import numpy as np

from ... import hull as visual_hull
from ...errors import InputError
from ...grid import make_grid
from ...mesh import surface_field
from ...photo import (PhotoOptions, free_space_cost, hull_area_per_voxel, photo_consistency, pooled_photo,
                      rho_from_votes)
from ...timing import StageClock
from .. import memory_model
from ..base import Method, MethodResult, RunContext, RunPlan, StageMemory, option
from .solver import ConvexOptions, build_constraints, resample, solve

COARSEST_RESOLUTION = 16  # no coarse-to-fine level is solved on fewer voxels along the box


@dataclass(frozen=True)
class Options(ConvexOptions, PhotoOptions):
    """The optimisation's settings (:class:`ConvexOptions`), the photo-consistency map's
    (:class:`~volrecon.photo.PhotoOptions`), and ``rho``: a precomputed photo-consistency map on
    this grid (skips the photo stage and any coarse-to-fine level)."""

    method_name: ClassVar[str] = "convex"

    rho: np.ndarray | None = option(None, kind="array", help="a precomputed photo-consistency map on the grid")

    def _check(self) -> None:
        ConvexOptions._check(self)
        PhotoOptions._check(self)
        if self.rho is not None:
            rho = np.asarray(self.rho, dtype=np.float32)
            if rho.ndim != 3:
                raise InputError(f"convex option rho must be a 3-D array on the grid, got shape {rho.shape}")
            if not np.all((rho > 0) & (rho <= 1)):
                raise InputError("rho must lie in (0, 1] everywhere")
            object.__setattr__(self, "rho", rho)


class ConvexFusion(Method):
    name = "convex"
    label = "Convex"
    description = ("Silhouette-consistent minimal surface weighted by photo-consistency (Kolev & Cremers): "
                   "recovers concavities the silhouettes miss")
    Options = Options
    why_photos = "its photo-consistency map compares them"
    stages = ("photo", "coarse", "constraints", "optimize")

    def needs_photos_for(self, options) -> bool:
        return options.rho is None  # a precomputed photo-consistency map stands in for the photos

    def memory(self, plan: RunPlan, options, *, fill: float = 1.0) -> StageMemory:
        return memory_model.stages("convex", plan, fill)

    def run(self, ctx: RunContext, options) -> MethodResult:
        if options.rho is not None and options.rho.shape != tuple(ctx.grid.shape):
            raise InputError(f"rho has shape {options.rho.shape} but resolution {max(ctx.grid.shape)} gives a "
                             f"{'x'.join(map(str, ctx.grid.shape))} grid")
        sol, report = _fuse(ctx.views, ctx.grid, ctx.device, ctx.clock, ctx.hull, options)
        # The mesh is the kept voxels' level set, with the hull's smooth field where they meet the
        # hull: mu - u is quantised to voxels at the silhouettes (the Middlebury dino at 96^3 lost
        # 0.011 of its mean silhouette IoU to it, though Proposition 3 held).
        return MethodResult(field=surface_field(sol.occupancy, ctx.hull.field, device=ctx.device),
                            occupancy=sol.occupancy,
                            report=report)


def _fuse(views, grid, dev, clock, hull_field, options, photo=None):
    """Photo-consistency, constraints and optimisation on top of the visual hull. ``photo``:
    (votes, free space) on this grid, pooled from a finer level's photo map (no photo stage)."""
    near = hull_field.near_depth
    rho = options.rho
    photo_stats, regional, votes, free = None, None, None, None
    if rho is None:
        with clock.stage("photo"):
            if photo is None:
                pm = photo_consistency(views, grid, hull_field.occupancy, dev, near, options=options,
                                       check_cancel=clock.check_cancel)
                rho, votes, free, photo_stats = pm.rho, pm.votes, pm.free, pm.stats
            else:
                votes, free = photo
                rho = rho_from_votes(votes, mu=options.photo_mu, spread_voxels=options.spread_voxels)
            if options.free_space_weight > 0:
                regional = free_space_cost(free, hull_field.occupancy, weight=options.free_space_weight,
                                           skin_voxels=options.free_space_skin_voxels, device=dev)
                regional -= options.balloon * hull_area_per_voxel(hull_field.occupancy) * hull_field.occupancy
    start, coarse = None, None
    if options.coarse_levels > 0 and votes is not None and max(grid.shape) // 2 >= COARSEST_RESOLUTION:
        with clock.stage("coarse"):
            start, coarse = _coarse_start(views, grid, dev, clock, options, votes, free)
    with clock.stage("constraints"):
        cons = build_constraints(views, grid, hull_field.occupancy, dev, near, options=options)
    start_progress = len([s for s in clock.plan if s in clock.seconds]) / max(len(clock.plan), 1)
    with clock.stage("optimize"):
        sol = solve(cons, rho, options=options, start=start, clock=clock, regional=regional,
                    progress_span=(start_progress, start_progress + 1.0 / max(len(clock.plan), 1)))
    report = {"energy": dict(sol.report, coarse=coarse), "photo": photo_stats}
    return sol, report


def _coarse_start(views, grid, dev, clock, options, votes, free):
    """The same problem solved on a grid half as fine, read at ``grid``'s voxels, and its report.
    Its photo map is this grid's, pooled (:func:`~volrecon.photo.pooled_photo`): a photo stage
    of its own took 2-4 s of a 128^3 run on two CPU cores, and the coarse solution only starts
    this grid's optimisation."""
    coarse_grid = make_grid(views.box_to_world, max(grid.shape) // 2)
    inner = StageClock(dev, None, clock.cancel, plan=())  # its stages time into "coarse"
    coarse_hull = visual_hull.visual_hull(views, coarse_grid, dev, inner)
    sol, report = _fuse(views, coarse_grid, dev, inner, coarse_hull,
                        replace(options, coarse_levels=options.coarse_levels - 1),
                        photo=pooled_photo(votes, free, grid, coarse_grid, device=dev))
    energy = report["energy"]
    summary = {"grid": list(coarse_grid.shape), "iterations": energy["iterations"], "gap": energy["gap"],
               "coarse": energy["coarse"]}
    return resample(sol.u, coarse_grid, grid, dev), summary

"""Space Carving (Kutulakos & Seitz 2000): the photo hull, coloured, by multi-sweep plane carving."""

from __future__ import annotations

import numpy as np

from ...mesh import surface_field, surface_voxels
from ...metrics import reprojection_colour_error
from ...photo import PhotoOptions, photo_consistency
from .. import memory_model
from ..base import Method, MethodResult, RunContext, RunPlan, StageMemory, SurfaceVoxels
from .carving import CarvingOptions, carve, colour_lookup, seen_through_classes

# The stereo's free space searched a voxel deep at a time: at the photo stage's 1.5 voxels (the
# other methods' default) Space Carving's IoU on sample:cup at 128^3 (36 views of 1024x768) fell
# from 0.828 to 0.824, for 7 s of a 62 s CPU run. In one pass: with the sweep's coarse pass
# (four voxels, then every voxel near its depth) it fell from 0.8278 to 0.8142.
FREE_SPACE_PHOTO = PhotoOptions(depth_step_voxels=1.0, coarse_step_voxels=0.0)


class SpaceCarving(Method):
    name = "space_carving"
    label = "Space Carving"
    description = ("The photo hull (Kutulakos & Seitz): carves every voxel whose colours disagree between the "
                   "cameras that see it; a coloured model with no smoothing")
    Options = CarvingOptions
    why_photos = "it keeps the voxels whose colours agree"
    stages = ("photo", "sweeps")  # the photo stage only with free_space_views
    makes_voxels = True

    def needs_silhouettes_for(self, cameras, options) -> bool:
        return options.start == "hull"  # from the box, the photos alone carve

    def memory(self, plan: RunPlan, options, *, fill: float = 1.0) -> StageMemory:
        memory = memory_model.stages("space_carving", plan, fill)
        if not options.uses_free_space:
            for table in (memory.cpu, memory.gpu_host, memory.gpu_device):
                table.pop("photo", None)
        return memory

    def run(self, ctx: RunContext, options) -> MethodResult:
        grid, clock, hull = ctx.grid, ctx.clock, ctx.hull
        start = hull.occupancy if options.start == "hull" else np.ones(grid.shape, bool)
        seen, report = None, {}
        if options.uses_free_space:
            with clock.stage("photo"):
                pm = photo_consistency(ctx.views, grid, hull.occupancy, ctx.device, ctx.near_depth,
                                       options=FREE_SPACE_PHOTO, check_cancel=clock.check_cancel)
                seen = seen_through_classes(pm.free, hull.occupancy, options, device=ctx.device)
                report["photo"] = pm.stats
                del pm
        start_progress = len([s for s in clock.plan if s in clock.seconds]) / max(len(clock.plan), 1)
        with clock.stage("sweeps"):
            voxels = carve(ctx.views, grid, start, ctx.device, options=options, seen_through=seen, clock=clock,
                           progress_span=(start_progress, start_progress + 1.0 / max(len(clock.plan), 1)))
        report["carved"] = voxels.report
        field = surface_field(voxels.occupancy, hull.field if options.start == "hull" else None, device=ctx.device)
        indices = surface_voxels(voxels.occupancy, device=ctx.device).astype(np.int32)
        surface = SurfaceVoxels(indices=indices, colors=voxels.mean_colours(indices, device=ctx.device))
        colour_at = colour_lookup(grid, voxels, device=ctx.device)

        def measure(vertices, faces, depths):
            return reprojection_colour_error(ctx.views, depths, colour_at, step=0.5 * grid.voxel_size,
                                             check_cancel=clock.check_cancel, on_cores=not ctx.device.is_cuda)

        return MethodResult(field=field, occupancy=voxels.occupancy, report=report,
                            voxels=surface, colour_at=colour_at, measure=measure)

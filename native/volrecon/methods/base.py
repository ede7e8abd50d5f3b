"""The contract every method keeps: typed options that check themselves, the stages it runs, what
it costs in memory, and one ``run`` that returns a :class:`MethodResult`.

The pipeline (:mod:`volrecon.reconstruct`) owns what all methods share: the pixel-free checks,
the visual hull every method starts from, the mesh, its colours, the metrics and the report.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, ClassVar

import numpy as np

from ..options import MethodOptions, allowed_values, option  # noqa: F401  (re-exported for methods)

# ---------------------------------------------------------------- plans, costs and results


@dataclass(frozen=True)
class RunPlan:
    """What is known before any pixel is read: the cameras (with their image sizes and the box)
    and the grid."""

    cameras: Any  # volrecon.viewset.CameraSet
    grid: Any  # volrecon.grid.Grid

    @property
    def num_views(self) -> int:
        return len(self.cameras)

    @property
    def num_pixels(self) -> int:
        return self.cameras.num_pixels

    @property
    def num_voxels(self) -> int:
        return self.grid.num_voxels


@dataclass(frozen=True)
class MemoryEstimate:
    """Bytes a run takes at its peak beyond its inputs: on the host, and on the GPU when it runs
    there (on the CPU, ``device`` is 0 and the device arrays are counted in ``host``)."""

    host: int
    device: int = 0


@dataclass
class StageMemory:
    """Peak bytes above the run's start, per stage: of a run on the CPU (``cpu``, the device's
    arrays included), and of a run on a GPU, on the host (``gpu_host``) and on the GPU
    (``gpu_device``). Where the pipeline and a method both give a stage, the larger counts; the
    run's peak is the largest stage."""

    cpu: dict = field(default_factory=dict)
    gpu_host: dict = field(default_factory=dict)
    gpu_device: dict = field(default_factory=dict)

    def add(self, stage: str, *, cpu: float = 0.0, gpu_host: float = 0.0, gpu_device: float = 0.0) -> "StageMemory":
        for table, value in ((self.cpu, cpu), (self.gpu_host, gpu_host), (self.gpu_device, gpu_device)):
            table[stage] = max(table.get(stage, 0.0), float(value))
        return self

    def merge(self, other: "StageMemory") -> "StageMemory":
        for s in set(other.cpu) | set(other.gpu_host) | set(other.gpu_device):
            self.add(s, cpu=other.cpu.get(s, 0.0), gpu_host=other.gpu_host.get(s, 0.0),
                     gpu_device=other.gpu_device.get(s, 0.0))
        return self

    def estimate(self, device_is_cuda: bool) -> MemoryEstimate:
        if not device_is_cuda:
            return MemoryEstimate(host=int(max(self.cpu.values(), default=0.0)), device=0)
        return MemoryEstimate(host=int(max(self.gpu_host.values(), default=0.0)),
                              device=int(max(self.gpu_device.values(), default=0.0)))


@dataclass
class SurfaceVoxels:
    """Coloured voxels on the surface of a voxel result, for inspection beside the mesh."""

    indices: np.ndarray  # (n, 3) int32 voxel indices
    colors: np.ndarray  # (n, 3) float32 sRGB


@dataclass
class MethodResult:
    """What a method's ``run`` returns to the pipeline.

    ``surface`` is an open surface (vertices, faces) when the method makes one (the height-field
    graph cut); else the pipeline meshes the zero level of ``field``. ``colour_at`` colours world
    points from the method's own voxels (Space Carving); else the pipeline colours the mesh from the
    photos. ``measure(vertices, faces, depths)`` adds method-specific metrics (``depths``: the mesh
    drawn into every view); ``against_truth`` takes the same arguments and compares the result with
    the scene's known shape (empty without one), timed outside the run's total; ``report`` holds
    the method's sections of the report (e.g. ``{"energy": ...}``).
    """

    field: np.ndarray
    occupancy: np.ndarray
    report: dict
    surface: tuple[np.ndarray, np.ndarray] | None = None
    voxels: SurfaceVoxels | None = None
    colour_at: Callable[[np.ndarray], np.ndarray] | None = None
    measure: Callable[[np.ndarray, np.ndarray, list], dict] | None = None
    against_truth: Callable[[np.ndarray, np.ndarray, list], dict] | None = None


@dataclass
class RunContext:
    """A run's inputs on its device, as the pipeline hands them to a method."""

    views: Any  # ViewSet
    grid: Any  # Grid
    device: Any  # Device
    clock: Any  # StageClock
    hull: Any  # hull.HullField
    near_depth: np.ndarray


class Method:
    """One reconstruction method. Subclasses set the class attributes and implement
    :meth:`run` and :meth:`memory`."""

    name: ClassVar[str]
    label: ClassVar[str]
    description: ClassVar[str]
    Options: ClassVar[type]
    needs_photos: ClassVar[bool] = True
    why_photos: ClassVar[str] = ""
    stages: ClassVar[tuple[str, ...]] = ()  # its own, run between the hull's and the mesh's
    makes_voxels: ClassVar[bool] = False  # its result can carry coloured SurfaceVoxels

    def needs_photos_for(self, options) -> bool:
        """Whether a run with ``options`` reads the photos (the default: :attr:`needs_photos`)."""
        return self.needs_photos

    def needs_silhouettes_for(self, cameras, options) -> bool:
        """Whether a run with ``options`` from ``cameras`` needs the masks to show a silhouette
        (the default: yes; masks that are object everywhere leave it only the box)."""
        return True

    def memory(self, plan: RunPlan, options, *, fill: float = 1.0) -> StageMemory:
        """Bytes per stage of a run of ``plan`` with ``options``, for a visual hull that fills
        ``fill`` of the grid (1: an object that fills the box, the most it can cost)."""
        raise NotImplementedError

    def check(self, plan: RunPlan, options) -> None:
        """Refuse, before any pixel is read, options that cannot work with these cameras."""

    def run(self, ctx: RunContext, options) -> MethodResult:
        raise NotImplementedError

    def __repr__(self) -> str:
        return f"<volrecon method {self.name!r}>"

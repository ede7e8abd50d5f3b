"""The voxel grid: cube voxels laid inside the (possibly rotated) reconstruction box."""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from .errors import InputError

# Bytes held per voxel at the peak of a run: float32 field, bool occupancy, the padded
# float field and float64 temporaries that marching cubes makes.
BYTES_PER_VOXEL = 24


@dataclass(frozen=True)
class Grid:
    """A regular grid of cube voxels.

    ``world = grid_to_world @ (i + 0.5, j + 0.5, k + 0.5, 1)`` is the centre of voxel (i, j, k).
    """

    shape: tuple[int, int, int]
    grid_to_world: np.ndarray
    voxel_size: float

    @property
    def num_voxels(self) -> int:
        return int(np.prod(self.shape))

    def voxel_centers(self, indices: np.ndarray | None = None) -> np.ndarray:
        """World positions of voxel centres: all of them (nx, ny, nz, 3), or of (n, 3) indices."""
        if indices is None:
            axes = [np.arange(n) + 0.5 for n in self.shape]
            g = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
        else:
            g = np.asarray(indices, dtype=np.float64) + 0.5
        return g @ self.grid_to_world[:3, :3].T + self.grid_to_world[:3, 3]

    def to_grid(self, points: np.ndarray) -> np.ndarray:
        """Continuous grid coordinates (voxel i spans [i, i+1]) of world points."""
        inv = np.linalg.inv(self.grid_to_world)
        return np.asarray(points, dtype=np.float64) @ inv[:3, :3].T + inv[:3, 3]

    def corners(self) -> np.ndarray:
        """The 8 world corners of the grid."""
        c = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], dtype=np.float64)
        return (c * np.array(self.shape)) @ self.grid_to_world[:3, :3].T + self.grid_to_world[:3, 3]


def available_host_memory() -> int:
    """Bytes of host memory available now (MemAvailable), or a large number if unknown."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return 1 << 62


def _format_bytes(n: float) -> str:
    for unit in ("B", "KB", "MB", "GB", "TB", "PB"):
        if n < 1000 or unit == "PB":
            return f"{n:.1f} {unit}"
        n /= 1000.0
    return f"{n:.1f} PB"


def make_grid(box_to_world: np.ndarray, resolution: int, *, memory_limit: int | None = None,
              check_memory: bool = True) -> Grid:
    """Lay a grid of cube voxels with ``resolution`` voxels along the box's longest axis.

    Parameters
    ----------
    box_to_world : (4, 4) array
        Maps the unit cube [-1, 1]^3 to the world box (from :func:`box_to_world_matrix`).
    resolution : int
        Voxels along the longest box axis.
    memory_limit : int, optional
        Bytes the run may take; the default is the host memory available now.
    check_memory : bool
        Refuse a grid of more than ``memory_limit`` at the visual hull's bytes per voxel; False
        when the caller checks a method's own cost (:func:`volrecon.plan_run`).

    Raises
    ------
    InputError
        If the resolution is not a positive integer, or the grid would not fit in memory.
    """
    if isinstance(resolution, bool) or not isinstance(resolution, (int, np.integer)):
        raise InputError(f"resolution must be an integer, got {resolution!r}")
    resolution = int(resolution)
    if resolution < 2:
        raise InputError(f"resolution must be at least 2, got {resolution}")
    axes = box_to_world[:3, :3]
    lengths = 2.0 * np.linalg.norm(axes, axis=0)
    def layout(r: int):
        size = float(lengths.max() / r)
        dims = tuple(int(max(1, round(L / size))) for L in lengths)
        return size, dims, float(np.prod(dims, dtype=np.float64)) * BYTES_PER_VOXEL

    voxel_size, shape, need = layout(resolution)
    limit = (available_host_memory() if memory_limit is None else int(memory_limit)) if check_memory else need
    if need > limit:
        fits = max(1, int(resolution * (limit / need) ** (1.0 / 3.0)) + 1)
        while fits > 1 and layout(fits)[2] > limit:
            fits -= 1
        offer = (f"the largest resolution that fits is {fits}" if fits >= 2
                 else "not even resolution 2 fits")
        raise InputError(
            f"resolution {resolution} needs a {shape[0]}x{shape[1]}x{shape[2]} grid, about "
            f"{_format_bytes(need)} of memory, but only {_format_bytes(limit)} is available: "
            f"lower the resolution ({offer})")
    rotation = axes / (lengths / 2.0)
    g2w = np.eye(4)
    g2w[:3, :3] = rotation * voxel_size
    # The grid is centred in the box; rounding may make it a fraction of a voxel larger or smaller.
    extent = np.array(shape, dtype=np.float64) * voxel_size
    g2w[:3, 3] = box_to_world[:3, 3] - rotation @ (extent / 2.0)
    return Grid(shape=shape, grid_to_world=g2w, voxel_size=voxel_size)

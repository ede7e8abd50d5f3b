"""Fewer faces for what an artist takes away: the result's mesh decimated to a face count, or to the
fewest faces whose surface stays within an error of the full mesh, before colours are drawn onto it.

The collapses are fast-simplification's (quadric edge collapse, MIT, the pyvista project's; a well
kept C++ core we would otherwise write). The error is measured here: distances between points
sampled by area on each surface and the other surface, both ways, in voxels of the run's grid.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import InputError

# Points sampled on each surface to measure the error (both ways).
ERROR_SAMPLES = 20000
# Triangles asked per point: a decimated mesh's triangles differ in size, so the nearest centroids
# are not always the nearest triangle's; more of them keep the distance exact, or over it.
ERROR_NEIGHBOURS = 16
# Face counts tried in the search for an error bound (each a decimation and a measurement).
BOUND_STEPS = 9
FEWEST_FACES = 64


@dataclass
class Decimated:
    vertices: np.ndarray  # (n, 3) float32
    faces: np.ndarray  # (m, 3) int32
    report: dict


def surface_error(vertices_a, faces_a, vertices_b, faces_b, voxel_size: float, *, samples: int = ERROR_SAMPLES,
                  seed: int = 0) -> dict:
    """Distances between two surfaces in voxels, both ways (points sampled by area on each, to the
    other): their mean, 95th percentile and largest."""
    from .metrics import point_mesh_distance, sample_surface

    pa = sample_surface(vertices_a, faces_a, samples, seed=seed)
    pb = sample_surface(vertices_b, faces_b, samples, seed=seed + 1)
    d = np.concatenate([point_mesh_distance(pa, vertices_b, faces_b, k=ERROR_NEIGHBOURS),
                        point_mesh_distance(pb, vertices_a, faces_a, k=ERROR_NEIGHBOURS)]) / float(voxel_size)
    return {"mean_voxels": float(d.mean()), "p95_voxels": float(np.percentile(d, 95)), "max_voxels": float(d.max())}


def decimate(vertices: np.ndarray, faces: np.ndarray, *, voxel_size: float, target_faces: int | None = None,
             max_error_voxels: float | None = None, check_cancel=None) -> Decimated:
    """The mesh with fewer faces, its border (of an open surface) kept in place.

    Parameters
    ----------
    vertices : (n, 3) float array
    faces : (m, 3) int array
    voxel_size : float
        The run's voxel: the error's unit.
    target_faces : int, optional
        Decimate to about this many faces (at most this many).
    max_error_voxels : float, optional
        Instead, the fewest faces whose surface error's 95th percentile (:func:`surface_error`)
        stays within this many voxels (a search over face counts).
    check_cancel : callable, optional
        Called between the search's steps (it raises to stop).

    Returns
    -------
    Decimated
        With its report: the faces before and after, what was asked, and the error.
    """
    check_request(target_faces=target_faces, max_error_voxels=max_error_voxels)
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
        raise InputError(f"decimate: vertices must be (n, 3) and faces (m, 3), got {v.shape} and {f.shape}")
    if not float(voxel_size) > 0:
        raise InputError(f"decimate: voxel_size must be positive, got {voxel_size}")
    if target_faces is not None:
        asked = {"target_faces": int(target_faces)}
        out_v, out_f = _collapse(v, f, int(target_faces))
    else:
        asked = {"max_error_voxels": float(max_error_voxels)}
        out_v, out_f = _within_error(v, f, float(voxel_size), float(max_error_voxels), check_cancel)
    error = surface_error(out_v, out_f, v, f, voxel_size) if len(out_f) < len(f) else \
        {"mean_voxels": 0.0, "p95_voxels": 0.0, "max_voxels": 0.0}
    report = {**asked, "faces_before": int(len(f)), "faces": int(len(out_f)), "vertices": int(len(out_v)),
              "error": error}
    return Decimated(vertices=out_v.astype(np.float32), faces=out_f.astype(np.int32), report=report)


def check_request(*, target_faces=None, max_error_voxels=None) -> None:
    """An InputError unless exactly one of a face count (a whole number, at least 4) and a
    positive error bound is asked for."""
    if (target_faces is None) == (max_error_voxels is None):
        raise InputError("decimate to a face count (faces) or to an error bound (max_error_voxels), one of the two")
    asked, name = (target_faces, "faces") if target_faces is not None else (max_error_voxels, "max_error_voxels")
    try:
        value = float(asked)
    except (TypeError, ValueError):
        value = float("nan")
    if isinstance(asked, bool) or not np.isfinite(value):
        raise InputError(f"{name} must be a number, got {asked!r}")
    if target_faces is not None and (not value.is_integer() or value < 4):
        raise InputError(f"faces must be a whole number of at least 4, got {target_faces!r}")
    if max_error_voxels is not None and not value > 0:
        raise InputError(f"max_error_voxels must be a positive number of voxels, got {max_error_voxels!r}")


def _collapse(v: np.ndarray, f: np.ndarray, target: int) -> tuple[np.ndarray, np.ndarray]:
    if target >= len(f):
        return v, f
    import fast_simplification

    out_v, out_f = fast_simplification.simplify(v, f, target_count=int(target), preserve_border=True)
    used = np.unique(out_f)  # collapses leave vertices no face uses
    remap = np.full(len(out_v), -1, np.int64)
    remap[used] = np.arange(len(used))
    return np.asarray(out_v)[used], remap[np.asarray(out_f)]


def _within_error(v, f, voxel_size: float, bound: float, check_cancel) -> tuple[np.ndarray, np.ndarray]:
    """A search over face counts (geometric, between FEWEST_FACES and all) for the fewest whose
    error's 95th percentile is within ``bound``."""
    lo, hi = FEWEST_FACES, len(f)  # hi: known within the bound (the full mesh is)
    best = (v, f)
    for _ in range(BOUND_STEPS):
        if hi <= lo * 1.05:
            break
        if check_cancel is not None:
            check_cancel()
        mid = int(round(np.sqrt(lo * hi)))
        cand = _collapse(v, f, mid)
        if surface_error(cand[0], cand[1], v, f, voxel_size)["p95_voxels"] <= bound:
            hi, best = mid, cand
        else:
            lo = mid
    return best

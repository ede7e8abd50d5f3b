"""Graph-cut surfaces of Paris, Sillion & Quan (2006): the embedded graphs of section III.

The surface is a height field z = f(x, y) over the grid's columns. A column of ``nz`` voxels has
``nz + 1`` levels of main nodes (level k is the front face of voxel k); the source is tied to
level 0, the sink to level nz, and the cut through voxel k of a column means f = k. The source
side of a column is therefore the levels 0..f.

``smoothing="linear"`` is the first graph (Fig. 3): z-edges c dx dy, x-edges alpha_x dy dz,
y-edges alpha_y dx dz, so the cut capacity is C + S of (3)-(4). Its z-edges get the constraint
edges too (infinite from sink to source side): the paper argues a minimal cut crosses a column
once; with them it must, and no cut that does changes its capacity. ``smoothing="convex"`` is the
second (Fig. 5): each z-edge split into four chains of two sub-edges c/4 dx dy through four
intermediate nodes (one per side, +x -x +y -y), beta edges joining facing intermediate nodes of
neighbouring columns, and the sub-edges' reverse directions infinite (the constraint edges), so
the capacity is C + S + A of (5) and a cut crosses each column once.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ...errors import InputError
from .maxflow import GridGraph

SMOOTHING = ("convex", "linear")
# Channels of the convex graph: the main node, then the intermediate node on each side.
MAIN, PLUS_X, MINUS_X, PLUS_Y, MINUS_Y = range(5)


@dataclass(frozen=True)
class HeightFieldTerms:
    """The functional's terms on an (nx, ny, nz) voxel grid.

    consistency : (nx, ny, nz)  c per voxel (np.inf: the surface cannot pass through it)
    alpha_x, alpha_y : (nx, ny)  smoothing between column (i, j) and (i + 1, j) / (i, j + 1)
    beta_x, beta_y : (nx, ny)  the convex term's weights (B chi in section IV-B)
    spacing : (dx, dy, dz)
    """

    consistency: np.ndarray
    alpha_x: np.ndarray
    alpha_y: np.ndarray
    beta_x: np.ndarray
    beta_y: np.ndarray
    spacing: tuple[float, float, float] = (1.0, 1.0, 1.0)

    def validated(self) -> "HeightFieldTerms":
        c = np.asarray(self.consistency)
        if c.ndim != 3 or min(c.shape) < 1:
            raise InputError(f"consistency must be an (nx, ny, nz) array, got shape {c.shape}")
        for name in ("alpha_x", "alpha_y", "beta_x", "beta_y"):
            a = np.asarray(getattr(self, name))
            if a.shape != c.shape[:2]:
                raise InputError(f"{name} has shape {a.shape}, the columns {c.shape[:2]}")
        for name in ("consistency", "alpha_x", "alpha_y", "beta_x", "beta_y"):
            a = np.asarray(getattr(self, name), dtype=np.float64)
            if np.isnan(a).any() or (a < 0).any() or (name != "consistency" and not np.all(np.isfinite(a))):
                raise InputError(f"{name} must be non-negative and finite (consistency may be infinite: "
                                 "the surface cannot pass there)")
        if len(self.spacing) != 3 or min(self.spacing) <= 0:
            raise InputError(f"spacing must be three positive lengths, got {self.spacing}")
        return self


def height_field_graph(terms: HeightFieldTerms, *, smoothing: str = "convex") -> GridGraph:
    """The graph whose cut capacity is the functional of the height field it defines.

    Parameters
    ----------
    terms : HeightFieldTerms
    smoothing : {"convex", "linear"}
        The graph of Fig. 5 (C + S + A) or of Fig. 3 (C + S).

    Returns
    -------
    GridGraph
        On (nx, ny, nz + 1) levels; 5 channels for "convex", 1 for "linear".
    """
    if smoothing not in SMOOTHING:
        raise InputError(f"smoothing must be one of {', '.join(SMOOTHING)}, got {smoothing!r}")
    t = terms.validated()
    dx, dy, dz = (float(s) for s in t.spacing)
    nx, ny, nz = np.shape(t.consistency)
    levels = (nx, ny, nz + 1)
    channels = 5 if smoothing == "convex" else 1
    source, sink = np.zeros((channels,) + levels), np.zeros((channels,) + levels)
    source[MAIN, :, :, 0] = np.inf
    sink[MAIN, :, :, nz] = np.inf
    g = GridGraph(levels, channels, source, sink)

    def per_level(a2d, scale):  # an (nx, ny) weight on every level
        return np.broadcast_to((np.asarray(a2d, np.float64) * scale)[:, :, None], levels)

    # The z capacity of voxel k sits on the level-k node; the last level has no voxel below it.
    z_cap = np.zeros(levels)
    z_cap[:, :, :nz] = np.asarray(t.consistency, np.float64) * dx * dy
    g.add_edges(MAIN, MAIN, (1, 0, 0), per_level(t.alpha_x, dy * dz))
    g.add_edges(MAIN, MAIN, (0, 1, 0), per_level(t.alpha_y, dx * dz))
    forbidden = np.zeros(levels)
    forbidden[:, :, :nz] = np.inf  # the constraint edges: a z-edge is never cut sink -> source
    if smoothing == "linear":
        g.add_edges(MAIN, MAIN, (0, 0, 1), z_cap, forbidden)
        return g
    for side in (PLUS_X, MINUS_X, PLUS_Y, MINUS_Y):
        g.add_edges(MAIN, side, (0, 0, 0), z_cap / 4, forbidden)
        g.add_edges(side, MAIN, (0, 0, 1), z_cap / 4, forbidden)
    beta_x = per_level(t.beta_x, dy * dz).copy()
    beta_y = per_level(t.beta_y, dx * dz).copy()
    beta_x[:, :, nz] = beta_y[:, :, nz] = 0.0  # no intermediate nodes below the last level
    g.add_edges(PLUS_X, MINUS_X, (1, 0, 0), beta_x)
    g.add_edges(PLUS_Y, MINUS_Y, (0, 1, 0), beta_y)
    return g


def height_of_cut(source_side: np.ndarray) -> np.ndarray:
    """The height field f (voxel index per column) of a cut that crosses each column once."""
    main = np.asarray(source_side, bool)[MAIN]
    f = np.count_nonzero(main, axis=-1).astype(np.int64) - 1
    prefix = np.arange(main.shape[-1])[None, None, :] <= f[:, :, None]
    if f.min() < 0 or not np.array_equal(prefix, main):
        raise RuntimeError("the cut does not cross every column exactly once")
    return f


def solve_height_field(terms: HeightFieldTerms, *, smoothing: str = "convex", engine: str = "auto",
                       device="auto", check_cancel=None):
    """The globally minimal height field of the functional (up to the discretisation).

    Returns
    -------
    f : (nx, ny) int array
        Voxel index of the surface per column.
    cut : MinCut
        Its flow equals the functional of f.
    """
    from .maxflow import min_cut

    cut = min_cut(height_field_graph(terms, smoothing=smoothing), engine=engine, device=device,
                  check_cancel=check_cancel)
    return height_of_cut(cut.source_side), cut


def cut_of_height(f: np.ndarray, terms: HeightFieldTerms, *, smoothing: str = "convex") -> np.ndarray:
    """The source side of the cheapest cut that crosses each column at f (voxel indices).

    The main nodes are fixed by f; an intermediate node is fixed by its chain unless its chain
    is the one cut (level f), where it joins its beta neighbour's side when that one is fixed.
    """
    nx, ny, nz = np.shape(terms.consistency)
    f = np.asarray(f, np.int64)
    if f.shape != (nx, ny) or f.min() < 0 or f.max() >= nz:
        raise InputError(f"f must be an ({nx}, {ny}) array of voxel indices in [0, {nz})")
    k = np.arange(nz + 1)
    below = k[None, None, :] <= f[:, :, None]  # main nodes on the source side
    if smoothing == "linear":
        return below[None]
    side = np.zeros((5, nx, ny, nz + 1), bool)
    side[MAIN] = below
    # Intermediate nodes of level k lie between main levels k and k + 1: source above the cut level.
    fixed = k[None, None, :] < f[:, :, None]
    for ch in (PLUS_X, MINUS_X, PLUS_Y, MINUS_Y):
        side[ch] = fixed
    at_cut = k[None, None, :] == f[:, :, None]
    # The free node at the cut level takes its neighbour's side across its beta edge (a free
    # neighbour at the same level is free too: both go to the source).
    for ch, other, axis, step in ((PLUS_X, MINUS_X, 0, 1), (MINUS_X, PLUS_X, 0, -1),
                                  (PLUS_Y, MINUS_Y, 1, 1), (MINUS_Y, PLUS_Y, 1, -1)):
        neighbour_f = np.roll(f, -step, axis=axis)
        edge = np.ones((nx, ny), bool)
        if step > 0:
            (edge[-1, :] if axis == 0 else edge[:, -1]).fill(False)
        else:
            (edge[0, :] if axis == 0 else edge[:, 0]).fill(False)
        # The neighbour's node at level f is on the source side when f < neighbour's f.
        side[ch] |= at_cut & (edge & (f <= neighbour_f))[:, :, None]
    return side


def functional(terms: HeightFieldTerms, f: np.ndarray, *, smoothing: str = "convex") -> dict:
    """C, S and A of (3)-(5) for the height field f (voxel indices), computed directly."""
    t = terms.validated()
    dx, dy, dz = (float(s) for s in t.spacing)
    f = np.asarray(f, np.int64)
    c = np.take_along_axis(np.asarray(t.consistency, np.float64), f[:, :, None], axis=2)[:, :, 0]
    depth = f * dz
    jump_x = np.abs(np.diff(depth, axis=0))
    jump_y = np.abs(np.diff(depth, axis=1))
    ax, ay = np.asarray(t.alpha_x, np.float64)[:-1, :], np.asarray(t.alpha_y, np.float64)[:, :-1]
    bx, by = np.asarray(t.beta_x, np.float64)[:-1, :], np.asarray(t.beta_y, np.float64)[:, :-1]
    terms_out = {
        "C": float(np.sum(c) * dx * dy),
        "S": float(np.sum(ax * jump_x) * dy + np.sum(ay * jump_y) * dx),
        "A": 0.0,
    }
    if smoothing == "convex":
        terms_out["A"] = float(np.sum(bx * np.maximum(jump_x - dz, 0)) * dy + np.sum(by * np.maximum(jump_y - dz, 0)) * dx)
    terms_out["total"] = terms_out["C"] + terms_out["S"] + terms_out["A"]
    return terms_out

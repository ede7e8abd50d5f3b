"""Exact minimum s-t cuts of grid-structured graphs: push-relabel in Warp, Boykov-Kolmogorov on the CPU.

A :class:`GridGraph` has ``channels`` nodes per voxel of a 3-D grid (the convex-smoothing graph
of Paris, Sillion & Quan has five), terminal capacities per node, and edge sets: each joins
channel ``tail`` at voxel v to channel ``head`` at voxel v + ``offset`` with a capacity per
direction given per tail voxel. Infinite capacities (``np.inf``) are allowed: a cut never
crosses them.

Two engines, one answer:

``"push_relabel"``
    Warp kernels (``kernels/maxflow.py``): synchronous pushes and relabels over all nodes with
    a periodic global relabel. Capacities are quantised to integers (24 bits for the largest
    finite one), so the result is exact for that quantisation and the same on every run.
``"bk"``
    Boykov-Kolmogorov through PyMaxflow, in double precision on the CPU.

``min_cut`` returns the flow value and the source side of a minimum cut; :func:`cut_capacity`
prices any cut of the graph, and :func:`reference_max_flow` (SciPy, integer capacities) is the
independent check the tests use.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from ...device import Device, resolve_device, warp
from ...errors import InputError

ENGINES = ("auto", "push_relabel", "bk")
# Push-relabel integers: the largest finite capacity maps to 2^24, the sum of all finite
# ones stays below 2^50 and "infinite" is 2^51, so no int64 sum can overflow on a finite cut.
QUANT_LARGEST = float(1 << 24)
QUANT_TOTAL = float(1 << 50)
QUANT_INFINITE = 1 << 51
# Push/relabel rounds between global relabels (and between reads of the active count).
ROUNDS_PER_RELABEL = 32
# Relaxation sweeps of a global relabel between reads of its "changed" flag.
RELAX_PER_CHECK = 8


@dataclass(frozen=True)
class EdgeSet:
    """Edges from (``tail`` channel, voxel v) to (``head`` channel, voxel v + ``offset``).

    ``capacity`` and ``reverse`` are (nx, ny, nz) arrays indexed by the tail voxel: the capacity
    tail -> head and head -> tail. Entries whose head falls outside the grid are ignored.
    """

    tail: int
    head: int
    offset: tuple[int, int, int]
    capacity: np.ndarray
    reverse: np.ndarray


@dataclass
class GridGraph:
    """A graph of ``channels`` nodes per voxel of a ``grid_shape`` grid.

    Parameters
    ----------
    grid_shape : (nx, ny, nz)
    channels : int
    source, sink : (channels, nx, ny, nz) arrays
        Capacity source -> node and node -> sink.
    edges : list of EdgeSet
    """

    grid_shape: tuple[int, int, int]
    channels: int
    source: np.ndarray
    sink: np.ndarray
    edges: list[EdgeSet] = field(default_factory=list)

    @property
    def num_nodes(self) -> int:
        return self.channels * int(np.prod(self.grid_shape))

    def add_edges(self, tail: int, head: int, offset, capacity, reverse=None) -> None:
        """Add an edge set (``reverse`` defaults to ``capacity``: undirected edges)."""
        cap = np.asarray(capacity, dtype=np.float64)
        rev = cap if reverse is None else np.asarray(reverse, dtype=np.float64)
        cap = np.broadcast_to(cap, self.grid_shape)
        rev = np.broadcast_to(rev, self.grid_shape)
        self.edges.append(EdgeSet(int(tail), int(head), tuple(int(o) for o in offset), cap, rev))

    def validated(self) -> "GridGraph":
        shape = (self.channels,) + tuple(self.grid_shape)
        if self.channels < 1 or len(self.grid_shape) != 3 or min(self.grid_shape) < 1:
            raise InputError(f"a grid graph needs channels >= 1 and a 3-D grid, got {self.channels} on {self.grid_shape}")
        for name in ("source", "sink"):
            a = np.asarray(getattr(self, name))
            if a.shape != shape:
                raise InputError(f"{name} capacities have shape {a.shape}, the graph's nodes {shape}")
            _check_capacities(a, name)
        for i, e in enumerate(self.edges):
            if not (0 <= e.tail < self.channels and 0 <= e.head < self.channels):
                raise InputError(f"edge set {i} joins channels {e.tail} -> {e.head}; the graph has {self.channels}")
            if e.tail == e.head and e.offset == (0, 0, 0):
                raise InputError(f"edge set {i} joins every node to itself")
            for name in ("capacity", "reverse"):
                a = getattr(e, name)
                if a.shape != tuple(self.grid_shape):
                    raise InputError(f"edge set {i} {name} has shape {a.shape}, the grid {tuple(self.grid_shape)}")
                _check_capacities(a, f"edge set {i} {name}")
        return self


def _check_capacities(a: np.ndarray, what: str) -> None:
    if np.isnan(a).any():
        raise InputError(f"{what}: capacities are NaN")
    if (a < 0).any():
        raise InputError(f"{what}: capacities must be non-negative, found {float(a.min())}")


@dataclass
class MinCut:
    """A maximum flow's value and the source side of the minimum cut it leaves."""

    flow: float
    source_side: np.ndarray  # (channels, nx, ny, nz) bool
    engine: str
    seconds: dict
    report: dict


# ---------------------------------------------------------------- the public entry


def min_cut(graph: GridGraph, *, engine: str = "auto", device: str | Device = "auto", check_cancel=None) -> MinCut:
    """Maximum flow and minimum cut of ``graph``.

    Parameters
    ----------
    graph : GridGraph
        Not changed.
    engine : {"auto", "push_relabel", "bk"}
        "auto": push-relabel on a GPU, Boykov-Kolmogorov on the CPU (what measured faster).
    device : str or Device
        Where push-relabel runs ("auto", "cpu", "cuda:0").
    check_cancel : callable, optional
        Called between push-relabel's global relabels, and while BK cuts a large graph in a
        process of its own (which the raise then ends); it raises to stop the run.

    Returns
    -------
    MinCut

    Raises
    ------
    InputError
        On a malformed graph, or when every cut is infinite.
    """
    if engine not in ENGINES:
        raise InputError(f"engine must be one of {', '.join(ENGINES)}, got {engine!r}")
    graph = graph.validated()
    dev = device if isinstance(device, Device) else resolve_device(device)
    if engine == "auto":
        engine = "push_relabel" if dev.is_cuda else "bk"
    if engine == "bk":
        cut = _bk_cancellable(graph, check_cancel)
    else:
        cut = _push_relabel(graph, dev, check_cancel)
    # Any finite cut costs at most the sum of the finite capacities; an infinite one, as either
    # engine prices it, at least twice that.
    if not np.isfinite(cut.flow) or cut.flow > 1.5 * _finite_total(graph) + 1e-9:
        raise InputError("every cut of this graph crosses an infinite edge: no finite minimum cut")
    return cut


def cut_capacity(graph: GridGraph, source_side: np.ndarray) -> float:
    """Capacity of the cut whose source side is ``source_side`` ((channels, nx, ny, nz) bool)."""
    s = np.asarray(source_side, dtype=bool)
    total = float(np.sum(np.where(~s, graph.source, 0.0))) + float(np.sum(np.where(s, graph.sink, 0.0)))
    for e in graph.edges:
        tail_sl, head_sl = _overlap(e.offset, graph.grid_shape)
        ts, hs = s[e.tail][tail_sl], s[e.head][head_sl]
        cap, rev = e.capacity[tail_sl], e.reverse[tail_sl]
        total += float(np.sum(np.where(ts & ~hs, cap, 0.0))) + float(np.sum(np.where(hs & ~ts, rev, 0.0)))
    return total


def reference_max_flow(graph: GridGraph) -> int:
    """The maximum flow by SciPy's ``maximum_flow``: an independent check for integer capacities."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import maximum_flow

    tails, heads, caps = _arc_list(graph)
    if not np.all(np.isfinite(caps)) or np.any(caps != np.round(caps)):
        raise InputError("the reference needs finite integer capacities")
    n = graph.num_nodes
    m = coo_matrix((caps.astype(np.int64), (tails, heads)), shape=(n + 2, n + 2)).tocsr()
    m.sum_duplicates()
    return int(maximum_flow(m.astype(np.int32), n, n + 1).flow_value)


# ---------------------------------------------------------------- shared layout


def _overlap(offset, grid_shape):
    """Slices of the tail voxels whose head voxel lies inside the grid, and of those heads."""
    tail, head = [], []
    for o, n in zip(offset, grid_shape):
        tail.append(slice(max(0, -o), n - max(0, o)))
        head.append(slice(max(0, o), n - max(0, -o)))
    return tuple(tail), tuple(head)


def _arc_list(graph: GridGraph):
    """Every arc as (tail node, head node, capacity); the source is node N, the sink N + 1."""
    n = graph.num_nodes
    ids = np.arange(n, dtype=np.int64).reshape((graph.channels,) + tuple(graph.grid_shape))
    src, snk = graph.source.ravel(), graph.sink.ravel()
    node = np.arange(n, dtype=np.int64)
    tails, heads, caps = [np.full(n, n), node], [node, np.full(n, n + 1)], [src, snk]
    for e in graph.edges:
        tail_sl, head_sl = _overlap(e.offset, graph.grid_shape)
        t, h = ids[e.tail][tail_sl].ravel(), ids[e.head][head_sl].ravel()
        tails += [t, h]
        heads += [h, t]
        caps += [e.capacity[tail_sl].ravel(), e.reverse[tail_sl].ravel()]
    tails, heads, caps = np.concatenate(tails), np.concatenate(heads), np.concatenate(caps).astype(np.float64)
    keep = caps > 0
    return tails[keep], heads[keep], caps[keep]


def _finite_total(graph: GridGraph) -> float:
    """Sum of every finite capacity: any finite cut costs at most this."""
    parts = [graph.source, graph.sink] + [a for e in graph.edges for a in (e.capacity, e.reverse)]
    return float(sum(np.sum(np.where(np.isfinite(a), a, 0.0)) for a in parts))


# ---------------------------------------------------------------- Boykov-Kolmogorov


def _bk(graph: GridGraph) -> MinCut:
    """BK on the nodes that can fall on either side: a node tied to the sink by an infinite
    capacity (and to the source by a finite one) lies on the sink's side of every finite cut, so
    it joins the sink, its edges from the other nodes become their sink capacities, and its
    source capacity is cut always. The volumetric graph ties every voxel outside the visual hull
    so: at 128^3 on sample:cup, 0.75 M of the grid's 2.1 M nodes are left, and PyMaxflow's graph,
    its build and its cut shrink with them. The cut is the same: the nodes reachable from the
    source in the residual graph, which BK's source tree holds at the end."""
    import maxflow as pymaxflow

    t0 = time.perf_counter()
    infinite = _finite_total(graph) * 2 + 1  # larger than any finite cut
    capped = lambda a: np.where(np.isfinite(a), a, infinite)
    nodes_shape = (graph.channels,) + tuple(graph.grid_shape)
    source, sink = np.asarray(graph.source, np.float64), np.asarray(graph.sink, np.float64)
    joins_sink = np.isinf(sink) & np.isfinite(source)
    free = ~joins_sink
    n = int(np.count_nonzero(free))
    ids = np.full(nodes_shape, -1, np.int64)
    ids[free] = np.arange(n, dtype=np.int64)
    always_cut = float(source[joins_sink].sum())
    to_sink = sink[free].copy()
    # An edge set joins each of the n nodes left to one other at most.
    g = pymaxflow.Graph[float](max(n, 1), max(n, 1) * len(graph.edges))
    nodes = g.add_nodes(n)
    arcs = 0
    # One edge set at a time, zero pairs left out: the arrays of all of them at once would
    # outweigh the graph itself.
    for e in graph.edges:
        tail_sl, head_sl = _overlap(e.offset, graph.grid_shape)
        tails, heads = ids[e.tail][tail_sl].ravel(), ids[e.head][head_sl].ravel()
        cap, rev = e.capacity[tail_sl].ravel(), e.reverse[tail_sl].ravel()
        tail_left, head_left = tails >= 0, heads >= 0
        # An edge into the sink's side is cut where its tail stays on the source's.
        into_sink = tail_left & ~head_left
        to_sink += np.bincount(tails[into_sink], weights=cap[into_sink], minlength=n)
        out_of_sink = head_left & ~tail_left
        to_sink += np.bincount(heads[out_of_sink], weights=rev[out_of_sink], minlength=n)
        keep = tail_left & head_left & ((cap > 0) | (rev > 0))
        if not keep.any():
            continue
        g.add_edges(tails[keep], heads[keep], capped(cap[keep]), capped(rev[keep]))
        arcs += 2 * int(keep.sum())
    if n:
        g.add_grid_tedges(nodes, capped(source[free]), capped(to_sink))
    t1 = time.perf_counter()
    flow = (float(g.maxflow()) if n else 0.0) + always_cut
    t2 = time.perf_counter()
    source_side = np.zeros(nodes_shape, bool)
    if n:
        source_side[free] = ~np.asarray(g.get_grid_segments(nodes), dtype=bool)
    return MinCut(flow=flow, source_side=source_side, engine="bk",
                  seconds={"build": t1 - t0, "cut": t2 - t1}, report={"arcs": arcs, "nodes": n})


# Graphs with fewer nodes are cut in this process: BK finishes them within a cancel's allowance,
# faster than a child Python starts (about half a second with numpy).
BK_IN_PROCESS_NODES = 1 << 16


def _bk_cancellable(graph: GridGraph, check_cancel=None) -> MinCut:
    """BK, in a child process (``volrecon.worker``) when the graph is large and the caller can
    cancel: PyMaxflow holds the interpreter while it cuts, and only a child can be ended at once."""
    if check_cancel is None or graph.num_nodes < BK_IN_PROCESS_NODES:
        return _bk(graph)
    from ...worker import run_in_child

    arrays = {"source": graph.source, "sink": graph.sink}
    for i, e in enumerate(graph.edges):
        arrays[f"capacity{i}"], arrays[f"reverse{i}"] = e.capacity, e.reverse
    meta = {"grid_shape": list(graph.grid_shape), "channels": int(graph.channels),
            "edges": [[e.tail, e.head, list(e.offset)] for e in graph.edges]}
    answer, side = run_in_child(__name__, arrays, meta, (graph.num_nodes,), np.uint8, check_cancel)
    return MinCut(flow=answer["flow"], source_side=side.astype(bool).reshape((graph.channels,) + tuple(graph.grid_shape)),
                  engine="bk", seconds={**answer["seconds"], "process": answer["process_seconds"]},
                  report=answer["report"])


def _child_main() -> None:
    """The child's side of :func:`_bk_cancellable`: the graph rebuilt over the shared arrays, cut."""
    from ...worker import child_answer, child_inputs

    t0 = time.perf_counter()
    arrays, meta, side, opened = child_inputs()
    graph = None
    try:
        graph = GridGraph(grid_shape=tuple(meta["grid_shape"]), channels=meta["channels"], source=arrays["source"],
                          sink=arrays["sink"])
        for i, (tail, head, offset) in enumerate(meta["edges"]):
            graph.edges.append(EdgeSet(tail, head, tuple(offset), arrays[f"capacity{i}"], arrays[f"reverse{i}"]))
        cut = _bk(graph)
        side[...] = cut.source_side.ravel()
        answer = {"flow": cut.flow, "seconds": cut.seconds, "report": cut.report,
                  "process_seconds": time.perf_counter() - t0}
    except Exception as exc:  # the parent raises it with its message
        answer = {"error": f"{type(exc).__name__}: {exc}"}
    del arrays, side, graph  # views of the shared blocks: gone before the blocks close
    child_answer(answer, opened)


# ---------------------------------------------------------------- push-relabel


def _flat_float64(a: np.ndarray, device: str):
    """A capacity array as one flat float64 device array (no host copy when it is one already)."""
    return warp().array(np.ascontiguousarray(a, dtype=np.float64).ravel(), dtype=warp().float64, device=device)


def _push_relabel(graph: GridGraph, device: Device, check_cancel=None) -> MinCut:
    from . import maxflow_kernels as k

    wp = warp()
    dev = device.name
    t0 = time.perf_counter()
    parts = [graph.source, graph.sink] + [a for e in graph.edges for a in (e.capacity, e.reverse)]
    largest = max((float(np.max(a, initial=0.0, where=np.isfinite(a))) for a in parts), default=0.0)
    total = _finite_total(graph)
    # A power of two, so integer capacities stay exact.
    scale = 2.0 ** np.floor(np.log2(min(QUANT_LARGEST / largest, QUANT_TOTAL / total))) if largest > 0 else 1.0

    # The capacities go to the device as they are and become integers there: on the host the
    # same takes several passes over every array (7.2 s of a 12.2 s cut on the relief at 256).
    n = graph.num_nodes
    v = int(np.prod(graph.grid_shape))
    e_count = len(graph.edges)
    dims = wp.vec3i(*[int(s) for s in graph.grid_shape])
    scale_d, infinite = wp.float64(scale), wp.int64(QUANT_INFINITE)
    forward = wp.zeros((max(e_count, 1), v), dtype=wp.int64, device=dev)
    backward = wp.zeros((max(e_count, 1), v), dtype=wp.int64, device=dev)
    for i, e in enumerate(graph.edges):
        wp.launch(k.quantise_edge_set, dim=v, device=dev,
                  inputs=[i, _flat_float64(e.capacity, dev), _flat_float64(e.reverse, dev), wp.vec3i(*e.offset), dims,
                          scale_d, infinite, forward, backward])
    excess = wp.empty(n, dtype=wp.int64, device=dev)
    to_sink = wp.empty(n, dtype=wp.int64, device=dev)
    sink_flow = wp.zeros(1, dtype=wp.int64, device=dev)  # starts as what the nodes send straight through
    wp.launch(k.quantise_terminals, dim=n, device=dev,
              inputs=[_flat_float64(graph.source, dev), _flat_float64(graph.sink, dev), scale_d, infinite, excess,
                      to_sink, sink_flow])

    g = k.FlowGraph()
    g.dims = dims
    g.num_voxels = v
    g.num_edge_sets = e_count
    g.tail = wp.array([e.tail for e in graph.edges] or [0], dtype=wp.int32, device=dev)
    g.head = wp.array([e.head for e in graph.edges] or [0], dtype=wp.int32, device=dev)
    g.offset = wp.array([wp.vec3i(*e.offset) for e in graph.edges] or [wp.vec3i(0, 0, 0)], dtype=wp.vec3i, device=dev)
    g.forward = forward
    g.backward = backward
    g.to_sink = to_sink
    height = wp.zeros(n, dtype=wp.int32, device=dev)
    spare = wp.zeros(n, dtype=wp.int32, device=dev)
    flag = wp.zeros(1, dtype=wp.int32, device=dev)
    t1 = time.perf_counter()

    def global_relabel() -> int:
        wp.launch(k.heights_start, dim=n, inputs=[g, height], device=dev)
        sweeps = 0
        while True:
            flag.zero_()
            for _ in range(RELAX_PER_CHECK):
                wp.launch(k.heights_relax, dim=n, inputs=[g, height, flag], device=dev)
            sweeps += RELAX_PER_CHECK
            if int(flag.numpy()[0]) == 0:
                return sweeps

    rounds = relabels = sweeps = 0
    sweeps += global_relabel()
    relabels += 1
    flag.zero_()
    wp.launch(k.count_active, dim=n, inputs=[excess, height, flag], device=dev)
    active = int(flag.numpy()[0])
    while active:
        if check_cancel is not None:
            check_cancel()
        for _ in range(ROUNDS_PER_RELABEL):
            wp.launch(k.push, dim=n, inputs=[g, height, excess, sink_flow], device=dev)
            flag.zero_()
            wp.launch(k.relabel, dim=n, inputs=[g, height, excess, spare, flag], device=dev)
            height, spare = spare, height
        rounds += ROUNDS_PER_RELABEL
        sweeps += global_relabel()
        relabels += 1
        flag.zero_()
        wp.launch(k.count_active, dim=n, inputs=[excess, height, flag], device=dev)
        active = int(flag.numpy()[0])
    # After the last global relabel the unreached nodes are exactly those that cannot reach the
    # sink in the residual graph: the source side of a minimum cut.
    source_side = (height.numpy() >= int(k.UNREACHED)).reshape((graph.channels,) + tuple(graph.grid_shape))
    flow = float(sink_flow.numpy()[0]) / scale
    t2 = time.perf_counter()
    return MinCut(flow=flow, source_side=source_side, engine="push_relabel",
                  seconds={"build": t1 - t0, "cut": t2 - t1},
                  report={"rounds": rounds, "global_relabels": relabels, "relax_sweeps": sweeps,
                          "scale": scale, "device": device.description})

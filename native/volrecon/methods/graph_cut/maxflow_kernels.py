"""Warp kernels of the push-relabel max-flow engine on grid-structured graphs, grouped by stage.

A node is (channel, voxel); an edge set joins channel ``tail`` at voxel v to channel ``head`` at
voxel v + offset, with one residual per direction stored at the tail voxel. Capacities are
integers (the engine quantises them), so the pushes add exactly and in any order: the flow, and
the cut it leaves, do not depend on the threads' timing.

push:     every active node (excess, height below UNREACHED) pushes along its admissible arcs
          (residual left, head one lower). Heights do not change in this launch, so no arc is
          pushed along in both directions at once: each residual has one writer, and only the
          heads' excesses need atomics.
relabel:  every node still holding excess takes the lowest residual neighbour's height plus one,
          read from the heights before the launch and written to a second array.
heights:  the global relabel: exact distances to the sink in the residual graph, by relaxing
          h(n) = 1 + min h(neighbour) over residual arcs until nothing changes; nodes that cannot
          reach the sink keep UNREACHED. The final one gives the cut: unreached nodes are the
          source side.
"""

import warp as wp

wp.set_module_options({"enable_backward": False})

UNREACHED = wp.constant(1 << 30)


@wp.struct
class FlowGraph:
    """The graph's layout and residual capacities, as every launch reads them."""

    dims: wp.vec3i  # voxels per grid axis
    num_voxels: int
    num_edge_sets: int
    tail: wp.array(dtype=wp.int32)  # per edge set: tail channel
    head: wp.array(dtype=wp.int32)  # per edge set: head channel
    offset: wp.array(dtype=wp.vec3i)  # per edge set: head voxel - tail voxel
    forward: wp.array2d(dtype=wp.int64)  # (edge set, tail voxel): residual tail -> head
    backward: wp.array2d(dtype=wp.int64)  # (edge set, tail voxel): residual head -> tail
    to_sink: wp.array(dtype=wp.int64)  # per node: residual node -> sink


# ---------------------------------------------------------------- helpers


@wp.func
def shifted_voxel(v: int, shift: wp.vec3i, dims: wp.vec3i) -> int:
    """Flat index of voxel v moved by ``shift``, or -1 outside the grid."""
    yz = dims[1] * dims[2]
    i = v / yz + shift[0]
    j = (v / dims[2]) % dims[1] + shift[1]
    k = v % dims[2] + shift[2]
    if i < 0 or j < 0 or k < 0 or i >= dims[0] or j >= dims[1] or k >= dims[2]:
        return -1
    return (i * dims[1] + j) * dims[2] + k


@wp.func
def lowest_residual_neighbour(g: FlowGraph, n: int, height: wp.array(dtype=wp.int32)) -> int:
    """The lowest height among the heads of n's residual arcs (the sink counts as 0)."""
    c = n / g.num_voxels
    v = n - c * g.num_voxels
    lowest = UNREACHED
    if g.to_sink[n] > wp.int64(0):
        lowest = 0
    for e in range(g.num_edge_sets):
        if g.tail[e] == c:
            w = shifted_voxel(v, g.offset[e], g.dims)
            if w >= 0 and g.forward[e, v] > wp.int64(0):
                lowest = wp.min(lowest, height[g.head[e] * g.num_voxels + w])
        if g.head[e] == c:
            w = shifted_voxel(v, -g.offset[e], g.dims)
            if w >= 0 and g.backward[e, w] > wp.int64(0):
                lowest = wp.min(lowest, height[g.tail[e] * g.num_voxels + w])
    return lowest


# ---------------------------------------------------------------- capacities


@wp.func
def quantised(c: wp.float64, scale: wp.float64, infinite: wp.int64) -> wp.int64:
    if wp.isinf(c):
        return infinite
    return wp.int64(wp.rint(c * scale))


@wp.kernel
def quantise_edge_set(e: int, capacity: wp.array(dtype=wp.float64), reverse: wp.array(dtype=wp.float64),
                      offset: wp.vec3i, dims: wp.vec3i, scale: wp.float64, infinite: wp.int64,
                      forward: wp.array2d(dtype=wp.int64), backward: wp.array2d(dtype=wp.int64)):
    """Edge set e's capacities as the engine's integers, on the device: zero where the head voxel
    falls outside the grid (such pairs are no edges)."""
    v = wp.tid()
    if shifted_voxel(v, offset, dims) < 0:
        forward[e, v] = wp.int64(0)
        backward[e, v] = wp.int64(0)
        return
    forward[e, v] = quantised(capacity[v], scale, infinite)
    backward[e, v] = quantised(reverse[v], scale, infinite)


@wp.kernel
def quantise_terminals(source: wp.array(dtype=wp.float64), sink: wp.array(dtype=wp.float64), scale: wp.float64,
                       infinite: wp.int64, excess: wp.array(dtype=wp.int64), to_sink: wp.array(dtype=wp.int64),
                       through: wp.array(dtype=wp.int64)):
    """The terminal capacities as integers; a node tied to both sends what it can straight through."""
    n = wp.tid()
    s = quantised(source[n], scale, infinite)
    t = quantised(sink[n], scale, infinite)
    both = wp.min(s, t)
    excess[n] = s - both
    to_sink[n] = t - both
    wp.atomic_add(through, 0, both)


# ---------------------------------------------------------------- push and relabel


@wp.func
def push_along(residual: wp.array2d(dtype=wp.int64), reverse: wp.array2d(dtype=wp.int64), e: int, at: int,
               head: int, h: int, left: wp.int64, height: wp.array(dtype=wp.int32), excess: wp.array(dtype=wp.int64)):
    """Push what the arc (edge set e, stored at voxel ``at``) admits towards ``head``; returns the amount."""
    r = residual[e, at]
    if r > wp.int64(0) and height[head] == h - 1:
        d = wp.min(left, r)
        residual[e, at] = r - d
        reverse[e, at] = reverse[e, at] + d
        wp.atomic_add(excess, head, d)
        return d
    return wp.int64(0)


@wp.kernel
def push(g: FlowGraph, height: wp.array(dtype=wp.int32), excess: wp.array(dtype=wp.int64),
         sink_flow: wp.array(dtype=wp.int64)):
    n = wp.tid()
    held = excess[n]
    h = height[n]
    if held <= wp.int64(0) or h >= UNREACHED:
        return
    left = held
    if h == 1 and g.to_sink[n] > wp.int64(0):
        d = wp.min(left, g.to_sink[n])
        g.to_sink[n] = g.to_sink[n] - d
        left = left - d
        wp.atomic_add(sink_flow, 0, d)
    c = n / g.num_voxels
    v = n - c * g.num_voxels
    for e in range(g.num_edge_sets):
        if left > wp.int64(0) and g.tail[e] == c:
            w = shifted_voxel(v, g.offset[e], g.dims)
            if w >= 0:
                left = left - push_along(g.forward, g.backward, e, v, g.head[e] * g.num_voxels + w, h, left,
                                         height, excess)
        if left > wp.int64(0) and g.head[e] == c:
            w = shifted_voxel(v, -g.offset[e], g.dims)
            if w >= 0:
                left = left - push_along(g.backward, g.forward, e, w, g.tail[e] * g.num_voxels + w, h, left,
                                         height, excess)
    if left != held:
        wp.atomic_add(excess, n, left - held)


@wp.kernel
def relabel(g: FlowGraph, height: wp.array(dtype=wp.int32), excess: wp.array(dtype=wp.int64),
            new_height: wp.array(dtype=wp.int32), active: wp.array(dtype=wp.int32)):
    n = wp.tid()
    h = height[n]
    if excess[n] <= wp.int64(0) or h >= UNREACHED:
        new_height[n] = h
        return
    lowest = lowest_residual_neighbour(g, n, height)
    if lowest >= UNREACHED:
        new_height[n] = UNREACHED
    else:
        new_height[n] = lowest + 1
        wp.atomic_add(active, 0, 1)


# ---------------------------------------------------------------- global relabel


@wp.kernel
def heights_start(g: FlowGraph, height: wp.array(dtype=wp.int32)):
    n = wp.tid()
    if g.to_sink[n] > wp.int64(0):
        height[n] = 1
    else:
        height[n] = UNREACHED


@wp.kernel
def heights_relax(g: FlowGraph, height: wp.array(dtype=wp.int32), changed: wp.array(dtype=wp.int32)):
    # In place: a height read while its node is lowered is still an upper bound of the distance,
    # and heights only fall, so the sweeps settle on the exact distances.
    n = wp.tid()
    h = height[n]
    if h <= 1:
        return
    lowest = lowest_residual_neighbour(g, n, height)
    if lowest < UNREACHED and lowest + 1 < h:
        height[n] = lowest + 1
        changed[0] = 1


@wp.kernel
def count_active(excess: wp.array(dtype=wp.int64), height: wp.array(dtype=wp.int32), active: wp.array(dtype=wp.int32)):
    n = wp.tid()
    if excess[n] > wp.int64(0) and height[n] < UNREACHED:
        wp.atomic_add(active, 0, 1)

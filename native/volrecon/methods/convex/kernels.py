"""Warp kernels of the convex silhouette and stereo fusion, grouped by stage.

Fields are flat float32 arrays over the grid, voxel (i, j, k) at (i * ny + j) * nz + k; voxels
outside the grid count as empty (u = 0). The domain is the visual hull less every voxel that
projects into a certain-background block: u stays 0 off it, which is constraint (13).

setup:     each domain voxel's constraint ray per view (the certain-object block its centre
           projects into), so one view's rays hold disjoint voxels.
optimize:  diffusivities g = rho / sqrt(|grad u|^2 + eps^2) (central differences), red-black
           SOR sweeps of (18) with g_{i~j} = (g_i + g_j) / 2, clipped to [0, 1], over lists of
           one colour's domain voxels.
project:   per view and ray (its voxels listed in one run of a flat array), the sum of u over
           the ray's voxels, then one increment spread over them (halfspace sum >= 1; Dykstra
           keeps the increment per ray), and the box [0, 1] with a per-voxel Dykstra increment.
energy:    sum of rho |grad u| (mean of forward and backward differences), one partial sum
           per (i, j) column.
resample:  a coarser grid's solution read trilinearly at this grid's voxel centres (the start of
           a coarse-to-fine run), edge values repeated beyond the coarse grid.
"""

import warp as wp
from ...kernels.common import FIXED_ONE, Camera, to_fixed

wp.set_module_options({"enable_backward": False})

NO_RAY = wp.constant(-1)
BLOCK_BACKGROUND = wp.constant(0)
BLOCK_OBJECT = wp.constant(1)
BLOCK_FREE = wp.constant(2)  # unknown, mixed, dropped: no constraint


@wp.struct
class BlockView:
    """A view's grid of constraint blocks (its camera is the view set's Camera)."""

    block: int  # pixels per block edge
    blocks_w: int
    blocks_h: int
    block_offset: int  # into the flat per-block arrays of all views


# ---------------------------------------------------------------- helpers


@wp.func
def voxel_ijk(n: int, dims: wp.vec3i):
    k = n % dims[2]
    ij = n / dims[2]
    return wp.vec3i(ij / dims[1], ij % dims[1], k)


@wp.func
def value_at(u: wp.array(dtype=wp.float32), dims: wp.vec3i, i: int, j: int, k: int):
    if i < 0 or j < 0 or k < 0 or i >= dims[0] or j >= dims[1] or k >= dims[2]:
        return 0.0
    return u[(i * dims[1] + j) * dims[2] + k]


@wp.func
def block_of_voxel(cam: Camera, blocks: BlockView, g2w: wp.mat44, ijk: wp.vec3i):
    """Flat block index (over all views) that voxel ``ijk``'s centre projects into, or -1."""
    p = wp.transform_point(g2w, wp.vec3(float(ijk[0]) + 0.5, float(ijk[1]) + 0.5, float(ijk[2]) + 0.5))
    q = cam.proj * wp.vec4(p[0], p[1], p[2], 1.0)
    if q[2] <= 1.0e-9:
        return -1
    x = q[0] / q[2]
    y = q[1] / q[2]
    if x < 0.0 or y < 0.0 or x >= float(cam.width) or y >= float(cam.height):
        return -1
    bx = wp.min(int(x) / blocks.block, blocks.blocks_w - 1)
    by = wp.min(int(y) / blocks.block, blocks.blocks_h - 1)
    return blocks.block_offset + by * blocks.blocks_w + bx


# ---------------------------------------------------------------- setup


@wp.kernel
def domain_mask(i_begin: int, hull: wp.array(dtype=wp.uint8), dims: wp.vec3i, g2w: wp.mat44, num_views: int,
                cams: wp.array(dtype=Camera), blocks: wp.array(dtype=BlockView),
                block_status: wp.array(dtype=wp.uint8), domain: wp.array(dtype=wp.uint8)):
    n = wp.tid() + i_begin
    inside = hull[n] != wp.uint8(0)
    if inside:
        ijk = voxel_ijk(n, dims)
        for v in range(num_views):
            b = block_of_voxel(cams[v], blocks[v], g2w, ijk)
            if b >= 0 and block_status[b] == wp.uint8(BLOCK_BACKGROUND):
                inside = False
                break
    if inside:
        domain[n] = wp.uint8(1)
    else:
        domain[n] = wp.uint8(0)


@wp.kernel
def assign_rays(n_begin: int, view: int, dom: wp.array(dtype=wp.int32), dims: wp.vec3i, g2w: wp.mat44,
                cams: wp.array(dtype=Camera), blocks: wp.array(dtype=BlockView),
                block_status: wp.array(dtype=wp.uint8), ray_of: wp.array(dtype=wp.int32)):
    """One view's constraint ray (certain-object block) of each domain voxel, -1 for none."""
    t = wp.tid() + n_begin
    b = block_of_voxel(cams[view], blocks[view], g2w, voxel_ijk(dom[t], dims))
    r = NO_RAY
    if b >= 0 and block_status[b] == wp.uint8(BLOCK_OBJECT):
        r = b
    ray_of[t] = r


# ---------------------------------------------------------------- optimize


@wp.func
def neighbour_pull_at(u: wp.array(dtype=wp.float32), g: wp.array(dtype=wp.float32), gi: float, n: int,
                      inside: bool):
    """(g_{i~j} u_j, g_{i~j}) of the neighbour at flat index ``n``; beyond the grid (``inside``
    false) u = 0 and g_j = g_i."""
    if not inside:
        return wp.vec2(0.0, gi)
    w = 0.5 * (gi + g[n])
    return wp.vec2(w * u[n], w)


@wp.func
def sor_value(un: float, acc: wp.vec2, omega: float, regional: wp.array(dtype=wp.float32), has_regional: int,
              n: int):
    """(18)'s new u at voxel n from its neighbours' (sum w u_j, sum w), clipped to [0, 1]."""
    new = (1.0 - omega) * un
    if acc[1] > 0.0:
        pull = acc[0]
        if has_regional != 0:
            pull -= regional[n]
        new += omega * pull / acc[1]
    return wp.clamp(new, 0.0, 1.0)


@wp.func
def neighbour_pull(u: wp.array(dtype=wp.float32), g: wp.array(dtype=wp.float32), dims: wp.vec3i, gi: float,
                   i: int, j: int, k: int):
    """(g_{i~j} u_j, g_{i~j}) of one neighbour; beyond the grid u = 0 and g_j = g_i."""
    inside = i >= 0 and j >= 0 and k >= 0 and i < dims[0] and j < dims[1] and k < dims[2]
    return neighbour_pull_at(u, g, gi, (i * dims[1] + j) * dims[2] + k, inside)


@wp.kernel
def sor_update(t0: int, voxels: wp.array(dtype=wp.int32), u: wp.array(dtype=wp.float32),
               g: wp.array(dtype=wp.float32), dims: wp.vec3i, omega: float,
               regional: wp.array(dtype=wp.float32), has_regional: int):
    """(18) at domain voxels of one colour (no two of them neighbours, so in any order); with a
    regional term f (energy + sum f u) the update solves sum_j w_ij (u_i - u_j) + f_i = 0 for u_i."""
    n = voxels[t0 + wp.tid()]
    ijk = voxel_ijk(n, dims)
    i = ijk[0]
    j = ijk[1]
    k = ijk[2]
    gi = g[n]
    acc = neighbour_pull(u, g, dims, gi, i - 1, j, k)
    acc += neighbour_pull(u, g, dims, gi, i + 1, j, k)
    acc += neighbour_pull(u, g, dims, gi, i, j - 1, k)
    acc += neighbour_pull(u, g, dims, gi, i, j + 1, k)
    acc += neighbour_pull(u, g, dims, gi, i, j, k - 1)
    acc += neighbour_pull(u, g, dims, gi, i, j, k + 1)
    u[n] = sor_value(u[n], acc, omega, regional, has_regional, n)


@wp.kernel
def sor_columns(c_begin: int, columns: wp.array(dtype=wp.vec3i), colour: int, domain: wp.array(dtype=wp.uint8),
                u: wp.array(dtype=wp.float32), g: wp.array(dtype=wp.float32), dims: wp.vec3i, omega: float,
                regional: wp.array(dtype=wp.float32), has_regional: int):
    """:func:`sor_update` on the CPU, a thread per column (i, j) of the domain: ``columns`` holds
    (i * ny + j, first k, last k + 1) of its domain voxels, and the thread updates every other
    voxel of that range, those of ``colour``, that lie in the domain. Walking a column in memory
    order with i and j known measured twice as fast as a voxel list's index arithmetic and
    gathers (the same u: no two voxels of one colour are neighbours)."""
    col = columns[c_begin + wp.tid()]
    i = col[0] / dims[1]
    j = col[0] % dims[1]
    k = col[1]
    if (i + j + k) % 2 != colour:
        k += 1
    sx = dims[1] * dims[2]
    sy = dims[2]
    base = col[0] * dims[2]
    while k < col[2]:
        n = base + k
        if domain[n] != wp.uint8(0):
            gi = g[n]
            acc = wp.vec2(0.0, 0.0)
            acc += neighbour_pull_at(u, g, gi, n - sx, i > 0)
            acc += neighbour_pull_at(u, g, gi, n + sx, i + 1 < dims[0])
            acc += neighbour_pull_at(u, g, gi, n - sy, j > 0)
            acc += neighbour_pull_at(u, g, gi, n + sy, j + 1 < dims[1])
            acc += neighbour_pull_at(u, g, gi, n - 1, k > 0)
            acc += neighbour_pull_at(u, g, gi, n + 1, k + 1 < dims[2])
            u[n] = sor_value(u[n], acc, omega, regional, has_regional, n)
        k += 2


# ---------------------------------------------------------------- project


@wp.kernel
def count_ray_voxels(ray_of: wp.array(dtype=wp.int32), counts: wp.array(dtype=wp.int32)):
    """Per constraint ray of one view, its domain voxels (one thread on the CPU: atomics)."""
    t = wp.tid()
    r = ray_of[t]
    if r >= 0:
        wp.atomic_add(counts, r, 1)


@wp.kernel
def list_ray_voxels(dom: wp.array(dtype=wp.int32), ray_of: wp.array(dtype=wp.int32),
                    cursor: wp.array(dtype=wp.int32), members: wp.array(dtype=wp.int32)):
    """Each domain voxel of one view's rays into its ray's run of ``members`` (its grid index);
    ``cursor`` starts at each run's first slot. The order within a run does not matter: the
    sums over it are fixed point."""
    t = wp.tid()
    r = ray_of[t]
    if r >= 0:
        members[wp.atomic_add(cursor, r, 1)] = dom[t]


PROJECT_LANES = 32  # threads per ray on a GPU (one warp)


@wp.func
def four_members(members: wp.array(dtype=wp.int32), i: int, lanes: int):
    """A lane's next four voxels of a ray, loaded before any is used: a ray's lanes otherwise
    wait out one member-then-u load chain after another (the projection's time on a GPU)."""
    return wp.vec4i(members[i], members[i + lanes], members[i + 2 * lanes], members[i + 3 * lanes])


@wp.func
def members_fixed_sum(u: wp.array(dtype=wp.float32), members: wp.array(dtype=wp.int32), first: int, end: int,
                      lane: int, lanes: int):
    """The fixed-point sum of u over every lanes-th voxel of a ray from its lane-th: the same
    total, to the bit, however the ray is split."""
    total = wp.int64(0)
    i = first + lane
    while i + 3 * lanes < end:
        quad = four_members(members, i, lanes)
        total += (to_fixed(u[quad[0]]) + to_fixed(u[quad[1]])) + (to_fixed(u[quad[2]]) + to_fixed(u[quad[3]]))
        i += 4 * lanes
    while i < end:
        total += to_fixed(u[members[i]])
        i += lanes
    return total


@wp.func
def ray_increment(total: wp.int64, n: float, q: float, thickness: float):
    """Dykstra's new increment of a ray of n voxels whose u sums to ``total`` (fixed point),
    with ``q`` its previous one: the least that lifts the sum without q to ``thickness``."""
    return wp.max(0.0, (thickness - (wp.float32(wp.float64(total) / wp.float64(FIXED_ONE)) - n * q)) / n)


@wp.func
def add_to_members(u: wp.array(dtype=wp.float32), members: wp.array(dtype=wp.int32), first: int, end: int,
                   lane: int, lanes: int, d: float):
    i = first + lane
    while i + 3 * lanes < end:
        quad = four_members(members, i, lanes)
        before = wp.vec4(u[quad[0]], u[quad[1]], u[quad[2]], u[quad[3]])
        u[quad[0]] = before[0] + d
        u[quad[1]] = before[1] + d
        u[quad[2]] = before[2] + d
        u[quad[3]] = before[3] + d
        i += 4 * lanes
    while i < end:
        m = members[i]
        u[m] = u[m] + d
        i += lanes


@wp.kernel
def project_rays(t_begin: int, rays: wp.array(dtype=wp.int32), u: wp.array(dtype=wp.float32),
                 members: wp.array(dtype=wp.int32), ray_start: wp.array(dtype=wp.int32),
                 kept: wp.array(dtype=wp.float32), dykstra: int, thickness: float, changed: wp.array(dtype=wp.int32)):
    """Halfspace sum >= thickness (the paper's delta, in voxels) for one ray of the list
    ``rays`` (flat block indices of rays that hold voxels): one increment spread evenly over the
    ray's voxels. With ``dykstra`` the ray's previous increment is taken out first and the new
    one kept (17), and ``changed[0]`` set where it moves (u moves only then). The rays of one
    view hold disjoint voxels, so a view's rays project in parallel."""
    r = rays[wp.tid() + t_begin]
    first = ray_start[r]
    end = ray_start[r + 1]
    q = float(0.0)
    if dykstra != 0:
        q = kept[r]
    a = ray_increment(members_fixed_sum(u, members, first, end, 0, 1), float(end - first), q, thickness)
    if dykstra != 0:
        if a != q:
            changed[0] = 1
        kept[r] = a
    if a != q:
        add_to_members(u, members, first, end, 0, 1, a - q)


# A met ray's projection is skipped (the CPU's) while its slack, less what the blocks of voxels it
# crosses may have moved since, stays above this: far above the rounding of the sums it compares.
SKIP_MARGIN = wp.constant(1.0e-3)
BLOCK_EDGE = wp.constant(8)  # voxels per edge of a block whose moves are bounded together
RUN_MOST = wp.constant(255)  # voxels of one run at most (a run is packed as block * 256 + count)
RAY_SKIPPED = wp.constant(0)
RAY_STEPPED = wp.constant(1)
RAY_MOVES = wp.constant(2)


@wp.kernel
def voxel_blocks(n_begin: int, dims: wp.vec3i, blocks: wp.vec3i, out: wp.array(dtype=wp.int32)):
    """Each voxel's block of BLOCK_EDGE^3 voxels (flat over the grid of blocks)."""
    n = wp.tid() + n_begin
    ijk = voxel_ijk(n, dims)
    out[n] = ((ijk[0] / BLOCK_EDGE) * blocks[1] + ijk[1] / BLOCK_EDGE) * blocks[2] + ijk[2] / BLOCK_EDGE


RUNS_HELD = 8  # blocks of one slab of blocks a ray's listing holds at once
vec_runs = wp.types.vector(length=RUNS_HELD, dtype=wp.int32)


@wp.func
def put_run(runs: wp.array(dtype=wp.int32), at: int, block: int, count: int):
    if runs.shape[0] > 0:
        runs[at] = (block << 8) + count


@wp.kernel
def list_block_runs(p_begin: int, rays: wp.array(dtype=wp.int32), members: wp.array(dtype=wp.int32),
                    ray_start: wp.array(dtype=wp.int32), block_of: wp.array(dtype=wp.int32), slab_blocks: int,
                    run_start: wp.array(dtype=wp.int32), runs: wp.array(dtype=wp.int32),
                    run_count: wp.array(dtype=wp.int32)):
    """The blocks a ray's voxels lie in, each with its count of them (block * 256 + count, a
    block of more than RUN_MOST voxels in several), from ``run_start[p]`` on; with ``runs``
    empty, only each ray's count of them into ``run_count[p]``. The members run in grid order,
    so the blocks of one slab across the first axis (``slab_blocks`` of them) come together:
    they are counted in a few slots (RUNS_HELD), written out when the slab ends or the slots
    are full. On sample:cup at 128^3 a ray's voxels lay in 14 blocks; runs of consecutive
    voxels in one block were 23."""
    p = wp.tid() + p_begin
    r = rays[p]
    out = int(0)
    held_block = vec_runs()
    held_count = vec_runs()
    held = int(0)
    slab_end = int(-1)  # the first block past the slab held
    for i in range(ray_start[r], ray_start[r + 1]):
        b = block_of[members[i]]
        if b >= slab_end:
            for h in range(held):
                put_run(runs, run_start[p] + out, held_block[h], held_count[h])
                out += 1
            held = 0
            slab_end = (b / slab_blocks + 1) * slab_blocks
        found = int(-1)
        for h in range(held):
            if held_block[h] == b:
                found = h
        if found >= 0 and held_count[found] == RUN_MOST:
            put_run(runs, run_start[p] + out, b, RUN_MOST)
            out += 1
            held_count[found] = 0
        if found < 0:
            if held == RUNS_HELD:
                for h in range(held):
                    put_run(runs, run_start[p] + out, held_block[h], held_count[h])
                    out += 1
                held = 0
            found = held
            held_block[found] = b
            held_count[found] = 0
            held += 1
        held_count[found] = held_count[found] + 1
    for h in range(held):
        put_run(runs, run_start[p] + out, held_block[h], held_count[h])
        out += 1
    run_count[p] = out


@wp.func
def moves_bound(runs: wp.array(dtype=wp.int32), first: int, end: int, block_moves: wp.array(dtype=wp.float64)):
    """Sum over a ray's runs of its voxels times their block's bound on the moves of any voxel.
    Four partial sums: one chain of float64 additions held the check at its latency."""
    s0 = wp.float64(0.0)
    s1 = wp.float64(0.0)
    s2 = wp.float64(0.0)
    s3 = wp.float64(0.0)
    i = first
    while i + 3 < end:
        e0 = runs[i]
        e1 = runs[i + 1]
        e2 = runs[i + 2]
        e3 = runs[i + 3]
        s0 += wp.float64(e0 & 255) * block_moves[e0 >> 8]
        s1 += wp.float64(e1 & 255) * block_moves[e1 >> 8]
        s2 += wp.float64(e2 & 255) * block_moves[e2 >> 8]
        s3 += wp.float64(e3 & 255) * block_moves[e3 >> 8]
        i += 4
    while i < end:
        e = runs[i]
        s0 += wp.float64(e & 255) * block_moves[e >> 8]
        i += 1
    return (s0 + s1) + (s2 + s3)


@wp.kernel
def step_rays_unless_met(p_begin: int, rays: wp.array(dtype=wp.int32), ray_view: wp.array(dtype=wp.int32),
                         u: wp.array(dtype=wp.float32), members: wp.array(dtype=wp.int32),
                         ray_start: wp.array(dtype=wp.int32), kept: wp.array(dtype=wp.float32), thickness: float,
                         run_start: wp.array(dtype=wp.int32), runs: wp.array(dtype=wp.int32),
                         block_moves: wp.array(dtype=wp.float64), slack: wp.array(dtype=wp.float32),
                         moves_then: wp.array(dtype=wp.float64), moving: wp.array(dtype=wp.int32),
                         view_moving: wp.array(dtype=wp.int32)):
    """Dykstra's step (:func:`project_rays`) of the rays at positions p of ``rays``, several
    views' at once, as far as it moves nothing: a ray whose step would move u is only noted
    (``moving[p]`` RAY_MOVES, and its view in ``view_moving``), for :func:`move_rays`; one
    stepped without a move is RAY_STEPPED, one skipped RAY_SKIPPED. Up to the first view with a
    moving ray, the steps are those of the views in turn; the later views' are taken again once
    it has moved.

    A ray sure to be met is skipped: its step moves nothing when it keeps no increment and its
    voxels sum to the thickness or more; the sum stood ``slack[p]`` above it at its last step,
    and has fallen since by at most the moves of its voxels, which ``block_moves`` bounds per
    block (``moves_then[p]``: that bound's sum over the ray then)."""
    p = wp.tid() + p_begin
    moving[p] = RAY_SKIPPED
    r = rays[p]
    q = kept[r]
    bound = moves_bound(runs, run_start[p], run_start[p + 1], block_moves)
    if q == 0.0 and wp.float64(slack[p]) - (bound - moves_then[p]) > wp.float64(SKIP_MARGIN):
        return
    moving[p] = RAY_STEPPED
    first = ray_start[r]
    end = ray_start[r + 1]
    total = members_fixed_sum(u, members, first, end, 0, 1)
    n = float(end - first)
    a = ray_increment(total, n, q, thickness)
    if a != q:
        moving[p] = RAY_MOVES
        view_moving[ray_view[p]] = 1
        return
    slack[p] = wp.float32(wp.float64(total) / wp.float64(FIXED_ONE)) - thickness
    moves_then[p] = bound


@wp.kernel
def move_rays(p_begin: int, rays: wp.array(dtype=wp.int32), u: wp.array(dtype=wp.float32),
              members: wp.array(dtype=wp.int32), ray_start: wp.array(dtype=wp.int32), kept: wp.array(dtype=wp.float32),
              thickness: float, changed: wp.array(dtype=wp.int32), run_start: wp.array(dtype=wp.int32),
              runs: wp.array(dtype=wp.int32), block_moves: wp.array(dtype=wp.float64),
              slack: wp.array(dtype=wp.float32), moves_then: wp.array(dtype=wp.float64),
              moving: wp.array(dtype=wp.int32)):
    """The steps of one view's rays that :func:`step_rays_unless_met` found moving, taken; each
    move added to its blocks' bounds. One thread: the view's rays share blocks."""
    p = wp.tid() + p_begin
    if moving[p] != RAY_MOVES:
        return
    moving[p] = RAY_STEPPED
    r = rays[p]
    q = kept[r]
    first = ray_start[r]
    end = ray_start[r + 1]
    total = members_fixed_sum(u, members, first, end, 0, 1)
    n = float(end - first)
    a = ray_increment(total, n, q, thickness)
    kept[r] = a
    slack[p] = wp.float32(wp.float64(total) / wp.float64(FIXED_ONE)) + n * (a - q) - thickness
    moves_then[p] = moves_bound(runs, run_start[p], run_start[p + 1], block_moves)
    if a != q:
        changed[0] = 1
        add_to_members(u, members, first, end, 0, 1, a - q)
        for i in range(run_start[p], run_start[p + 1]):
            b = runs[i] >> 8
            block_moves[b] = block_moves[b] + wp.float64(wp.abs(a - q))


@wp.kernel
def add_block_moves(t_begin: int, active: wp.array(dtype=wp.int32), block_dom_start: wp.array(dtype=wp.int32),
                    dom_by_block: wp.array(dtype=wp.int32), u: wp.array(dtype=wp.float32),
                    u_then: wp.array(dtype=wp.float32), block_moves: wp.array(dtype=wp.float64)):
    """Per block holding domain voxels: the most any of them moved since ``u_then`` (their u
    then, in ``dom_by_block`` order) added to its bound, and ``u_then`` set to u now."""
    t = wp.tid() + t_begin
    most = float(0.0)
    for i in range(block_dom_start[t], block_dom_start[t + 1]):
        x = u[dom_by_block[i]]
        most = wp.max(most, wp.abs(x - u_then[i]))
        u_then[i] = x
    if most > 0.0:
        b = active[t]
        block_moves[b] = block_moves[b] + wp.float64(most)


@wp.kernel
def project_rays_lanes(t_begin: int, rays: wp.array(dtype=wp.int32), u: wp.array(dtype=wp.float32),
                       members: wp.array(dtype=wp.int32), ray_start: wp.array(dtype=wp.int32),
                       kept: wp.array(dtype=wp.float32), dykstra: int, thickness: float,
                       changed: wp.array(dtype=wp.int32)):
    """:func:`project_rays` on a GPU, launched tiled with a block per ray: its lanes take every
    block_dim-th voxel, their sums added in a tile (fixed point: the same u to the bit). One
    thread walking a ray of a few hundred voxels left the card mostly waiting on memory. Not on
    the CPU: there a tiled kernel's scratch is one arena, which launches on several threads at
    once overrun."""
    t, lane = wp.tid()
    r = rays[t + t_begin]
    lanes = wp.block_dim()
    first = ray_start[r]
    end = ray_start[r + 1]
    q = float(0.0)
    if dykstra != 0:
        q = kept[r]  # read before the sum's barrier: lane 0 writes it after
    total = wp.tile_extract(wp.tile_sum(wp.tile(members_fixed_sum(u, members, first, end, lane, lanes))), 0)
    a = ray_increment(total, float(end - first), q, thickness)
    if dykstra != 0 and lane == 0:
        if a != q:
            changed[0] = 1
        kept[r] = a
    if a != q:
        add_to_members(u, members, first, end, lane, lanes, a - q)


@wp.kernel
def ray_max(r_begin: int, u: wp.array(dtype=wp.float32), members: wp.array(dtype=wp.int32),
            ray_start: wp.array(dtype=wp.int32), out: wp.array(dtype=wp.float32)):
    """Per constraint ray, the maximum of u over its voxels (-1 for a ray without any)."""
    r = wp.tid() + r_begin
    best = float(-1.0)
    for i in range(ray_start[r], ray_start[r + 1]):
        best = wp.max(best, u[members[i]])
    out[r] = best


@wp.kernel
def box_project(n_begin: int, u: wp.array(dtype=wp.float32), dom: wp.array(dtype=wp.int32),
                kept: wp.array(dtype=wp.float32), dykstra: int, changed: wp.array(dtype=wp.int32)):
    """u clipped to [0, 1] on the domain; with ``dykstra`` the voxel's previous increment taken
    out first and the new one kept, and ``changed[0]`` set where u or that increment moves."""
    t = wp.tid() + n_begin
    n = dom[t]
    before = u[n]
    y = before
    if dykstra != 0:
        y = y - kept[t]
    c = wp.clamp(y, 0.0, 1.0)
    if dykstra != 0:
        increment = c - y
        if c != before or increment != kept[t]:
            changed[0] = 1
        kept[t] = increment
    u[n] = c


# ---------------------------------------------------------------- energy


@wp.kernel
def energy_columns(t_begin: int, columns: wp.array(dtype=wp.vec3i), u: wp.array(dtype=wp.float32),
                   rho: wp.array(dtype=wp.float32), dims: wp.vec3i, regional: wp.array(dtype=wp.float32),
                   has_regional: int, eps: float, g: wp.array(dtype=wp.float32), out: wp.array2d(dtype=wp.float64)):
    """Column sums of rho |grad u|, the mean of the forward- and backward-difference norms: a
    jump between two voxels costs the mean of their rho, whichever side holds the low value;
    plus f u with a regional term f. With ``g`` not empty, each voxel's diffusivity
    rho / |central-difference gradient|_eps too, from the same reads: the solver's energy after
    an iteration and the next iteration's diffusivity read the same u. ``columns`` holds
    (i * ny + j, first k, last k + 1) of the voxels to visit, a thread per column: outside them u
    and its neighbours are 0, so their terms are 0, and no one reads their g."""
    col = columns[t_begin + wp.tid()]
    i = col[0] / dims[1]
    j = col[0] % dims[1]
    acc = wp.float64(0.0)
    for k in range(col[1], col[2]):
        n = (i * dims[1] + j) * dims[2] + k
        c = u[n]
        xp = value_at(u, dims, i + 1, j, k)
        yp = value_at(u, dims, i, j + 1, k)
        zp = value_at(u, dims, i, j, k + 1)
        xm = value_at(u, dims, i - 1, j, k)
        ym = value_at(u, dims, i, j - 1, k)
        zm = value_at(u, dims, i, j, k - 1)
        fx = xp - c
        fy = yp - c
        fz = zp - c
        bx = c - xm
        by = c - ym
        bz = c - zm
        norm = wp.sqrt(fx * fx + fy * fy + fz * fz) + wp.sqrt(bx * bx + by * by + bz * bz)
        acc += wp.float64(0.5 * rho[n] * norm)
        if has_regional != 0:
            acc += wp.float64(regional[n] * c)
        if g.shape[0] > 0:
            gx = 0.5 * (xp - xm)
            gy = 0.5 * (yp - ym)
            gz = 0.5 * (zp - zm)
            g[n] = rho[n] / wp.sqrt(gx * gx + gy * gy + gz * gz + eps * eps)
    out[i, j] = acc


# ---------------------------------------------------------------- resample


@wp.func
def clamped_at(u: wp.array(dtype=wp.float32), dims: wp.vec3i, i: int, j: int, k: int):
    ii = wp.clamp(i, 0, dims[0] - 1)
    jj = wp.clamp(j, 0, dims[1] - 1)
    kk = wp.clamp(k, 0, dims[2] - 1)
    return u[(ii * dims[1] + jj) * dims[2] + kk]


@wp.kernel
def resample_trilinear(n_begin: int, coarse: wp.array(dtype=wp.float32), coarse_dims: wp.vec3i, dims: wp.vec3i,
                       fine_to_coarse: wp.mat44, out: wp.array(dtype=wp.float32)):
    n = wp.tid() + n_begin
    ijk = voxel_ijk(n, dims)
    centre = wp.vec3(float(ijk[0]) + 0.5, float(ijk[1]) + 0.5, float(ijk[2]) + 0.5)
    c = wp.transform_point(fine_to_coarse, centre)
    x = wp.clamp(c[0] - 0.5, 0.0, float(coarse_dims[0] - 1))
    y = wp.clamp(c[1] - 0.5, 0.0, float(coarse_dims[1] - 1))
    z = wp.clamp(c[2] - 0.5, 0.0, float(coarse_dims[2] - 1))
    i0 = int(wp.floor(x))
    j0 = int(wp.floor(y))
    k0 = int(wp.floor(z))
    fx = x - float(i0)
    fy = y - float(j0)
    fz = z - float(k0)
    acc = float(0.0)
    for corner in range(8):
        di = corner / 4
        dj = (corner / 2) % 2
        dk = corner % 2
        w = wp.where(di == 1, fx, 1.0 - fx) * wp.where(dj == 1, fy, 1.0 - fy) * wp.where(dk == 1, fz, 1.0 - fz)
        acc += w * clamped_at(coarse, coarse_dims, i0 + di, j0 + dj, k0 + dk)
    out[n] = acc

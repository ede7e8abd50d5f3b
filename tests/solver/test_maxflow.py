"""The max-flow engines against SciPy's maximum_flow on random grid graphs, and their cuts priced."""

import os

import numpy as np
import pytest

from volrecon.errors import InputError
from volrecon.methods.graph_cut.maxflow import GridGraph, cut_capacity, min_cut, reference_max_flow

OFFSETS = [(1, 0, 0), (0, 1, 0), (0, 0, 1), (0, 0, 0), (1, 1, 0), (0, -1, 1), (-2, 0, 1)]


def random_graph(seed: int) -> GridGraph:
    """Integer capacities on a random grid with 1-3 channels and a random stencil."""
    rng = np.random.default_rng(seed)
    shape = tuple(int(s) for s in rng.integers(2, 7, 3))
    channels = int(rng.integers(1, 4))
    full = (channels,) + shape
    src = rng.integers(0, 12, full) * (rng.random(full) < 0.25)
    snk = rng.integers(0, 12, full) * (rng.random(full) < 0.25)
    g = GridGraph(shape, channels, src.astype(float), snk.astype(float))
    for a in range(channels):
        for b in range(channels):
            for o in OFFSETS:
                if (a == b and o == (0, 0, 0)) or rng.random() < 0.4:
                    continue
                g.add_edges(a, b, o, rng.integers(0, 9, shape), rng.integers(0, 9, shape))
    return g


def engines(device):
    return [("bk", "cpu"), ("push_relabel", device)]


@pytest.mark.parametrize("seed", range(8))
def test_engines_match_scipy(device, seed):
    g = random_graph(seed)
    want = reference_max_flow(g)
    assert want > 0  # the random graphs do carry flow, so the comparison means something
    for engine, dev in engines(device):
        cut = min_cut(g, engine=engine, device=dev)
        assert cut.engine == engine
        assert cut.flow == pytest.approx(want, rel=1e-6), engine
        # A cut of capacity equal to the maximum flow is a minimum cut.
        assert cut_capacity(g, cut.source_side) == pytest.approx(want, rel=1e-9), engine


@pytest.mark.parametrize("seed", range(6))
def test_bk_joins_the_nodes_tied_to_the_sink_to_it(seed):
    """Nodes tied to the sink by an infinite capacity (the volumetric graph's voxels off the
    hull) join the sink before BK cuts: the flow is SciPy's on the same graph with a finite
    stand-in for infinity that no minimum cut crosses, and those nodes lie on the sink's side."""
    g = random_graph(seed)
    tied = np.random.default_rng(100 + seed).random(g.sink.shape) < 0.3
    g.sink = np.where(tied, np.inf, g.sink)
    # Every node on the sink's side costs the source capacities alone: less than the stand-in.
    stand_in = float(g.source.sum() + g.sink[~tied].sum() + sum(e.capacity.sum() + e.reverse.sum() for e in g.edges) + 1)
    want = reference_max_flow(GridGraph(g.grid_shape, g.channels, g.source, np.where(tied, stand_in, g.sink), g.edges))
    cut = min_cut(g, engine="bk")
    assert cut.report["nodes"] == g.num_nodes - int(tied.sum())
    assert cut.flow == pytest.approx(want, rel=1e-9)
    assert not cut.source_side[tied].any()
    assert cut_capacity(g, cut.source_side) == pytest.approx(want, rel=1e-9)


def test_bk_with_every_node_tied_to_the_sink():
    src = np.arange(8, dtype=float).reshape(1, 2, 2, 2)
    g = GridGraph((2, 2, 2), 1, src, np.full((1, 2, 2, 2), np.inf))
    g.add_edges(0, 0, (0, 0, 1), 5.0)
    cut = min_cut(g, engine="bk")
    assert cut.flow == pytest.approx(src.sum()) and not cut.source_side.any()


def test_fractional_and_infinite_capacities(device):
    """Float capacities, infinite terminal links and one-way (constraint) edges: both engines
    give the same flow, within the push-relabel quantisation, and finite cuts of that capacity."""
    rng = np.random.default_rng(7)
    shape = (6, 5, 9)
    src, snk = np.zeros((1,) + shape), np.zeros((1,) + shape)
    src[0, :, :, 0] = np.inf
    snk[0, :, :, -1] = np.inf
    g = GridGraph(shape, 1, src, snk)
    g.add_edges(0, 0, (0, 0, 1), rng.random(shape) + 0.01, np.full(shape, np.inf))
    g.add_edges(0, 0, (1, 0, 0), 0.3 * rng.random(shape))
    g.add_edges(0, 0, (0, 1, 0), 0.3 * rng.random(shape))
    flows = []
    for engine, dev in engines(device):
        cut = min_cut(g, engine=engine, device=dev)
        capacity = cut_capacity(g, cut.source_side)
        assert np.isfinite(capacity)
        assert capacity == pytest.approx(cut.flow, rel=1e-6), engine
        # The cut crosses every column once: source side is a prefix of each column.
        side = cut.source_side[0]
        assert np.all(side[..., 0]) and not np.any(side[..., -1])
        assert np.all(np.diff(side.astype(int), axis=-1) <= 0), engine
        flows.append(cut.flow)
    assert flows[0] == pytest.approx(flows[1], rel=1e-6)


def test_infinite_cut_is_refused(device):
    src, snk = np.zeros((1, 2, 2, 2)), np.zeros((1, 2, 2, 2))
    src[0, 0, 0, 0] = np.inf
    snk[0, 0, 0, 1] = np.inf
    g = GridGraph((2, 2, 2), 1, src, snk)
    g.add_edges(0, 0, (0, 0, 1), np.inf)
    for engine, dev in engines(device):
        with pytest.raises(InputError, match="infinite"):
            min_cut(g, engine=engine, device=dev)


@pytest.mark.parametrize("mutate, message", [
    (lambda g: g.source.__setitem__((0, 0, 0, 0), -1.0), "non-negative"),
    (lambda g: g.sink.__setitem__((0, 0, 0, 0), np.nan), "NaN"),
    (lambda g: setattr(g, "source", np.zeros((2, 2, 2))), "shape"),
    (lambda g: g.add_edges(0, 3, (1, 0, 0), 1.0), "channels"),
    (lambda g: g.add_edges(0, 0, (0, 0, 0), 1.0), "itself"),
], ids=["negative", "nan", "shape", "channel", "self-loop"])
def test_bad_graphs_are_refused(mutate, message):
    g = GridGraph((2, 2, 2), 1, np.zeros((1, 2, 2, 2)), np.zeros((1, 2, 2, 2)))
    mutate(g)
    with pytest.raises(InputError, match=message):
        min_cut(g, engine="bk")
    with pytest.raises(InputError, match="engine"):
        min_cut(GridGraph((2, 2, 2), 1, np.zeros((1, 2, 2, 2)), np.zeros((1, 2, 2, 2))), engine="magic")


def test_push_relabel_can_be_cancelled(device):
    from volrecon.errors import Cancelled

    def stop():
        raise Cancelled("stopped")

    with pytest.raises(Cancelled):
        min_cut(random_graph(1), engine="push_relabel", device=device, check_cancel=stop)


def _random_grid_graph(n: int, seed: int = 0):
    from volrecon.methods.graph_cut.maxflow import GridGraph

    rng = np.random.default_rng(seed)
    g = GridGraph(grid_shape=(n, n, n), channels=1, source=rng.random((1, n, n, n)), sink=rng.random((1, n, n, n)))
    for offset in ((1, 0, 0), (0, 1, 0), (0, 0, 1)):
        g.add_edges(0, 0, offset, rng.random((n, n, n)) * 3)
    return g


def test_a_large_bk_cut_in_a_child_process_is_the_same_cut():
    from volrecon.methods.graph_cut import maxflow

    graph = _random_grid_graph(48)  # above BK_IN_PROCESS_NODES: cut in a child when cancellable
    assert graph.num_nodes >= maxflow.BK_IN_PROCESS_NODES
    here = maxflow.min_cut(graph, engine="bk")
    there = maxflow.min_cut(graph, engine="bk", check_cancel=lambda: None)
    assert "process" in there.seconds and "process" not in here.seconds
    assert there.flow == here.flow
    np.testing.assert_array_equal(there.source_side, here.source_side)


def test_a_cancel_ends_a_long_bk_cut_at_once():
    import time

    from volrecon.errors import Cancelled
    from volrecon.methods.graph_cut import maxflow

    graph = _random_grid_graph(90)  # several seconds of cutting on two cores
    pressed = []

    def cancel():
        if time.perf_counter() - start > 1.0:  # past the child's start, in the middle of the cut
            pressed.append(time.perf_counter())
            raise Cancelled("reconstruction cancelled")

    start = time.perf_counter()
    with pytest.raises(Cancelled):
        maxflow.min_cut(graph, engine="bk", check_cancel=cancel)
    assert time.perf_counter() - pressed[0] < 0.3


def test_the_child_imports_its_module_without_the_packages_init_files(tmp_path):
    """A child starts from its module's folder alone: package __init__ files that would fail (or,
    as volrecon's, import every method) do not run, and the module's own imports still resolve."""
    import subprocess
    import sys

    from volrecon import worker

    leaf = tmp_path / "outer" / "inner"
    leaf.mkdir(parents=True)
    for folder in (tmp_path / "outer", leaf):
        (folder / "__init__.py").write_text("raise RuntimeError('a package __init__ ran')\n")
    (tmp_path / "outer" / "helper.py").write_text("WORD = 'helped'\n")
    (leaf / "work.py").write_text("from ..helper import WORD\n\ndef _child_main():\n    print('child', WORD)\n")
    done = subprocess.run([sys.executable, "-c", worker.CHILD_START, str(tmp_path), "outer.inner.work"],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "child helped"
    # Packages that are no folders of the root given: imported as usual, from the path.
    for folder in (tmp_path / "outer", leaf):
        (folder / "__init__.py").write_text("")
    done = subprocess.run([sys.executable, "-c", worker.CHILD_START, str(tmp_path / "elsewhere"), "outer.inner.work"],
                          capture_output=True, text=True, timeout=60, env={**os.environ, "PYTHONPATH": str(tmp_path)})
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "child helped"
    from volrecon.methods.graph_cut import maxflow

    assert worker._packages_root(maxflow.__name__) == os.path.dirname(os.path.dirname(os.path.dirname(
        os.path.dirname(maxflow.__file__))))

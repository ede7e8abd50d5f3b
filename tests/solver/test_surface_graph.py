"""The embedded graphs of Paris, Sillion & Quan (section III): cut capacity = functional, global minimum."""

import itertools

import numpy as np
import pytest

from volrecon.methods.graph_cut.surface_graph import (HeightFieldTerms, cut_of_height, functional, height_field_graph, height_of_cut,
                               solve_height_field)
from volrecon.methods.graph_cut.maxflow import cut_capacity


def random_terms(rng, shape, spacing=(1.0, 1.0, 1.0)):
    nx, ny, _ = shape
    return HeightFieldTerms(consistency=rng.random(shape), alpha_x=0.5 * rng.random((nx, ny)),
                            alpha_y=0.5 * rng.random((nx, ny)), beta_x=0.2 * rng.random((nx, ny)),
                            beta_y=0.2 * rng.random((nx, ny)), spacing=spacing)


@pytest.mark.parametrize("smoothing", ["convex", "linear"])
def test_cut_capacity_is_the_functional(smoothing):
    """For random height fields f, the cut f defines costs exactly C + S (+ A for the convex graph)."""
    rng = np.random.default_rng(3)
    for trial in range(20):
        shape = tuple(int(s) for s in rng.integers(2, 8, 3))
        terms = random_terms(rng, shape, spacing=tuple(rng.uniform(0.5, 2.0, 3)))
        g = height_field_graph(terms, smoothing=smoothing)
        f = rng.integers(0, shape[2], shape[:2])
        side = cut_of_height(f, terms, smoothing=smoothing)
        np.testing.assert_array_equal(height_of_cut(side), f)
        want = functional(terms, f, smoothing=smoothing)
        assert cut_capacity(g, side) == pytest.approx(want["total"], rel=1e-12)
        if smoothing == "convex" and np.abs(np.diff(f, axis=0)).max() > 1:
            assert want["A"] > 0  # the convex term is really in play


@pytest.mark.parametrize("smoothing", ["convex", "linear"])
def test_minimum_cut_is_the_global_minimum(device, smoothing):
    """On 2x3 columns of 3 voxels, the min cut's height field has the least functional of all 729."""
    rng = np.random.default_rng(11)
    for trial in range(4):
        terms = random_terms(rng, (2, 3, 3))
        best = min(functional(terms, np.array(f).reshape(2, 3), smoothing=smoothing)["total"]
                   for f in itertools.product(range(3), repeat=6))
        for engine, dev in (("bk", "cpu"), ("push_relabel", device)):
            f, cut = solve_height_field(terms, smoothing=smoothing, engine=engine, device=dev)
            assert cut.flow == pytest.approx(best, rel=1e-6)
            assert functional(terms, f, smoothing=smoothing)["total"] == pytest.approx(best, rel=1e-6)


def test_convex_term_prefers_a_ramp_to_a_step():
    """Uniform consistency: the linear graph prices a ramp and a step alike (Fig. 4); the convex one
    makes the ramp cheaper (Fig. 6), by beta times the step's excess height."""
    nx, nz = 6, 8
    terms = HeightFieldTerms(consistency=np.ones((nx, 1, nz)), alpha_x=np.ones((nx, 1)), alpha_y=np.ones((nx, 1)),
                             beta_x=np.full((nx, 1), 0.1), beta_y=np.full((nx, 1), 0.1))
    ramp = np.arange(nx).reshape(nx, 1)
    step = np.where(np.arange(nx) < nx // 2, 0, nx - 1).reshape(nx, 1)
    lin = [functional(terms, f, smoothing="linear")["total"] for f in (ramp, step)]
    con = [functional(terms, f, smoothing="convex")["total"] for f in (ramp, step)]
    assert lin[0] == pytest.approx(lin[1])
    assert con[1] - con[0] == pytest.approx(0.1 * (nx - 2))

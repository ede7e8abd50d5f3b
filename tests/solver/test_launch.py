"""The launch helpers that spread a kernel over the CPU's cores: every item runs once, whatever
the split, and a cancel stops the work."""

import os
import threading

import numpy as np
import pytest

import volrecon as vr
from volrecon.device import launch_chunks, resolve_device, warp

wp = warp()


@wp.kernel
def _count_visits(begin: int, stamp: int, visits: wp.array(dtype=wp.int32), stamps: wp.array(dtype=wp.int32)):
    i = wp.tid() + begin
    visits[i] = visits[i] + 1  # each item belongs to one chunk: a second visit would show as 2
    stamps[i] = stamp


def _uneven_chunks(num: int, seed: int):
    cuts = np.sort(np.random.default_rng(seed).choice(np.arange(1, num), size=40, replace=False))
    bounds = np.concatenate([[0], cuts, [num]])
    return [(int(b0), int(b1 - b0)) for b0, b1 in zip(bounds[:-1], bounds[1:])] + [(num, 0)]


NUM_ITEMS = 5000


@pytest.fixture
def counters(device):
    """The device, and per item its visit count and the stamp of the worker that visited it."""
    dev = resolve_device(device)
    return dev, *(wp.zeros(NUM_ITEMS, dtype=wp.int32, device=dev.name) for _ in range(2))


def test_every_item_of_uneven_chunks_runs_once(counters):
    dev, visits, stamps = counters
    num = NUM_ITEMS
    workers = []
    lock = threading.Lock()

    def inputs_for(worker):
        with lock:
            workers.append(worker)
        return [7 + worker, visits, stamps]

    launch_chunks(_count_visits, _uneven_chunks(num, 0), dev, inputs_for)
    np.testing.assert_array_equal(visits.numpy(), np.ones(num, np.int32))
    # Each worker builds its inputs once, and every item carries its worker's own inputs.
    assert len(workers) == len(set(workers))
    assert set(np.unique(stamps.numpy())) <= {7 + w for w in workers}
    if dev.is_cuda:
        assert workers == [0]


def test_a_cancel_stops_the_chunks_and_raises(counters):
    dev, visits, stamps = counters
    num = NUM_ITEMS
    calls = []
    lock = threading.Lock()

    def check_cancel():
        with lock:
            calls.append(1)
            if len(calls) > 5:
                raise vr.Cancelled("reconstruction cancelled")

    with pytest.raises(vr.Cancelled):
        launch_chunks(_count_visits, _uneven_chunks(num, 1), dev, lambda w: [1, visits, stamps],
                      check_cancel=check_cancel)
    seen = visits.numpy()
    assert set(np.unique(seen)) <= {0, 1}
    # Five chunks of the 41 passed the check before the cancel; after it, each worker looked once
    # at most (one raised, the others saw it at their next chunk).
    assert 0 < np.count_nonzero(seen) < num
    assert len(calls) <= 5 + (1 if dev.is_cuda else os.cpu_count())


@pytest.mark.parametrize("cores", [2, 3, 5])
def test_every_item_of_the_slabs_runs_once_from_several_callers_at_once(counters, monkeypatch, cores):
    """Slabs on the kept helper threads: each item once, for any number of cores, while three
    callers launch at once (the helpers answer each caller's own slabs)."""
    import volrecon.device as device_module

    dev, visits, stamps = counters
    monkeypatch.setattr(device_module, "cpu_cores", lambda: cores)
    monkeypatch.setattr(device_module, "SLAB_MIN_WORK", 1)
    parts = np.array_split(np.arange(NUM_ITEMS), 3)

    def launch(part):
        for _ in range(20):
            device_module.launch_slabs(_count_visits, (len(part),), dev,
                                       lambda i0, part=part: [int(part[0]) + i0, 1, visits, stamps])

    callers = [threading.Thread(target=launch, args=(part,)) for part in parts]
    for caller in callers:
        caller.start()
    for caller in callers:
        caller.join()
    np.testing.assert_array_equal(visits.numpy(), np.full(NUM_ITEMS, 20, np.int32))


def test_a_slab_that_fails_raises_once_every_slab_is_done(counters, monkeypatch):
    """An error in a helper's slab reaches the caller, after the caller's own slab has run."""
    import volrecon.device as device_module

    dev, visits, stamps = counters
    monkeypatch.setattr(device_module, "cpu_cores", lambda: 3)
    monkeypatch.setattr(device_module, "SLAB_MIN_WORK", 1)

    def inputs_for(i0):
        if i0 > 0 and i0 >= NUM_ITEMS // 2:
            raise ValueError(f"slab at {i0}")
        return [i0, 1, visits, stamps]

    if dev.is_cuda:  # one launch, with the first slab's inputs: nothing fails
        device_module.launch_slabs(_count_visits, (NUM_ITEMS,), dev, inputs_for)
        assert visits.numpy().sum() == NUM_ITEMS
        return
    with pytest.raises(ValueError, match="slab at 3333"):
        device_module.launch_slabs(_count_visits, (NUM_ITEMS,), dev, inputs_for)
    seen = visits.numpy()  # slabs from 0, 1666 and 3333: the first two ran
    np.testing.assert_array_equal(seen, (np.arange(NUM_ITEMS) < 3333).astype(np.int32))


def test_the_helper_threads_keep_nothing_of_a_launch(counters, monkeypatch):
    """Once a slab launch returns, no helper thread holds its inputs: a kept reference would keep
    a launch's arrays (a 4 GB field at 1024^3) alive until the next launch."""
    import gc
    import weakref

    import volrecon.device as device_module

    dev, _, _ = counters
    monkeypatch.setattr(device_module, "cpu_cores", lambda: 3)
    monkeypatch.setattr(device_module, "SLAB_MIN_WORK", 1)

    class Inputs:  # what the slabs' inputs hang from
        def __init__(self):
            self.visits = wp.zeros(NUM_ITEMS, dtype=wp.int32, device=dev.name)
            self.stamps = wp.zeros(NUM_ITEMS, dtype=wp.int32, device=dev.name)

    held = Inputs()
    alive = weakref.ref(held)
    device_module.launch_slabs(_count_visits, (NUM_ITEMS,), dev,
                               lambda i0, inputs=held: [i0, 1, inputs.visits, inputs.stamps])
    assert held.visits.numpy().sum() == NUM_ITEMS
    del held
    gc.collect()
    assert alive() is None


def test_recorded_slabs_run_every_item_once_with_the_inputs_changed(counters, monkeypatch):
    """A recorded slab launch relaunched with one input changed: every item runs once per launch,
    with the new value, split over the cores as launch_slabs splits it (the work made large
    enough to split)."""
    from volrecon import device as device_module

    dev, visits, stamps = counters
    monkeypatch.setattr(device_module, "SLAB_MIN_WORK", 1)
    launch = device_module.RecordedSlabs(_count_visits, (NUM_ITEMS,), dev, [3, visits, stamps])
    if not dev.is_cuda:
        assert len(launch.commands) == min(device_module.cpu_cores(), NUM_ITEMS)
    launch()
    np.testing.assert_array_equal(stamps.numpy(), np.full(NUM_ITEMS, 3))
    for stamp in (5, 9):
        launch({1: stamp})
        np.testing.assert_array_equal(stamps.numpy(), np.full(NUM_ITEMS, stamp))
    launch()  # the last change holds
    np.testing.assert_array_equal(visits.numpy(), np.full(NUM_ITEMS, 4))
    np.testing.assert_array_equal(stamps.numpy(), np.full(NUM_ITEMS, 9))


@pytest.mark.parametrize("rows", [0, 1, NUM_ITEMS // 3, NUM_ITEMS])
def test_recorded_slabs_over_fewer_rows_run_those_once(counters, monkeypatch, rows):
    """A recorded slab launch over its first ``rows`` rows (Space Carving's occupied cells of a
    plane): those rows run once each, the others not at all, on every core where the rows are
    enough; a later launch over the whole shape runs every row again."""
    from volrecon import device as device_module

    dev, visits, stamps = counters
    monkeypatch.setattr(device_module, "SLAB_MIN_WORK", 1)
    launch = device_module.RecordedSlabs(_count_visits, (NUM_ITEMS,), dev, [2, visits, stamps])
    launch(rows=rows)
    want = (np.arange(NUM_ITEMS) < rows).astype(np.int32)
    np.testing.assert_array_equal(visits.numpy(), want)
    np.testing.assert_array_equal(stamps.numpy(), 2 * want)
    launch()
    np.testing.assert_array_equal(visits.numpy(), want + 1)

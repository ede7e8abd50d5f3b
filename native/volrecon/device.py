"""Where kernels run: Warp initialised once, and the device resolved once per run."""

from __future__ import annotations

import functools
import itertools
import math
import os
import queue
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from .errors import InputError

_kernel_cache_dir: str | None = None
_gpu_memory_cap: int | None = None
_initialised = False


def configure(*, kernel_cache_dir: str | None = None, gpu_memory_cap: int | None = None) -> None:
    """Choose where Warp keeps compiled kernels (before the first reconstruction) and how many
    bytes of GPU memory a run may plan to take (None: all that is free).

    Blender passes its per-extension user folder and the user's preferences here, so the add-on
    never writes outside it.
    """
    global _kernel_cache_dir, _gpu_memory_cap
    if gpu_memory_cap is not None and (isinstance(gpu_memory_cap, bool) or int(gpu_memory_cap) <= 0):
        raise InputError(f"the GPU memory cap must be a positive number of bytes, got {gpu_memory_cap!r}")
    _gpu_memory_cap = None if gpu_memory_cap is None else int(gpu_memory_cap)
    if kernel_cache_dir is None:
        return
    if _initialised and kernel_cache_dir != _kernel_cache_dir:
        raise RuntimeError("Warp is already initialised; configure() must run before the first solve")
    _kernel_cache_dir = kernel_cache_dir


def free_memory(device: "Device") -> int:
    """Bytes a run may still plan to take on ``device``: the GPU's free memory under the cap, or
    the host memory available now."""
    from .grid import available_host_memory

    if not device.is_cuda:
        return available_host_memory()
    free = int(warp().get_device(device.name).free_memory)
    return free if _gpu_memory_cap is None else min(free, _gpu_memory_cap)


def is_out_of_memory(exc: BaseException) -> bool:
    """Whether ``exc`` is Warp failing to allocate device memory."""
    return isinstance(exc, RuntimeError) and str(exc).startswith("Failed to allocate")


def warp():
    """The initialised ``warp`` module."""
    global _initialised
    import warp as wp

    if not _initialised:
        cache = _kernel_cache_dir or os.environ.get("VOLRECON_KERNEL_CACHE")
        if cache is None:
            cache = os.path.join(os.path.expanduser("~"), ".cache", "volrecon", "warp")
        os.makedirs(cache, exist_ok=True)
        wp.config.kernel_cache_dir = cache
        wp.config.quiet = True
        # Warp compiles CPU kernels at -O2 unless told: -O3 ran the photo sweep 13-15 % and
        # Space Carving's and convex's whole runs 14-16 % faster on this project's CPU, same results.
        wp.config.optimization_level = 3
        wp.init()
        _initialised = True
    return wp


def warp_mat44(m: np.ndarray):
    """A 4x4 numpy matrix as a Warp mat44 kernel argument (float32)."""
    return warp().mat44(*np.asarray(m, np.float32).ravel().tolist())


def host_array_on(a: np.ndarray, device: "Device", dtype=None):
    """A contiguous host array as a Warp array on ``device``: the array itself on the CPU (the
    Warp array holds a reference to it; no copy of a grid that may be gigabytes), one copy to a GPU."""
    typed = {} if dtype is None else {"dtype": dtype}  # Warp infers it from numpy's
    return warp().array(a, device=device.name, copy=device.is_cuda, **typed)


@dataclass(frozen=True)
class Device:
    """A resolved compute device: ``name`` is what Warp takes, ``description`` what reports say."""

    name: str
    description: str

    @property
    def is_cuda(self) -> bool:
        return self.name.startswith("cuda")


# Device memory a pool may keep between solves. A 512^3 solve allocates ~0.7 GB of field and
# occupancy; with CUDA's default threshold (0) the pool hands it back at every synchronisation
# and maps it afresh on the next solve. (A lead from the first H100 bench, not yet measured.)
POOL_KEEP_FRACTION = 0.25


def _keep_pool_memory(wp, device) -> None:
    try:
        if not wp.is_mempool_enabled(device):
            return
        keep = int(POOL_KEEP_FRACTION * device.total_memory)
        if wp.get_mempool_release_threshold(device) < keep:
            wp.set_mempool_release_threshold(device, keep)
    except (RuntimeError, ValueError, AttributeError):  # pools unsupported: allocate as before
        pass


def available_devices() -> list[str]:
    """Warp device names present on this machine ("cpu" always, "cuda:N" per GPU)."""
    wp = warp()
    return [d.alias for d in wp.get_devices()]


def cuda_devices() -> list:
    """The CUDA devices Warp sees."""
    return [d for d in warp().get_devices() if d.is_cuda]


def resolve_device(requested: str = "auto") -> Device:
    """Turn "auto", "cpu", "cuda" or "cuda:N" into the device that will run.

    Raises
    ------
    InputError
        If a CUDA device is asked for and Warp sees none (or not that one).
    """
    if not isinstance(requested, str):
        raise InputError(f"device must be a string such as 'auto', 'cpu' or 'cuda:0', got {requested!r}")
    wp = warp()
    req = requested.strip().lower()
    cuda = cuda_devices()
    if req == "auto":
        req = "cuda:0" if cuda else "cpu"
    elif req == "cuda":
        if not cuda:
            raise InputError("device 'cuda' was asked for, but Warp finds no CUDA GPU here: use 'cpu' or 'auto'")
        req = "cuda:0"
    if req == "cpu":
        return Device("cpu", "cpu")
    if req.startswith("cuda:"):
        names = {d.alias: d for d in cuda}
        if req not in names:
            raise InputError(f"device {requested!r} is not present; CUDA devices here: {sorted(names) or 'none'}")
        _keep_pool_memory(wp, names[req])
        return Device(req, f"{req} {names[req].name}")
    raise InputError(f"unknown device {requested!r}: use 'auto', 'cpu', 'cuda' or 'cuda:N'")


SLAB_MIN_WORK = 1 << 18


@functools.lru_cache(maxsize=1)
def cpu_cores() -> int:
    """The CPU's cores, asked once: ``os.cpu_count`` took 55 us a call here, and a convex solve
    launches slabs some 8,000 times."""
    return max(1, os.cpu_count() or 1)


def launch_slabs(kernel, shape, device: Device, inputs_for, *, cost_per_item: int = 1, check_cancel=None,
                 batch_rows: int | None = None) -> None:
    """Launch ``kernel`` over ``shape`` split into slabs along its first axis, one per CPU core.

    Warp runs a CPU launch on one thread and releases the GIL while it runs, so slabs on a
    thread pool use every core; on a GPU it is one launch. ``inputs_for(i_begin)`` builds the
    argument list of the slab that starts at row ``i_begin``. ``cost_per_item``: how many units
    of work one item does (e.g. the views it loops over), so that small launches of heavy items
    still spread over the cores. With ``check_cancel``, the rows go in batches of ``batch_rows``
    and it is called before each (it raises to stop).
    """
    nx = shape[0]
    if check_cancel is not None and batch_rows:
        for b0 in range(0, nx, int(batch_rows)):
            check_cancel()
            _launch_rows(kernel, (min(int(batch_rows), nx - b0),) + tuple(shape[1:]), device,
                         lambda i0, b0=b0: inputs_for(b0 + i0), cost_per_item)
        return
    _launch_rows(kernel, shape, device, inputs_for, cost_per_item)


def launch_in_turn(kernel, n: int, device: Device, inputs_for, *, batch: int, check_cancel=None) -> None:
    """Launch a 1-D ``kernel`` over ``n`` items in batches, one after another on one thread (its
    atomics are only safe so on the CPU), calling ``check_cancel`` before each batch.
    ``inputs_for(i_begin)`` builds the arguments of the batch that starts at item ``i_begin``."""
    wp = warp()
    for b0 in range(0, int(n), int(batch)):
        if check_cancel is not None:
            check_cancel()
        wp.launch(kernel, dim=min(int(batch), int(n) - b0), device=device.name, inputs=inputs_for(b0))


def launch_chunks(kernel, chunks, device: Device, inputs_for, *, check_cancel=None) -> None:
    """Launch a 1-D ``kernel`` once per chunk ``(begin, count)`` of its items, the kernel's first
    input being the chunk's first item. On the CPU every core takes the next chunk as it frees
    up, so chunks of uneven work still keep the cores busy (fixed slabs wait on the slowest);
    ``inputs_for(worker)`` builds the inputs after that first one for one worker's launches, so
    each worker may have scratch of its own. On a GPU the chunks run in turn as worker 0's.
    ``check_cancel`` is called before each chunk (it raises to stop: the other workers stop at
    their next chunk, and the error is raised here)."""
    wp = warp()
    chunks = [(int(b), int(n)) for b, n in chunks if int(n) > 0]
    if not chunks:
        return
    workers = 1 if device.is_cuda else min(cpu_cores(), len(chunks))
    _load_once(wp, kernel, device)
    following = itertools.count()
    lock = threading.Lock()
    failed = threading.Event()

    def work(worker: int) -> None:
        # A recorded launch: setting two parameters costs far less than packing every input again.
        command = None
        while not failed.is_set():
            with lock:
                i = next(following)
            if i >= len(chunks):
                return
            try:
                if check_cancel is not None:
                    check_cancel()
                begin, count = chunks[i]
                if command is None:
                    command = wp.launch(kernel, dim=count, inputs=[begin] + list(inputs_for(worker)),
                                        device=device.name, record_cmd=True)
                else:
                    command.set_param_at_index(0, begin)
                    command.set_dim(count)
                command.launch()
            except BaseException:
                failed.set()
                raise

    if workers == 1:
        work(0)
        return
    for future in [_pool(workers, "chunks").submit(work, w) for w in range(workers)]:
        future.result()


# Off, the launches a CUDA graph would record run one by one, each seen by Warp's kernel timing
# (bench/kernel_times.py --no-graphs); the results are the same.
RECORD_GRAPHS = True


def graphs_on(device: Device) -> bool:
    """Whether runs of launches on ``device`` are recorded as CUDA graphs and replayed."""
    return device.is_cuda and RECORD_GRAPHS


class Replay:
    """A fixed run of launches (no host reads between them): on a GPU recorded once as a CUDA
    graph and replayed, since Python's cost of hundreds of small launches outweighs their work;
    on the CPU called as it is. ``record()`` must launch the same kernels on the same arrays
    every time (its arguments are the graph's from then on)."""

    def __init__(self, device: Device, record):
        self.device = device
        self.record = record
        self.graph = None

    def __call__(self) -> None:
        if not graphs_on(self.device):
            self.record()
            return
        wp = warp()
        if self.graph is None:
            with wp.ScopedCapture(device=self.device.name, force_module_load=True) as capture:
                self.record()
            self.graph = capture.graph
        wp.capture_launch(self.graph)


def _launch_rows(kernel, shape, device: Device, inputs_for, cost_per_item: int) -> None:
    wp = warp()
    bounds = _slab_bounds(shape, device, cost_per_item)
    if bounds is None:
        wp.launch(kernel, dim=tuple(shape), device=device.name, inputs=inputs_for(0))
        return
    _load_once(wp, kernel, device)

    def run(b):
        lo, hi = bounds[b], bounds[b + 1]
        if hi > lo:
            wp.launch(kernel, dim=(int(hi - lo),) + tuple(shape[1:]), device=device.name, inputs=inputs_for(int(lo)))

    _run_slabs(run, len(bounds) - 1)


def _slab_bounds(shape, device: Device, cost_per_item: int) -> list[int] | None:
    """The first rows of the slabs a launch of ``shape`` splits into (and the end), one per core;
    None where it is one launch (a GPU, or too little work for a thread pool to pay)."""
    nx = int(shape[0])
    small = math.prod(int(n) for n in shape) * int(cost_per_item) < SLAB_MIN_WORK
    workers = 1 if device.is_cuda or small else max(1, min(cpu_cores(), nx))
    if workers == 1:
        return None
    # Integer bounds (np.linspace cost 80 us a launch): the slabs' sizes differ by one at most.
    return [nx * b // workers for b in range(workers + 1)]


def _run_slabs(run, workers: int) -> None:
    """``run(b)`` for every slab b, the first on the calling thread (waking one thread fewer saves
    about a tenth of a millisecond a launch, which hundreds of small launches a sweep add up)."""
    done = queue.SimpleQueue()
    helpers = _slab_helpers(workers - 1)
    for b in range(1, workers):
        helpers.put((run, b, done))
    error = None
    try:
        run(0)
    except BaseException as exc:  # noqa: BLE001 (raised below, once no slab is still writing)
        error = exc
    for _ in range(1, workers):
        failed = done.get()
        error = error if error is not None else failed
    if error is not None:
        raise error


class RecordedSlabs:
    """:func:`launch_slabs` for a kernel launched again and again over one shape with only some
    inputs changed (a sweep's planes): on the CPU each slab's launch is recorded once (Warp's
    ``record_cmd``) and a launch sets just the changed inputs. Packing test_plane's 21 inputs took
    about 50 us a launch on two cores, setting two 12 us; Space Carving launches 20,000 times.
    On a GPU every call is a plain launch, so a CUDA graph being captured records each one.

    ``inputs``: the kernel's inputs after its first (the slab's first row).
    """

    def __init__(self, kernel, shape, device: Device, inputs: list, *, cost_per_item: int = 1):
        wp = warp()
        self.kernel, self.shape, self.device = kernel, tuple(int(n) for n in shape), device
        self.cost_per_item = int(cost_per_item)
        self._rows = None  # the rows the recorded slabs were last split over (None: the whole shape, as recorded)
        self.inputs = list(inputs)
        self.commands = None
        if not device.is_cuda:
            bounds = _slab_bounds(self.shape, device, cost_per_item) or [0, self.shape[0]]
            _load_once(wp, kernel, device)
            self.commands = [wp.launch(kernel, dim=(hi - lo,) + self.shape[1:], inputs=[lo] + self.inputs,
                                       device=device.name, record_cmd=True) if hi > lo else None
                             for lo, hi in zip(bounds[:-1], bounds[1:])]

    def __call__(self, changes: dict[int, object] | None = None, *, rows: int | None = None) -> None:
        """Launch with the inputs at these positions (counted as the kernel's, its first row 0)
        changed, for this launch and the next ones. ``rows``: over the first ``rows`` rows of the
        shape alone (at most its own), split into slabs afresh; one slab where they are too few
        for a thread to pay."""
        changes = changes or {}
        for index, value in changes.items():
            self.inputs[index - 1] = value
        if rows is not None and rows <= 0:
            return
        if self.commands is None:
            shape = self.shape if rows is None else (int(rows),) + self.shape[1:]
            warp().launch(self.kernel, dim=shape, device=self.device.name, inputs=[0] + self.inputs)
            return
        for command in self.commands:
            if command is not None:
                for index, value in changes.items():
                    command.set_param_at_index(index, value)
        if rows is not None or self._rows is not None:
            live = self._split(self.shape[0] if rows is None else min(int(rows), self.shape[0]))
        else:
            live = [b for b, command in enumerate(self.commands) if command is not None]
        _run_slabs(lambda b: self.commands[live[b]].launch(), len(live))

    def _split(self, rows: int) -> list[int]:
        """The recorded slabs set to cover rows [0, rows), each its share (the first all of them
        where they are too few for a second thread to pay); the slabs that run."""
        rest = self.shape[1:]
        workers = len(self.commands)
        if math.prod(rest) * rows * self.cost_per_item < SLAB_MIN_WORK:
            workers = 1
        live = []
        for b in range(workers):
            lo, hi = rows * b // workers, rows * (b + 1) // workers
            if hi > lo:
                self.commands[b].set_dim((hi - lo,) + rest)
                self.commands[b].set_param_at_index(0, lo)
                live.append(b)
        self._rows = rows
        return live


_HELPERS: dict[int, queue.SimpleQueue] = {}
_HELPERS_LOCK = threading.Lock()


def _slab_helpers(count: int) -> queue.SimpleQueue:
    """The queue that ``count`` kept threads take slab launches from, each a (function, slab,
    queue) whose queue gets None or the error when the slab is done. A queue and a thread per
    core, not a thread pool's futures: with two cores a pool's hand-off took 0.25 ms of a
    launch's 0.28 ms (Python's locks and conditions), a plain queue's 0.14 ms; a convex solve
    launches slabs 6,000 times, Space Carving 24,000 times. Slabs never launch slabs, so a
    helper never waits on another, and callers on several threads at once share them."""
    with _HELPERS_LOCK:
        if count not in _HELPERS:
            jobs = queue.SimpleQueue()
            for n in range(count):
                threading.Thread(target=_serve_slabs, args=(jobs,), daemon=True,
                                 name=f"volrecon-slab-{count}-{n}").start()
            _HELPERS[count] = jobs
        return _HELPERS[count]


def _serve_slabs(jobs: queue.SimpleQueue) -> None:
    while True:
        run, slab, done = jobs.get()
        try:
            run(slab)
            outcome = None
        except BaseException as exc:  # noqa: BLE001 (handed to the caller, which raises it)
            outcome = exc
        # Nothing of the launch may outlive it here: its inputs (a 4 GB field at 1024^3) would
        # stay alive while the thread waits for the next one.
        del run
        done.put(outcome)
        del done, outcome


_LOADED: set = set()


def _load_once(wp, kernel, device: Device) -> None:
    """Compile or load the kernel's module here, before the slab threads launch it: on a cold
    kernel cache each thread would otherwise compile the module itself (5-6 s each)."""
    key = (kernel.module.name, device.name)
    if key not in _LOADED:
        wp.load_module(kernel.module, device=device.name)
        _LOADED.add(key)


_POOLS: dict[tuple[str, int], ThreadPoolExecutor] = {}


def _pool(workers: int, purpose: str) -> ThreadPoolExecutor:
    """One thread pool per purpose and size, kept: launches in a loop would otherwise start and
    join threads every time. Per purpose, so that work mapped over the cores may launch slabs
    (on :func:`_slab_helpers`' threads) and chunks without waiting on its own pool."""
    key = (purpose, workers)
    if key not in _POOLS:
        _POOLS[key] = ThreadPoolExecutor(workers, thread_name_prefix=f"volrecon-{purpose}")
    return _POOLS[key]


def map_on_cores(fn, items) -> list:
    """``[fn(x) for x in items]``, on one thread per core: per-view numpy and scipy work (filters,
    casts) that releases the GIL in its loops."""
    items = list(items)
    workers = max(1, min(cpu_cores(), len(items)))
    if workers == 1:
        return [fn(x) for x in items]
    return list(_pool(workers, "map").map(fn, items))

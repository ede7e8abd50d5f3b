"""Boykov-Kolmogorov in a process of its own, so that a cancel stops it at once.

PyMaxflow's cut runs in C++ without letting go of Python's lock: in a thread it can neither be
stopped nor let the interface run (a 4 M-node cut held the interpreter for 22 s). In a child
process it can be ended the moment the user cancels. The graph's arrays reach the child through
shared memory, so nothing is pickled but their names and shapes; the child writes the source
side back the same way. Small graphs stay in this process: they are cut faster than a process
starts (a fresh Python with numpy takes about half a second). The child is a plain
``python -c`` of this module, not a multiprocessing spawn: that would run the caller's own
script again in the child unless it guards its main code.
"""

from __future__ import annotations

import json
import os
import pickle
import subprocess
import sys
import tempfile
import time
from multiprocessing import shared_memory

import numpy as np

# Graphs with fewer nodes are cut here: BK finishes them within a cancel's allowance.
IN_PROCESS_NODES = 1 << 16
POLL_SECONDS = 0.02


def cut_in_process(graph, check_cancel=None):
    """The minimum cut of ``graph`` by BK, in a child process when it is large and the caller can
    cancel: ``check_cancel`` is asked every POLL_SECONDS while the child works, and what it raises
    ends the child and is raised here."""
    from .maxflow import _bk

    if check_cancel is None or graph.num_nodes < IN_PROCESS_NODES:
        return _bk(graph)
    blocks = []
    try:
        layout = {"grid_shape": tuple(graph.grid_shape), "channels": int(graph.channels),
                  "source": _share(graph.source, blocks), "sink": _share(graph.sink, blocks),
                  "edges": [(e.tail, e.head, e.offset, _share(e.capacity, blocks), _share(e.reverse, blocks))
                            for e in graph.edges]}
        side = _share(np.zeros(graph.num_nodes, np.uint8), blocks)
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in sys.path if p)}
        output = tempfile.TemporaryFile()  # not a pipe: a child that prints much would block on it
        blocks.append(output)
        child = subprocess.Popen([sys.executable, "-c", f"import importlib; importlib.import_module({__name__!r})._child_main()"],
                                 stdin=subprocess.PIPE, stdout=output, env=env)
        try:
            child.stdin.write(pickle.dumps((layout, side)))
            child.stdin.close()
            while child.poll() is None:
                check_cancel()
                time.sleep(POLL_SECONDS)
        except BaseException:
            child.kill()
            child.wait()
            raise
        output.seek(0)
        answer = _answer(output.read().decode(errors="replace"), child.returncode)
        source_side = _attached(side, {b.name: b for b in blocks if hasattr(b, "buf")}).astype(bool).reshape(
            (graph.channels,) + tuple(graph.grid_shape))
    finally:
        for b in blocks:
            b.close()
            if isinstance(b, shared_memory.SharedMemory):
                b.unlink()
    from .maxflow import MinCut

    return MinCut(flow=answer["flow"], source_side=source_side, engine="bk",
                  seconds={**answer["seconds"], "process": answer["process_seconds"]}, report=answer["report"])


def _share(a: np.ndarray, blocks: list) -> tuple:
    a = np.ascontiguousarray(a)
    block = shared_memory.SharedMemory(create=True, size=max(a.nbytes, 1))
    np.ndarray(a.shape, a.dtype, buffer=block.buf)[...] = a
    blocks.append(block)
    return block.name, a.shape, a.dtype.str


def _attached(spec: tuple, opened: dict) -> np.ndarray:
    name, shape, dtype = spec
    if name not in opened:  # in the child: the parent owns the block and unlinks it
        opened[name] = shared_memory.SharedMemory(name=name)
        from multiprocessing import resource_tracker

        resource_tracker.unregister(opened[name]._name, "shared_memory")
    return np.ndarray(shape, np.dtype(dtype), buffer=opened[name].buf)


ANSWER = "volrecon-bk-answer "


def _answer(output: str, returncode: int) -> dict:
    for line in reversed(output.splitlines()):
        if line.startswith(ANSWER):
            answer = json.loads(line[len(ANSWER):])
            if "error" in answer:
                raise RuntimeError(f"the max-flow process failed: {answer['error']}")
            return answer
    raise RuntimeError(f"the max-flow process ended without a result (exit code {returncode})")


def _child_main() -> None:
    """In the child: read the graph's layout, cut it, write the source side, print the answer."""
    layout, side = pickle.loads(sys.stdin.buffer.read())
    opened: dict = {}
    try:
        answer = _cut_shared(layout, side, opened)
    except Exception as exc:  # the parent raises it with its message
        answer = {"error": f"{type(exc).__name__}: {exc}"}
    finally:
        for b in opened.values():
            b.close()
    print(ANSWER + json.dumps(answer), flush=True)


def _cut_shared(layout: dict, side: tuple, opened: dict) -> dict:
    from .maxflow import EdgeSet, GridGraph, _bk

    t0 = time.perf_counter()
    graph = GridGraph(grid_shape=layout["grid_shape"], channels=layout["channels"],
                      source=_attached(layout["source"], opened), sink=_attached(layout["sink"], opened))
    for tail, head, offset, cap, rev in layout["edges"]:
        graph.edges.append(EdgeSet(tail, head, offset, _attached(cap, opened), _attached(rev, opened)))
    cut = _bk(graph)
    _attached(side, opened)[...] = cut.source_side.ravel()
    return {"flow": cut.flow, "seconds": cut.seconds, "report": cut.report, "process_seconds": time.perf_counter() - t0}

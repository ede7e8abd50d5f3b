"""A computation in a child Python over shared memory, which a cancel ends at once.

Some library calls hold Python's lock for as long as they run (PyMaxflow's cut held it 22 s on a
4 M-node graph): in a thread they can neither be stopped nor let the interface run. In a child
process they can be ended the moment the user cancels. The arrays reach the child through shared
memory, so only their names and shapes are pickled; the child writes its array result back the
same way and prints a small JSON answer. The child is a plain ``python -c`` that imports the
module naming the work and calls its ``_child_main``, not a multiprocessing spawn: that would
run the caller's own script again in the child unless the script guards its main code.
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

POLL_SECONDS = 0.02
ANSWER = "volrecon-worker-answer "
# The child's start: the module's packages stand in sys.modules as bare packages over their
# folders, so their __init__ files do not run (volrecon's imports every method: 0.37-0.47 s of
# a child's start to graph cut's BK, 0.15-0.21 s without), and the module imports only what it
# names itself. Where a package is no plain folder of that root (a namespace or a host's virtual
# package), every package is imported as usual. Arguments: the folder above the top package,
# the module.
CHILD_START = """\
import importlib, os, sys, types
root, module = sys.argv[1], sys.argv[2]
parts = module.split(".")
folders = [os.path.join(root, *parts[:depth]) for depth in range(1, len(parts))]
if all(os.path.isfile(os.path.join(folder, "__init__.py")) for folder in folders):
    for depth, folder in enumerate(folders, start=1):
        package = types.ModuleType(".".join(parts[:depth]))
        package.__path__ = [folder]
        sys.modules[package.__name__] = package
importlib.import_module(module)._child_main()
"""


def run_in_child(module: str, arrays: dict, meta: dict, result_shape, result_dtype, check_cancel):
    """Run ``module``'s ``_child_main`` in a child Python; it reads ``arrays`` and ``meta`` with
    :func:`child_inputs` and ends with :func:`child_answer`. ``check_cancel`` is called every
    POLL_SECONDS while the child works; what it raises ends the child and is raised here.

    Returns
    -------
    (answer dict, result array of ``result_shape`` and ``result_dtype``)
    """
    blocks: list = []
    try:
        specs = {name: _share(a, blocks) for name, a in arrays.items()}
        result = _share(np.zeros(result_shape, result_dtype), blocks)
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in sys.path if p)}
        with tempfile.TemporaryFile() as output:  # not a pipe: a child that prints much would block on it
            child = subprocess.Popen([sys.executable, "-c", CHILD_START, _packages_root(module), module],
                                     stdin=subprocess.PIPE, stdout=output, env=env)
            try:
                child.stdin.write(pickle.dumps((specs, meta, result)))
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
        out = _attached(result, {b.name: b for b in blocks}).copy()
    finally:
        for b in blocks:
            b.close()
            b.unlink()
    return answer, out


def _packages_root(module: str) -> str:
    """The folder that holds ``module``'s top package (the module imported here already)."""
    root = os.path.dirname(os.path.abspath(sys.modules[module].__file__))
    for _ in range(module.count(".")):
        root = os.path.dirname(root)
    return root


def child_inputs():
    """In the child: (arrays by name, meta, result array, the opened blocks to close at the end)."""
    specs, meta, result = pickle.loads(sys.stdin.buffer.read())
    opened: dict = {}
    arrays = {name: _attached(spec, opened) for name, spec in specs.items()}
    return arrays, meta, _attached(result, opened), opened


def child_answer(answer: dict, opened: dict) -> None:
    """In the child: close the shared blocks and print the answer for the parent."""
    for b in opened.values():
        b.close()
    print(ANSWER + json.dumps(answer), flush=True)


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


def _answer(output: str, returncode: int) -> dict:
    for line in reversed(output.splitlines()):
        if line.startswith(ANSWER):
            answer = json.loads(line[len(ANSWER):])
            if "error" in answer:
                raise RuntimeError(f"the child process failed: {answer['error']}")
            return answer
    raise RuntimeError(f"the child process ended without a result (exit code {returncode})")

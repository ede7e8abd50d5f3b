"""A reconstruction the UI polls from a timer, so that Blender never freezes.

The views are gathered on the main thread, one view per poll (that reads bpy); the solve runs on
a worker thread that touches no bpy; the result lands in the scene on the main thread. Cancelling
sets a flag the solver reads between its steps.
"""

from __future__ import annotations

import threading

import volrecon as vr

from . import scene_io

RUNNING, FINISHED, CANCELLED = "RUNNING", "FINISHED", "CANCELLED"
VIEWS_SHARE = 0.3  # of the progress bar, while the views are gathered


class SolveJob:
    """One run: call :meth:`poll` from a timer until it returns FINISHED or CANCELLED.

    ``poll`` raises :class:`volrecon.InputError` for bad input (the scene is left as it was) and
    re-raises anything else the solve raised.
    """

    def __init__(self, scene, options: scene_io.Options):
        self.scene = scene
        self.options = options
        self.fraction = 0.0
        self.stage = "views"
        self.result = None
        self._cancel = threading.Event()
        self._steps = scene_io.iter_views(scene, options)
        self._thread = None
        self._error = None
        self._done = False

    @property
    def progress(self) -> float:
        """The whole run's progress in [0, 1]."""
        if self._thread is None:
            return VIEWS_SHARE * self.fraction
        return VIEWS_SHARE + (1.0 - VIEWS_SHARE) * self.fraction

    def cancel(self) -> None:
        self._cancel.set()

    def _solve(self, views) -> None:
        try:
            self.result = scene_io.solve_views(views, self.options, progress=self._progress,
                                               cancel=self._cancel.is_set)
        except BaseException as exc:  # handed to the main thread, which reports or re-raises it
            self._error = exc

    def _progress(self, fraction, stage) -> None:
        self.fraction, self.stage = fraction, stage

    def poll(self) -> str:
        if self._done:
            raise RuntimeError("this job has ended")
        try:
            if self._thread is None:
                if self._cancel.is_set():
                    raise vr.Cancelled("cancelled while gathering the views")
                step = next(self._steps)
                if isinstance(step, vr.ViewSet):
                    self.fraction, self.stage = 0.0, "solve"
                    self._thread = threading.Thread(target=self._solve, args=(step,), daemon=True,
                                                    name="volrecon-solve")
                    self._thread.start()
                else:
                    self.fraction, self.stage = step, "views"
                return RUNNING
            if self._thread.is_alive():
                return RUNNING
            if self._error is not None:
                raise self._error
            scene_io.place_result(self.scene, self.result, voxels=self.options.voxels)
            self._done = True
            return FINISHED
        except vr.Cancelled:
            self._end()
            return CANCELLED
        except BaseException:
            self._end()
            raise

    def _end(self) -> None:
        """Stop gathering views (which puts back the render settings) and wait for the worker."""
        self._done = True
        self._steps.close()
        if self._thread is not None:
            self._cancel.set()
            self._thread.join()

"""Stage timing and peak memory for reports."""

from __future__ import annotations

import resource
import sys
import time
from contextlib import contextmanager
from typing import Callable

from .errors import Cancelled


def cancel_check_of(clock: "StageClock | None"):
    """``clock.check_cancel`` where a caller can cancel, else None: work that costs more to make
    cancellable (a max-flow cut in a child process) is made so only when someone may cancel it."""
    return clock.check_cancel if clock is not None and clock.cancellable else None


class StageClock:
    """Times named stages; device work is synchronised before each clock read.

    ``progress(fraction, stage)`` is told when each stage starts, ``cancel()`` is asked between
    stages, and a True answer raises :class:`Cancelled`.
    """

    def __init__(self, device=None, progress: Callable | None = None, cancel: Callable | None = None,
                 plan: tuple[str, ...] = ()):
        self.device = device
        self.seconds: dict[str, float] = {}
        self.progress = progress
        self.cancel = cancel
        self.plan = plan
        self._start = time.perf_counter()

    @property
    def cancellable(self) -> bool:
        """Whether the caller can cancel at all (work that costs more to make cancellable, such as
        a max-flow cut in a child process, is made so only then)."""
        return self.cancel is not None

    def check_cancel(self) -> None:
        if self.cancel is not None and self.cancel():
            raise Cancelled("reconstruction cancelled")

    def tell(self, stage: str, fraction: float | None = None) -> None:
        if self.progress is None:
            return
        if fraction is None:
            done = sum(1 for s in self.plan if s in self.seconds)
            fraction = done / max(len(self.plan), 1)
        self.progress(float(min(max(fraction, 0.0), 1.0)), stage)

    def _sync(self) -> None:
        if self.device is not None and self.device.is_cuda:
            from .device import warp

            warp().synchronize_device(self.device.name)

    @contextmanager
    def stage(self, name: str):
        self.check_cancel()
        self.tell(name)
        self._sync()
        t0 = time.perf_counter()
        yield
        self._sync()
        self.seconds[name] = self.seconds.get(name, 0.0) + time.perf_counter() - t0

    def total(self) -> float:
        return time.perf_counter() - self._start


def host_peak_bytes() -> int:
    """Peak resident memory of this process so far."""
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return int(peak if sys.platform == "darwin" else peak * 1024)


def device_peak_bytes(device) -> int:
    """Peak bytes Warp's memory pool has held on a CUDA device (0 on the CPU)."""
    if device is None or not device.is_cuda:
        return 0
    from .device import warp

    wp = warp()
    try:
        return int(wp.get_mempool_used_mem_high(device.name))
    except Exception:  # pools disabled on this device: report nothing rather than guess
        return 0

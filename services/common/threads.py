"""One instance per calling thread of an object that is not safe to share between threads (an
OpenCV or COLMAP feature detector holds per-call state), so concurrent queries need no lock; and
the number of cores a process may use, which sizes its admission limit and its worker pools."""

from __future__ import annotations

import os
import threading
from collections.abc import Callable
from typing import Generic, TypeVar

T = TypeVar("T")


class PerThread(Generic[T]):
    """``get()``: this thread's instance, made by ``make()`` on its first call."""

    def __init__(self, make: Callable[[], T]):
        self._make = make
        self._local = threading.local()

    def get(self) -> T:
        instance = getattr(self._local, "instance", None)
        if instance is None:
            instance = self._local.instance = self._make()
        return instance


def usable_cores() -> int:
    """The cores this process may run on (its CPU affinity, where the OS has one)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1

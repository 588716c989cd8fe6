"""One instance per calling thread of an object that is not safe to share between threads (an
OpenCV or COLMAP feature detector holds per-call state), so concurrent queries need no lock."""

from __future__ import annotations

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

"""Back-pressure: a bound on the work one process accepts at a time, and no work for a caller
that has already given up.

* :class:`Admission` admits at most ``limit`` concurrent units of work (localizations in the
  gateway, calls in a stage service), plus at most ``queue`` callers waiting for a slot (0 by
  default: a saturated process answers "overloaded" at once instead of building a queue whose
  waiters would only time out later). Beyond that it raises :class:`Overloaded`: REST 429 with
  ``Retry-After``, gRPC RESOURCE_EXHAUSTED with ``retry-after`` in the trailers.
* :class:`AdmissionInterceptor` applies one to every unary call of a gRPC server (health checks
  and reflection exempt, so a saturated service still answers its probes), and first refuses a
  call whose deadline has already passed (DEADLINE_EXCEEDED without running the handler).

The thread pool of a server behind it must be larger than ``limit + queue``
(:func:`server_threads`): the excess threads are what answers the rejections and the probes.
"""

from __future__ import annotations

import contextlib
import logging
import math
import threading
import time

import grpc
from prometheus_client import Counter, Gauge

from services.common.errors import VlocError
from services.common.threads import usable_cores

log = logging.getLogger("vloc.admission")

RETRY_AFTER_KEY = "retry-after"  # gRPC trailing metadata, as REST's Retry-After header
# threads a server keeps beyond its admission limit: health checks, reflection, rejections
SPARE_THREADS = 4
# a call with less than this left cannot do any useful work: refuse it as expired
MIN_REMAINING_S = 0.001
EXEMPT_PREFIXES = ("/grpc.health.", "/grpc.reflection.")

REJECTED = Counter(
    "vloc_rejected_total",
    "Work refused before it started: overloaded (over the in-flight limit) or deadline_exceeded",
    ["where", "reason"],
)
IN_FLIGHT = Gauge("vloc_in_flight", "Units of work admitted and running now", ["where"])
IN_FLIGHT_LIMIT = Gauge("vloc_in_flight_limit", "The admission limit", ["where"])


class Overloaded(VlocError):
    """More concurrent work than this process admits; retry after ``retry_after_s``."""

    code = "overloaded"
    http_status = 429
    grpc_status = "RESOURCE_EXHAUSTED"

    def __init__(self, message: str, retry_after_s: float = 1, **detail):
        self.retry_after_s = max(1, math.ceil(retry_after_s - 1e-9))
        super().__init__(message, retry_after_s=self.retry_after_s, **detail)

    def headers(self) -> dict[str, str]:
        return {"Retry-After": str(self.retry_after_s)}


class QueueTimeout(Overloaded):
    """The caller's deadline passed while it waited for a slot (only with a queue)."""


def default_limit(cores: int | None = None) -> int:
    """Twice the cores this process may use: enough to overlap I/O and decoding with compute,
    few enough that an admitted request is not starved by a hundred others."""
    if cores is None:
        cores = usable_cores()
    return 2 * max(1, cores)


def server_threads(workers: int, admission: Admission | None) -> int:
    """Threads of a gRPC server: at least ``workers``, and enough for every admitted and queued
    call plus :data:`SPARE_THREADS` (a saturated server must still answer health checks)."""
    if admission is None:
        return workers
    return max(workers, admission.limit + admission.queue + SPARE_THREADS)


class Admission:
    def __init__(self, where: str, limit: int | None = None, queue: int = 0, retry_after_s: float = 1):
        self.where = where
        self.limit = limit or default_limit()
        self.queue = queue
        self.retry_after_s = retry_after_s
        self._active = 0
        self._waiting = 0
        self._cond = threading.Condition()
        IN_FLIGHT_LIMIT.labels(where).set(self.limit)
        IN_FLIGHT.labels(where).set(0)

    @property
    def active(self) -> int:
        return self._active

    def _reject(self, label: str, timed_out: bool = False) -> Overloaded:
        REJECTED.labels(label, "deadline_exceeded" if timed_out else "overloaded").inc()
        return (QueueTimeout if timed_out else Overloaded)(
            f"this server is busy: {self.limit} requests are running (its limit)"
            f"{' and the deadline passed in its queue' if timed_out else ''}; retry in {self.retry_after_s:g} s",
            self.retry_after_s,
        )

    def acquire(self, wait_s: float | None = None, where: str | None = None) -> None:
        """Take a slot or raise :class:`Overloaded` at once; with a queue, wait at most
        ``wait_s`` (the caller's remaining deadline) for one."""
        label = where or self.where
        with self._cond:
            if self._active < self.limit and self._waiting == 0:
                self._active += 1
            elif self._waiting < self.queue and (wait_s is None or wait_s > 0):
                self._waiting += 1
                try:
                    end = None if wait_s is None else time.monotonic() + wait_s
                    while self._active >= self.limit:
                        left = None if end is None else end - time.monotonic()
                        if left is not None and left <= 0:
                            raise self._reject(label, timed_out=True)
                        self._cond.wait(left)
                    self._active += 1
                finally:
                    self._waiting -= 1
            else:
                raise self._reject(label)
            IN_FLIGHT.labels(self.where).set(self._active)

    def release(self) -> None:
        with self._cond:
            self._active -= 1
            IN_FLIGHT.labels(self.where).set(self._active)
            self._cond.notify()

    @contextlib.contextmanager
    def slot(self, wait_s: float | None = None, where: str | None = None):
        self.acquire(wait_s, where)
        try:
            yield
        finally:
            self.release()


def refuse_if_expired(context: grpc.ServicerContext, where: str) -> None:
    """Abort a call whose deadline has passed (or is about to) before it costs anything."""
    remaining = context.time_remaining()
    if remaining is not None and remaining < MIN_REMAINING_S:
        REJECTED.labels(where, "deadline_exceeded").inc()
        log.info("%s: refused a call whose deadline had passed (%.1f ms left)", where, remaining * 1000)
        context.abort(grpc.StatusCode.DEADLINE_EXCEEDED, f"{where}: the call's deadline had passed on arrival")


def abort_overloaded(context: grpc.ServicerContext, exc: Overloaded) -> None:
    from services.common.grpc_service import ERROR_CODE_KEY

    context.set_trailing_metadata(((ERROR_CODE_KEY, exc.code), (RETRY_AFTER_KEY, str(exc.retry_after_s))))
    context.abort(grpc.StatusCode.RESOURCE_EXHAUSTED, exc.message)


class AdmissionInterceptor(grpc.ServerInterceptor):
    """Every unary call but health checks and reflection: expired -> DEADLINE_EXCEEDED, over
    the admission limit -> RESOURCE_EXHAUSTED (with ``retry-after``), both without running the
    handler. Streaming calls pass through (a servicer admits their messages one by one)."""

    def __init__(self, admission: Admission, where: str | None = None):
        self.admission = admission
        self.where = where or admission.where

    def intercept_service(self, continuation, handler_call_details):
        handler = continuation(handler_call_details)
        method = handler_call_details.method or ""
        if handler is None or handler.unary_unary is None or method.startswith(EXEMPT_PREFIXES):
            return handler
        behaviour, admission, where = handler.unary_unary, self.admission, self.where

        def admitted(request, context):
            refuse_if_expired(context, where)
            try:
                admission.acquire(context.time_remaining(), where)
            except QueueTimeout as exc:
                log.info("%s %s: %s", where, method, exc.message)
                context.abort(grpc.StatusCode.DEADLINE_EXCEEDED, exc.message)
            except Overloaded as exc:
                log.info("%s %s: %s", where, method, exc.message)
                abort_overloaded(context, exc)
            try:
                refuse_if_expired(context, where)  # it may have expired while queued
                return behaviour(request, context)
            finally:
                admission.release()

        return grpc.unary_unary_rpc_method_handler(
            admitted,
            request_deserializer=handler.request_deserializer,
            response_serializer=handler.response_serializer,
        )

"""A cache of query descriptors and whole answers, keyed by what determines them: the image's
bytes, the map version and the options. A new map version changes every key, so nothing stale
is ever served; entries also expire after a TTL.

Two implementations with one interface: :class:`MemoryCache` in the embedded deployment (one
process), :class:`RedisCache` in the distributed one (every gateway shares it). A cache must
never fail a request: Redis errors count as misses and are logged.
"""

from __future__ import annotations

import hashlib
import json
import logging
import threading
import time
from collections import OrderedDict
from typing import Protocol

from prometheus_client import Counter

from services.common import metrics

log = logging.getLogger("vloc.cache")


class Cache(Protocol):
    def get(self, key: str) -> bytes | None: ...

    def set(self, key: str, value: bytes) -> None: ...


class MemoryCache:
    """In-process LRU with a TTL, bounded by entry count."""

    def __init__(self, ttl_s: float, max_entries: int = 2048, clock=time.monotonic):
        self.ttl_s = ttl_s
        self.max_entries = max_entries
        self._clock = clock
        self._items: OrderedDict[str, tuple[float, bytes]] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, key: str) -> bytes | None:
        with self._lock:
            item = self._items.get(key)
            if item is None:
                return None
            expires, value = item
            if expires <= self._clock():
                del self._items[key]
                return None
            self._items.move_to_end(key)
            return value

    def set(self, key: str, value: bytes) -> None:
        with self._lock:
            self._items[key] = (self._clock() + self.ttl_s, value)
            self._items.move_to_end(key)
            while len(self._items) > self.max_entries:
                self._items.popitem(last=False)


CACHE_FAILURES = Counter(
    "vloc_cache_failures_total",
    "Cache operations that failed (Redis unreachable or erroring); the request went on without the cache",
    ["op"],
)


class RedisCache:
    """Redis behind the never-fail rule: an error is a miss (or a lost write), counted in
    ``vloc_cache_failures_total``, logged once when the outage starts and once when it ends.
    During an outage the cache is skipped for ``retry_s`` after each failure, so a Redis that
    hangs costs one socket timeout per ``retry_s``, not one per request."""

    def __init__(self, client, ttl_s: int, retry_s: float = 2.0, clock=time.monotonic):
        self.client = client
        self.ttl_s = ttl_s
        self.retry_s = retry_s
        self._clock = clock
        self._down_since: float | None = None
        self._skip_until = 0.0
        self._lock = threading.Lock()

    def _usable(self) -> bool:
        return self._down_since is None or self._clock() >= self._skip_until

    def _failed(self, op: str, exc: Exception) -> None:
        CACHE_FAILURES.labels(op).inc()
        with self._lock:
            self._skip_until = self._clock() + self.retry_s
            if self._down_since is None:
                self._down_since = self._clock()
                log.warning("cache unavailable, answering without it until it is back: %s: %s", op, exc)

    def _succeeded(self) -> None:
        if self._down_since is None:
            return
        with self._lock:
            if self._down_since is not None:
                log.warning("cache reachable again after %.1f s", self._clock() - self._down_since)
                self._down_since = None

    def get(self, key: str) -> bytes | None:
        import redis

        if not self._usable():
            CACHE_FAILURES.labels("skipped").inc()
            return None
        try:
            value = self.client.get(key)
        except redis.RedisError as exc:
            self._failed("get", exc)
            return None
        self._succeeded()
        return value

    def set(self, key: str, value: bytes) -> None:
        import redis

        if not self._usable():
            CACHE_FAILURES.labels("skipped").inc()
            return
        try:
            self.client.set(key, value, ex=self.ttl_s)
        except redis.RedisError as exc:
            self._failed("set", exc)
            return
        self._succeeded()


def make_cache(ttl_s: int, redis_url: str | None) -> Cache | None:
    """Redis when a URL is configured, else in memory; None when the TTL is 0 (disabled)."""
    if ttl_s <= 0:
        return None
    if redis_url:
        import redis

        return RedisCache(redis.Redis.from_url(redis_url, socket_timeout=1.0, socket_connect_timeout=1.0), ttl_s)
    return MemoryCache(ttl_s)


def answer_key(image: bytes, map_ref, options: dict) -> str:
    """``map_ref``: anything with ``name`` and ``version`` (a map reference)."""
    digest = hashlib.sha256(image).hexdigest()
    opts = hashlib.sha256(json.dumps(options, sort_keys=True).encode()).hexdigest()[:16]
    return f"vloc:answer:{map_ref.name}:{map_ref.version}:{digest}:{opts}"


def lookup(cache: Cache | None, kind: str, key: str) -> bytes | None:
    if cache is None:
        return None
    value = cache.get(key)
    metrics.CACHE_LOOKUPS.labels(kind, "hit" if value is not None else "miss").inc()
    return value

"""Honest health: which maps this process can serve now, for ``/readyz`` and gRPC health.

A map is *ready* once the version it is served from has been warmed up (a stage service
pre-loads it, the gateway runs one localization through the cascade) and only while that version
stays readable on disk. That is its published version, or, while the registry refuses a published
version that does not open (a checksum fails) or whose files are gone, the version served before
it (or the newest earlier one that opens): the map answers, so it is ready, and ``/readyz`` names
the refused version and why under ``refused``. A served version this check finds unreadable is
refused in the registry too, so requests and readiness always agree on the version served. Every
``check_s`` seconds (and on every map-version announcement) each map is re-checked cheaply:
``CURRENT`` resolves, the version directory and its manifest are there and every file the
manifest lists has its recorded size (the full checksum is verified when a version is loaded).
A new version is warmed up; a failed warm-up is retried with backoff (1 s doubling to 30 s), a
map found unreadable is re-tried as soon as it is readable again.

Granularity (docs/distributed.md, "Health"): each map has its own health entry
(``<service>/<map>``, e.g. ``vloc.v1.Index/corridor``, and the map list of ``/readyz``), while the
overall status (``""`` and the service name, what probes and load balancers read) is SERVING as
long as at least one map is ready: one broken map must not take the others down with it. A
process whose every map is broken serves nothing and says so (NOT_SERVING, ``/readyz`` 503). A
stage service with no published map at all is SERVING (nothing is broken; a first build may
not have run yet); the gateway is not ready without a map (it could answer nothing).
Warm-up failures and map problems are logged once when they start and once when they end.
What ``/readyz`` says names maps by name and version, never the server's paths (the log has them).
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from services.common.errors import MapFormatError, MapNotFound, VlocError, without_paths
from services.common.manifest import MANIFEST_FILE
from services.common.registry import MapRegistry

log = logging.getLogger("vloc.health")

FIRST_RETRY_S = 1.0
MAX_RETRY_S = 30.0


@dataclass
class MapState:
    version: str | None = None  # the version requests are answered from
    ready: bool = False
    reason: str = "not warmed up yet"
    failures: int = 0
    retry_at: float = 0.0
    refused: tuple[str, str] | None = None  # (published version, why) while an earlier one serves


def _reason(exc: Exception) -> str:
    """What a client may be told of why (a VlocError's message, another's without paths)."""
    return getattr(exc, "message", None) or without_paths(f"{type(exc).__name__}: {exc}")


def unreadable(maps_dir: Path, name: str, version: str) -> str | None:
    """Why a version cannot be served from disk (None when it looks intact), naming the map by
    name and version."""
    directory = Path(maps_dir) / name / version
    if not directory.is_dir():
        return f"map {name}: its version {version} is missing (its folder is gone)"
    try:
        files = json.loads((directory / MANIFEST_FILE).read_text()).get("files", {})
    except (OSError, ValueError, AttributeError) as exc:
        return f"map {name}/{version}: manifest unreadable: {_reason(exc)}"
    for relpath, info in files.items():
        try:
            size = (directory / relpath).stat().st_size
        except OSError:
            return f"map {name}/{version} is incomplete: {relpath} is missing"
        if size != info.get("bytes"):
            return f"map {name}/{version} is corrupt: {relpath} has {size} bytes, its manifest says {info.get('bytes')}"
    return None


class MapReadiness:
    """``warm(name, version)`` warms one map version up (raising when it cannot);
    ``on_change(self)`` is called whenever readiness or a map's state changes;
    ``dependencies()``, checked with the maps, names what this process needs that is down
    (a distributed gateway's stage services), or None: while it names one, nothing is ready."""

    def __init__(
        self,
        registry: MapRegistry,
        warm: Callable[[str, str], None],
        *,
        ready_without_maps: bool,
        on_change: Callable[[MapReadiness], None] | None = None,
        check_s: float = 5.0,
        redis_url: str | None = None,
        clock=time.monotonic,
        dependencies: Callable[[], str | None] | None = None,
    ):
        self.registry = registry
        self.warm = warm
        self.ready_without_maps = ready_without_maps
        self.on_change = on_change
        self.check_s = check_s
        self.redis_url = redis_url
        self._clock = clock
        self.dependencies = dependencies
        self.dependency_down: str | None = None
        self._maps: dict[str, MapState] = {}
        self._lock = threading.Lock()  # one check at a time (the loop, a notification)
        self.warming = True
        self._last: tuple | None = None
        self._stop = threading.Event()

    # ------------------------------------------------------------------ state

    @property
    def ready(self) -> bool:
        if self.warming or self.dependency_down:
            return False
        states = list(self._maps.values())
        return any(s.ready for s in states) or (self.ready_without_maps and not states)

    def maps(self) -> dict[str, MapState]:
        return dict(self._maps)

    def report(self) -> tuple[bool, dict]:
        """(ready, the body of ``/readyz``)."""
        ready, maps = self.ready, self.maps()
        body = {
            "status": "ready" if ready else "not_ready",
            "maps": sorted(n for n, s in maps.items() if s.ready),
        }
        unavailable = {n: s.reason for n, s in maps.items() if not s.ready}
        if unavailable:
            body["unavailable"] = unavailable
        refused = {
            n: {"version": s.refused[0], "reason": s.refused[1], "serving": s.version}
            for n, s in maps.items()
            if s.ready and s.refused
        }
        if refused:
            body["refused"] = refused
        if not ready:
            body["reason"] = (
                "warming up: loading the maps and running a warm-up request on each"
                if self.warming
                else f"a service this gateway needs is down: {self.dependency_down}"
                if self.dependency_down
                else "no map can be served"
                if maps
                else "no map is published yet"
            )
        return ready, body

    # ------------------------------------------------------------------ running

    def start(self, background: bool = False) -> None:
        """Warm every published map up, then keep checking them in a thread. ``background``:
        the warm-up too runs in the thread (the gateway answers "not ready" meanwhile); else
        in the caller's (a stage service reports SERVING only once it is done)."""
        if background:
            threading.Thread(target=lambda: (self._first_pass(), self._loop()), name="map-health", daemon=True).start()
            return
        self._first_pass()
        threading.Thread(target=self._loop, name="map-health", daemon=True).start()

    def _first_pass(self) -> None:
        self.check()
        self.warming = False
        self._changed()
        if self.redis_url:
            from services.common.jobs import watch_map_versions

            watch_map_versions(self.redis_url, lambda name, version: self.check())

    def _loop(self) -> None:
        while not self._stop.wait(self.check_s):
            self.check()

    def stop(self) -> None:
        self._stop.set()

    def check(self) -> None:
        """Re-check every published map; warm up new versions, retry failed ones when due."""
        with self._lock:
            down = self.dependencies() if self.dependencies else None
            if down != self.dependency_down and down:
                log.warning("not ready while a service it needs is down: %s", down)
            self.dependency_down = down
            try:
                names = self.registry.names()
            except OSError as exc:
                names = []
                log.warning("cannot list the maps under %s: %s", self.registry.maps_dir, exc)
            for gone in set(self._maps) - set(names):  # unpublished: no longer this process's business
                del self._maps[gone]
            for name in names:
                self._check_one(name, self._maps.setdefault(name, MapState()))
        self._changed()

    def _check_one(self, name: str, state: MapState) -> None:
        try:
            published = self.registry.resolve(name)
        except (VlocError, OSError) as exc:
            self._failed(name, state, state.version, _reason(exc), retry_s=0.0)
            return
        if not state.ready and state.version == published and self._clock() < state.retry_at:
            return  # its load or warm-up failed: retried with backoff
        # what requests are answered from: the registry serves the version published before a
        # published one that does not open (refused until its files change), and so does this
        try:
            version, problem = self._served(name)
        except (VlocError, OSError) as exc:  # a refusal is kept by the registry: asking again is cheap
            version, problem = published, unreadable(self.registry.maps_dir, name, published) or _reason(exc)
        except Exception as exc:  # a fault loading it, as a failed warm-up: this map is not ready, the others may be
            self._failed(name, state, published, f"loading failed: {_reason(exc)}", self._backoff(state, published))
            return
        if problem:
            self._failed(name, state, version, problem, retry_s=0.0)  # re-warm once it is readable again
            return
        why = self.registry.refusal(name, published) if version != published else None
        refused = (published, why) if why else None
        if refused != state.refused:
            if refused:
                log.warning("map %s: serving %s; its published version %s is refused: %s", name, version, *refused)
            elif state.refused:
                log.info("map %s: its published version %s opens now and is served", name, published)
            state.refused = refused
        if state.ready and state.version == version:
            return
        if not state.ready and state.version == version and self._clock() < state.retry_at:
            return
        try:
            self.warm(name, version)
        except Exception as exc:  # a broken map, a stage down: this map is not ready, the others may be
            self._failed(name, state, version, f"warm-up failed: {_reason(exc)}", self._backoff(state, version))
            return
        if not state.ready:
            log.info("map %s/%s is ready", name, version)
        state.version, state.ready, state.reason, state.failures = version, True, "", 0

    def _served(self, name: str) -> tuple[str, str | None]:
        """(the version requests are answered from, why it cannot be served from disk or None).
        A served version found unreadable is refused in the registry, which then serves the one
        before it (if one opens): requests are never answered from a version readiness says is
        gone. Raises what the registry raises when no version opens."""
        for _ in range(16):  # each turn refuses one version: a map has few
            version = self.registry.get(name).version
            problem = unreadable(self.registry.maps_dir, name, version)
            if problem is None:
                return version, None
            gone = not (self.registry.maps_dir / name / version).is_dir()
            error = (MapNotFound if gone else MapFormatError)(problem, map=name, version=version)
            self.registry.refuse(name, version, error)
        return version, problem

    def _backoff(self, state: MapState, version: str) -> float:
        """Seconds before a version whose load or warm-up failed is tried again."""
        return min(MAX_RETRY_S, FIRST_RETRY_S * 2**state.failures) if state.version == version else FIRST_RETRY_S

    def _failed(self, name: str, state: MapState, version: str | None, reason: str, retry_s: float) -> None:
        if state.ready or state.reason != reason:
            log.warning("map %s is not served: %s (maps directory %s)", name, reason, self.registry.maps_dir)
        state.version, state.ready, state.reason = version, False, reason
        state.failures += 1
        state.retry_at = self._clock() + retry_s

    def _changed(self) -> None:
        snapshot = (self.ready, self.dependency_down, tuple(sorted((n, s.ready) for n, s in self._maps.items())))
        if snapshot == self._last:
            return
        if self._last is not None and snapshot[0] != self._last[0]:
            if snapshot[0]:
                log.info("now ready")
            else:
                reason = self.report()[1]["reason"]
                where = f" (maps directory {self.registry.maps_dir})" if not self._maps else ""
                log.warning("now NOT ready: %s%s", reason, where)
        self._last = snapshot
        if self.on_change:
            self.on_change(self)


def grpc_health(server) -> Callable[[MapReadiness], None]:
    """An ``on_change`` that mirrors readiness onto a :class:`GrpcServer`'s health service:
    overall (``""`` and each service name) and per map (``<service>/<map>``)."""
    from grpc_health.v1 import health_pb2

    serving, not_serving = health_pb2.HealthCheckResponse.SERVING, health_pb2.HealthCheckResponse.NOT_SERVING

    def apply(readiness: MapReadiness) -> None:
        overall = serving if readiness.ready else not_serving
        for name in ("", *server.service_names):
            server.health.set(name, overall)
        for map_name, state in readiness.maps().items():
            for name in server.service_names:
                server.health.set(f"{name}/{map_name}", serving if state.ready else not_serving)

    return apply


def stage_readiness(server, registry: MapRegistry, preload: Callable[[str, str], None], settings) -> MapReadiness:
    """A stage service's readiness: ``preload`` warms a version up, health mirrors the maps."""
    return MapReadiness(
        registry,
        preload,
        ready_without_maps=True,
        on_change=grpc_health(server),
        check_s=settings.map_check_s,
        redis_url=settings.redis_url,
    )

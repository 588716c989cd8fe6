"""Prometheus metrics shared by every vloc process. The gateway serves them at ``/metrics`` on
its REST port; a stage service on its ``--metrics-port``. Labels stay low-cardinality: stage,
method and status codes, plus map name and version (a handful per deployment)."""

from __future__ import annotations

import time

from prometheus_client import Counter, Gauge, Histogram, start_http_server

# seconds: from 1 ms (a loopback FAISS search) to a minute (a full pose refinement)
LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30, 60)

RPC_SECONDS = Histogram(
    "vloc_rpc_seconds",
    "Time a stage service spent answering one call",
    ["service", "method", "code"],
    buckets=LATENCY_BUCKETS,
)
STAGE_CALL_SECONDS = Histogram(
    "vloc_stage_call_seconds",
    "Time the gateway waited for one stage call, transport included",
    ["stage", "method", "outcome"],
    buckets=LATENCY_BUCKETS,
)
STAGE_ERRORS = Counter(
    "vloc_stage_errors_total",
    "Stage calls that failed, by gRPC status code (as seen by the caller)",
    ["stage", "method", "code"],
)
BREAKER_OPEN = Gauge("vloc_stage_breaker_open", "1 while the gateway fails fast on a stage that just failed", ["stage"])
LOCALIZE_SECONDS = Histogram(
    "vloc_localize_seconds", "Whole localize requests, by overall status", ["api", "status"], buckets=LATENCY_BUCKETS
)
MAPS_REFUSED = Counter(
    "vloc_maps_refused_total", "Published map versions refused (corrupt, incomplete); the previous one serves", ["map"]
)
CACHE_LOOKUPS = Counter("vloc_cache_lookups_total", "Cache lookups", ["kind", "result"])
MAP_VERSION_LAST_USED = Gauge(
    "vloc_map_version_last_used_timestamp_seconds",
    "When this process last served (or pre-loaded) a map version; the versions it has loaded",
    ["map", "version"],
)


def mark_map_version(name: str, version: str) -> None:
    MAP_VERSION_LAST_USED.labels(name, version).set(time.time())


def serve_metrics(port: int, host: str = "0.0.0.0") -> None:
    """Expose the metrics over HTTP in a daemon thread (stage services; the gateway uses its own
    REST port instead)."""
    start_http_server(port, addr=host)

"""Who may call the gateway: API keys, their map scopes and rate limits, for REST and gRPC alike,
and CORS for browsers.

With ``VLOC_AUTH=required`` every REST path except the open ones (:data:`OPEN_PATHS`: the page,
health, metrics, the API docs) needs ``Authorization: Bearer <token>``; gRPC ``Localize`` and
``LocalizeSequence`` the same in their ``authorization`` metadata. A missing, unknown or revoked
key is ``unauthenticated`` (401 / UNAUTHENTICATED), a map outside the key's scope
``permission_denied`` (403 / PERMISSION_DENIED), a key over its rate or quota ``rate_limited``
(429 with ``Retry-After`` / RESOURCE_EXHAUSTED with ``retry-after`` trailing metadata). Each
localization (a REST ``/localize``, a gRPC ``Localize``, each frame of a ``LocalizeSequence``)
takes one token from its key's bucket; listing maps and fetching thumbnails take none.
"""

from __future__ import annotations

import logging

from prometheus_client import Counter

from services.common.config import Settings
from services.common.errors import InvalidOption, PermissionDenied, RateLimited, Unauthenticated, VlocError
from services.common.keys import ApiKey, KeyStore
from services.common.ratelimit import RateLimiter

log = logging.getLogger("vloc.auth")

# open whatever VLOC_AUTH says: liveness/readiness probes, Prometheus, the page and the API docs
OPEN_PATHS = frozenset(
    {"/", "/healthz", "/readyz", "/metrics", "/docs", "/docs/oauth2-redirect", "/redoc", "/openapi.json"}
)
# REST requests that run the cascade, and so take a token from the key's bucket
CHARGED = frozenset({("POST", "/localize")})

AUTH_DECISIONS = Counter(
    "vloc_auth_decisions_total", "Requests checked for an API key, by outcome (error code or ok)", ["api", "outcome"]
)


class Auth:
    """The checks, shared by the REST app and the public gRPC API of one gateway process (so
    embedded, both draw from the same in-process buckets)."""

    def __init__(self, store: KeyStore | None, limiter: RateLimiter | None):
        self.store = store
        self.limiter = limiter

    @property
    def required(self) -> bool:
        return self.store is not None

    @classmethod
    def from_settings(cls, settings: Settings) -> Auth:
        if settings.auth == "off":
            log.info("auth is off: every endpoint is open (VLOC_AUTH=required and VLOC_KEYS_FILE turn API keys on)")
            return cls(None, None)
        if not settings.keys_file:
            raise InvalidOption("VLOC_AUTH=required needs a key file: set VLOC_KEYS_FILE (vloc keys create writes it)")
        store = KeyStore(settings.keys_file)
        limiter = RateLimiter(settings.redis_url)
        log.info(
            "auth required: %d active keys in %s, rate limits in %s",
            sum(k.active for k in store.keys()),
            settings.keys_file,
            "Redis" if settings.redis_url else "this process",
        )
        return cls(store, limiter)

    def authenticate(self, authorization: str | None, api: str = "rest") -> ApiKey | None:
        """The caller's key from an ``Authorization`` value; None when auth is off."""
        if self.store is None:
            return None
        scheme, _, token = (authorization or "").strip().partition(" ")
        if not authorization:
            AUTH_DECISIONS.labels(api, "unauthenticated").inc()
            raise Unauthenticated(
                "this endpoint needs an API key: send 'Authorization: Bearer <token>' (`vloc keys create` makes one)"
            )
        key = self.store.lookup(token.strip()) if scheme.lower() == "bearer" else None
        if key is None:
            AUTH_DECISIONS.labels(api, "unauthenticated").inc()
            raise Unauthenticated("the API key is not valid (unknown or revoked); send 'Authorization: Bearer <token>'")
        return key

    def charge(self, key: ApiKey | None, api: str = "rest", cost: int = 1) -> None:
        """Take ``cost`` requests from the key's bucket (and quota) at once, or none and raise
        ``RateLimited``."""
        if key is None or self.limiter is None:
            return
        retry = self.limiter.take(key, cost)
        if retry is not None:
            AUTH_DECISIONS.labels(api, "rate_limited").inc()
            log.info("key %s (%s) over its limit; retry in %.2f s", key.id, key.name, retry)
            quota = f", {key.quota_per_day} a day" if key.quota_per_day else ""
            raise RateLimited(
                f"key {key.id} is over its limit ({key.rate:g} requests/s, burst {key.burst}{quota}); "
                "retry after the Retry-After seconds",
                retry,
            )

    def authorize(self, key: ApiKey | None, map_name: str | None, api: str = "rest") -> None:
        """Raise ``PermissionDenied`` unless the key may query this map."""
        if key is None or map_name is None or key.allows(map_name):
            if key is not None:
                AUTH_DECISIONS.labels(api, "ok").inc()
            return
        AUTH_DECISIONS.labels(api, "permission_denied").inc()
        raise PermissionDenied(
            f"key {key.id} may not query map {map_name!r}; its maps: {', '.join(key.maps)}",
            key_maps=key.maps,
        )

    @staticmethod
    def visible(key: ApiKey | None, map_name: str) -> bool:
        return key is None or key.allows(map_name)


def install(app, auth: Auth, error_response) -> None:
    """The REST check, before a body is read: authenticate (and charge ``CHARGED`` requests)
    every path outside :data:`OPEN_PATHS`; the handlers then check the map scope with
    :func:`request_key`. Register it before the request-id middleware, so it runs inside it."""
    from starlette.concurrency import run_in_threadpool

    app.state.auth = auth
    if not auth.required:
        return

    def check(request) -> ApiKey:
        key = auth.authenticate(request.headers.get("authorization"))
        if (request.method, request.url.path) in CHARGED:
            auth.charge(key)
        return key

    @app.middleware("http")
    async def api_key(request, call_next):
        if request.url.path not in OPEN_PATHS:
            try:  # a stat of the key file and maybe a Redis call: off the event loop
                request.state.api_key = await run_in_threadpool(check, request)
            except VlocError as exc:
                return error_response(exc, getattr(request.state, "request_id", None))
        return await call_next(request)


def request_key(request) -> ApiKey | None:
    return getattr(request.state, "api_key", None)


def install_cors(app, settings: Settings) -> None:
    """CORS for the origins in ``VLOC_CORS_ORIGINS`` (none: no CORS headers at all). Add it last,
    so it is the outermost middleware and also decorates the 401/429 answers."""
    origins = [o.strip() for o in settings.cors_origins.split(",") if o.strip()]
    if not origins:
        return
    from starlette.middleware.cors import CORSMiddleware

    app.add_middleware(
        CORSMiddleware,
        allow_origins=origins,
        allow_methods=["GET", "POST", "OPTIONS"],
        allow_headers=["Authorization", "Content-Type", "X-Request-Id"],
        expose_headers=["Retry-After", "WWW-Authenticate", "X-Request-Id", "X-Vloc-Cache"],
        max_age=600,
    )

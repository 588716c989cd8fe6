"""Per-key token buckets (rate + burst) and daily quotas.

:class:`RateLimiter` keeps the buckets in this process (the embedded deployment) or, given a
Redis URL, in Redis, so that every gateway replica draws from one bucket per key: one Lua script
per request refills, checks and takes atomically on Redis's own clock (replicas' clocks never
enter it). When Redis cannot be reached, a request is counted against an in-process bucket
instead, so limits still hold per replica; that is logged and counted in
``vloc_rate_limit_fallback_total``, never told to the client.
"""

from __future__ import annotations

import logging
import threading
import time

from prometheus_client import Counter

from services.common.keys import ApiKey

log = logging.getLogger("vloc.ratelimit")

RATE_LIMIT_DECISIONS = Counter(
    "vloc_rate_limit_decisions_total", "Requests the rate limiter let through or refused", ["outcome", "backend"]
)
RATE_LIMIT_FALLBACK = Counter(
    "vloc_rate_limit_fallback_total",
    "Requests limited by this process's own bucket because Redis could not be reached",
)

DAY_S = 86_400
REDIS_RETRY_S = 2.0  # after a Redis failure, use the in-process buckets this long before trying again

# KEYS: bucket hash, quota hash; ARGV: rate, burst, cost, quota per day (0: none).
# Returns {allowed (0/1), retry-after seconds as a string} (Lua numbers become integers on return).
TAKE_SCRIPT = """
local rate = tonumber(ARGV[1])
local burst = tonumber(ARGV[2])
local cost = tonumber(ARGV[3])
local quota = tonumber(ARGV[4])
local t = redis.call('TIME')
local now = tonumber(t[1]) + tonumber(t[2]) / 1000000
local day = math.floor(now / 86400)
local used = 0
if quota > 0 then
  local q = redis.call('HMGET', KEYS[2], 'day', 'used')
  if tonumber(q[1]) == day then used = tonumber(q[2]) or 0 end
  if used + cost > quota then
    return {0, tostring((day + 1) * 86400 - now)}
  end
end
local s = redis.call('HMGET', KEYS[1], 'tokens', 'ts')
local tokens = tonumber(s[1])
local ts = tonumber(s[2])
if tokens == nil or ts == nil then
  tokens = burst
  ts = now
end
tokens = math.min(burst, tokens + math.max(0, now - ts) * rate)
local allowed = 0
local retry = 0
if tokens >= cost then
  tokens = tokens - cost
  allowed = 1
else
  retry = (cost - tokens) / rate
end
redis.call('HSET', KEYS[1], 'tokens', tostring(tokens), 'ts', tostring(now))
redis.call('PEXPIRE', KEYS[1], math.ceil(burst / rate * 1000) + 60000)
if allowed == 1 and quota > 0 then
  redis.call('HSET', KEYS[2], 'day', day, 'used', used + cost)
  redis.call('EXPIRE', KEYS[2], 2 * 86400)
end
return {allowed, tostring(retry)}
"""


class MemoryBuckets:
    """Token buckets and quotas in this process (thread-safe)."""

    def __init__(self, clock=time.monotonic, wall=time.time):
        self._clock, self._wall = clock, wall
        self._buckets: dict[str, tuple[float, float]] = {}  # key id -> (tokens, at)
        self._quota: dict[str, tuple[int, int]] = {}  # key id -> (UTC day, used)
        self._lock = threading.Lock()

    def take(self, key: ApiKey, cost: int = 1) -> float | None:
        """None when allowed, else the seconds until it would be."""
        with self._lock:
            now, wall = self._clock(), self._wall()
            day = int(wall // DAY_S)
            used = 0
            if key.quota_per_day:
                q_day, q_used = self._quota.get(key.id, (day, 0))
                used = q_used if q_day == day else 0
                if used + cost > key.quota_per_day:
                    return (day + 1) * DAY_S - wall
            tokens, at = self._buckets.get(key.id, (float(key.burst), now))
            tokens = min(float(key.burst), tokens + max(0.0, now - at) * key.rate)
            if tokens < cost:
                self._buckets[key.id] = (tokens, now)
                return (cost - tokens) / key.rate
            self._buckets[key.id] = (tokens - cost, now)
            if key.quota_per_day:
                self._quota[key.id] = (day, used + cost)
            return None


class RedisBuckets:
    """The same buckets in Redis, shared by every process that uses this Redis."""

    def __init__(self, client, prefix: str = "vloc:ratelimit"):
        self.client = client
        self.prefix = prefix
        self._script = client.register_script(TAKE_SCRIPT)

    @classmethod
    def from_url(cls, url: str) -> RedisBuckets:
        import redis

        return cls(redis.Redis.from_url(url, socket_timeout=0.5, socket_connect_timeout=0.5))

    def take(self, key: ApiKey, cost: int = 1) -> float | None:
        allowed, retry = self._script(
            keys=[f"{self.prefix}:bucket:{key.id}", f"{self.prefix}:quota:{key.id}"],
            args=[key.rate, key.burst, cost, key.quota_per_day or 0],
        )
        return None if int(allowed) == 1 else float(retry)


class RateLimiter:
    """Redis buckets when a URL is given, else (and while Redis is unreachable) in-process ones."""

    def __init__(self, redis_url: str | None = None, clock=time.monotonic):
        self.memory = MemoryBuckets(clock=clock)
        self.redis = RedisBuckets.from_url(redis_url) if redis_url else None
        self._clock = clock
        self._redis_down_until = 0.0
        self._redis_down = False

    @property
    def backend(self) -> str:
        return "redis" if self.redis else "memory"

    def take(self, key: ApiKey, cost: int = 1) -> float | None:
        """None when the request may go on, else the seconds (> 0) to wait."""
        retry, backend = self._take(key, cost)
        RATE_LIMIT_DECISIONS.labels("allowed" if retry is None else "limited", backend).inc()
        return retry

    def _take(self, key: ApiKey, cost: int) -> tuple[float | None, str]:
        if self.redis is None:
            return self.memory.take(key, cost), "memory"
        if self._clock() >= self._redis_down_until:
            import redis

            try:
                retry = self.redis.take(key, cost)
            except redis.RedisError as exc:
                self._redis_down_until = self._clock() + REDIS_RETRY_S
                if not self._redis_down:
                    log.warning(
                        "rate limits: Redis unreachable (%s); limiting with this process's own buckets until it "
                        "answers (vloc_rate_limit_fallback_total counts these requests)",
                        exc,
                    )
                self._redis_down = True
            else:
                if self._redis_down:
                    log.warning("rate limits: Redis answers again; buckets are shared again")
                    self._redis_down = False
                return retry, "redis"
        RATE_LIMIT_FALLBACK.inc()
        return self.memory.take(key, cost), "memory-fallback"

"""API keys: who may call the public endpoints, on which maps, how fast.

A key is a random token (``vloc_`` + 43 url-safe characters, 256 bits) shown once when it is
created; the key file (``VLOC_KEYS_FILE``, JSON) keeps only its SHA-256. Each key has an id (what
``vloc keys list`` and the logs name), a name, the maps it may query (``["*"]``: all), a rate
(requests per second, with a burst) and optionally a daily quota.

Writers (``vloc keys create|revoke``) replace the file atomically under a lock; servers stat it
on each lookup and reload it when it changed, so a revocation takes effect on a running server
at its next request, without a restart.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import logging
import os
import secrets
import tempfile
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

from services.common.mapstore import check_map_name

log = logging.getLogger("vloc.keys")

TOKEN_PREFIX = "vloc_"
FILE_VERSION = 1


def new_token() -> str:
    return TOKEN_PREFIX + secrets.token_urlsafe(32)


def hash_token(token: str) -> str:
    """SHA-256 of the token. A slow password hash (bcrypt, scrypt, Argon2) exists to make guessing
    low-entropy passwords from a stolen hash expensive; these tokens are 256 random bits, which no
    amount of guessing recovers from a fast hash, and a fast hash lets every request be checked by
    one dictionary lookup instead of a deliberately slow derivation."""
    return hashlib.sha256(token.encode()).hexdigest()


@dataclass
class ApiKey:
    id: str
    name: str
    hash: str
    maps: list[str]
    rate: float  # requests per second, refilled continuously
    burst: int  # bucket size: requests that may come at once
    quota_per_day: int | None = None  # requests per UTC day, None: unlimited
    hint: str = ""  # the token's first characters, to tell keys apart (never enough to use)
    created_at: float = field(default_factory=time.time)
    revoked_at: float | None = None

    @property
    def active(self) -> bool:
        return self.revoked_at is None

    def allows(self, map_name: str | None) -> bool:
        return "*" in self.maps or (map_name is not None and map_name in self.maps)


class KeyFileError(ValueError):
    """The key file is there but is not a key file vloc can read."""


class KeyStore:
    """The key file, read on demand: :meth:`lookup` re-reads it when its mtime, size or inode
    changed since the last read (a cheap ``stat`` per request)."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self._stamp: tuple | None = None
        self._keys: list[ApiKey] = []
        self._by_hash: dict[str, ApiKey] = {}
        self._lock = threading.Lock()

    # reading -------------------------------------------------------------------------------
    def _stat(self) -> tuple | None:
        try:
            st = self.path.stat()
        except FileNotFoundError:
            return None
        return (st.st_mtime_ns, st.st_size, st.st_ino)

    def _read(self) -> list[ApiKey]:
        """The file's keys (none when there is no file yet), or :class:`KeyFileError` naming what
        is wrong with it: not JSON, not vloc's layout, a folder, unreadable."""
        try:
            data = json.loads(self.path.read_text())
        except FileNotFoundError:
            return []
        except (OSError, UnicodeDecodeError, ValueError) as exc:
            raise KeyFileError(f"the key file {self.path} cannot be read: {exc}") from None
        entries = data.get("keys") if isinstance(data, dict) else None
        if not isinstance(entries, list) or not all(isinstance(k, dict) for k in entries):
            raise KeyFileError(
                f"the key file {self.path} is not vloc's: it must be a JSON object whose 'keys' is a list of "
                "objects (vloc keys create writes one)"
            )
        try:
            return [ApiKey(**k) for k in entries]
        except TypeError as exc:
            raise KeyFileError(f"the key file {self.path} has a key vloc cannot read: {exc}") from None

    def _refresh(self) -> None:
        stamp = self._stat()
        if stamp == self._stamp and self._stamp is not None:
            return
        with self._lock:
            stamp = self._stat()
            if stamp == self._stamp and self._stamp is not None:
                return
            try:
                keys = self._read()
            except KeyFileError as exc:  # a hand edit gone wrong: keep the last good keys
                log.error(
                    "key file %s is unreadable (%s); keeping the %d keys read before", self.path, exc, len(self._keys)
                )
                self._stamp = stamp
                return
            first = self._stamp is None
            self._keys = keys
            self._by_hash = {k.hash: k for k in keys if k.active}
            self._stamp = stamp
            (log.debug if first else log.info)("read %d active keys from %s", len(self._by_hash), self.path)

    def lookup(self, token: str) -> ApiKey | None:
        """The active key this token belongs to, or None."""
        self._refresh()
        return self._by_hash.get(hash_token(token))

    def keys(self) -> list[ApiKey]:
        """Every key in the file as it is now; a file that cannot be read is an error here
        (``vloc keys list``), where a server keeps the keys it read before."""
        return self._read()

    # writing -------------------------------------------------------------------------------
    @contextlib.contextmanager
    def _locked(self):
        """An exclusive lock beside the file, so two ``vloc keys`` commands never lose a write."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.path.with_name(self.path.name + ".lock"), "a") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(lock, fcntl.LOCK_UN)

    def _write(self, keys: list[ApiKey]) -> None:
        """Replace the file atomically: a reader sees the old file or the new one, never half."""
        body = json.dumps({"version": FILE_VERSION, "keys": [asdict(k) for k in keys]}, indent=2) + "\n"
        fd, tmp = tempfile.mkstemp(dir=self.path.parent, prefix=f".{self.path.name}.", suffix=".tmp")
        try:
            with os.fdopen(fd, "w") as handle:
                handle.write(body)
                handle.flush()
                os.fsync(handle.fileno())
            os.chmod(tmp, 0o600)  # hashes only, but nobody else needs to read them
            os.replace(tmp, self.path)
        except BaseException:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
            raise
        with contextlib.suppress(OSError):  # the rename itself durable
            dirfd = os.open(self.path.parent, os.O_RDONLY)
            try:
                os.fsync(dirfd)
            finally:
                os.close(dirfd)

    def create(
        self, name: str, maps: list[str], rate: float, burst: int, quota_per_day: int | None = None
    ) -> tuple[ApiKey, str]:
        """A new key and its token (the only time the token exists outside the caller)."""
        if not name.strip():
            raise ValueError("a key needs a name (who or what it is for: it is in the logs and in vloc keys list)")
        if not maps:
            raise ValueError("a key needs at least one map (or '*' for all)")
        for map_name in maps:
            if map_name != "*":
                check_map_name(map_name)  # a name no map can have would never allow anything
        if rate <= 0 or burst < 1:
            raise ValueError("a key needs a rate > 0 requests per second and a burst of at least 1")
        if quota_per_day is not None and quota_per_day < 1:
            raise ValueError("a quota must be at least 1 request per day")
        token = new_token()
        with self._locked():
            keys = self._read()
            ids = {k.id for k in keys}
            key_id = "key_" + secrets.token_hex(4)
            while key_id in ids:
                key_id = "key_" + secrets.token_hex(4)
            key = ApiKey(
                id=key_id,
                name=name,
                hash=hash_token(token),
                maps=maps,
                rate=float(rate),
                burst=int(burst),
                quota_per_day=quota_per_day,
                hint=token[: len(TOKEN_PREFIX) + 4],
            )
            self._write([*keys, key])
        return key, token

    def revoke(self, key_id: str) -> ApiKey:
        """Mark a key revoked (it stays listed, so the logs' ids still mean something)."""
        with self._locked():
            keys = self._read()
            for key in keys:
                if key.id == key_id:
                    if key.active:
                        key.revoked_at = time.time()
                        self._write(keys)
                    return key
        raise KeyError(key_id)

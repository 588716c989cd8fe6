"""``vloc keys create|list|revoke``: the API keys of a gateway run with ``VLOC_AUTH=required``.

The key file is ``--keys-file`` or ``$VLOC_KEYS_FILE``; a running gateway re-reads it when it
changes, so a new or revoked key takes effect at its next request.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from services.common.config import Settings
from services.common.errors import InvalidOption, NotFound
from services.common.keys import KeyStore
from services.common.mapstore import list_map_names


def _store(args, settings: Settings) -> KeyStore:
    path = args.keys_file or settings.keys_file
    if not path:
        raise InvalidOption("name the key file: --keys-file PATH or VLOC_KEYS_FILE")
    return KeyStore(path)


def cmd_create(args, settings: Settings) -> int:
    maps = [m.strip() for m in args.maps.split(",") if m.strip()]
    key, token = _store(args, settings).create(args.name, maps, args.rate, args.burst, args.quota_per_day)
    quota = f", {key.quota_per_day} a day" if key.quota_per_day else ""
    print(
        f"created {key.id} ({key.name}): maps {', '.join(key.maps)}; {key.rate:g} requests/s, burst {key.burst}{quota}",
        file=sys.stderr,
    )
    published = list_map_names(settings.maps_dir)
    unpublished = [m for m in key.maps if m != "*" and m not in published]
    if unpublished:  # allowed (a key for a map still to be built), but a typo would go unnoticed
        print(
            f"note: no map named {' or '.join(unpublished)} is published under {settings.maps_dir} "
            f"(VLOC_MAPS_DIR) yet; the key covers {'them' if len(unpublished) > 1 else 'it'} once published",
            file=sys.stderr,
        )
    print("the token below is shown once and cannot be recovered; store it now:", file=sys.stderr)
    print(token)  # alone on stdout: TOKEN=$(vloc keys create ...)
    return 0


def _when(ts: float | None) -> str:
    return time.strftime("%Y-%m-%d %H:%M", time.gmtime(ts)) if ts else "-"


def cmd_list(args, settings: Settings) -> int:
    keys = _store(args, settings).keys()
    if args.json:  # never the hashes: ids, names and limits only
        out = [{k: v for k, v in vars(key).items() if k != "hash"} for key in keys]
        print(json.dumps(out, indent=2))
        return 0
    if not keys:
        print("no keys (vloc keys create makes one)")
        return 0
    rows = [("ID", "NAME", "TOKEN", "MAPS", "RATE/S", "BURST", "QUOTA/DAY", "CREATED (UTC)", "REVOKED")]
    for k in keys:
        rows.append(
            (
                k.id,
                k.name,
                f"{k.hint}..." if k.hint else "-",
                ",".join(k.maps),
                f"{k.rate:g}",
                str(k.burst),
                str(k.quota_per_day or "-"),
                _when(k.created_at),
                _when(k.revoked_at),
            )
        )
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    for r in rows:
        print("  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip())
    return 0


def cmd_revoke(args, settings: Settings) -> int:
    try:
        key = _store(args, settings).revoke(args.id)
    except KeyError:
        raise NotFound(f"no key {args.id!r} (vloc keys list shows the ids)") from None
    print(f"revoked {key.id} ({key.name}) at {_when(key.revoked_at)} UTC; servers refuse it from their next request")
    return 0


def add_parsers(sub) -> None:
    p = sub.add_parser(
        "keys",
        help="API keys: create, list, revoke (for VLOC_AUTH=required)",
        description="Manage the API keys a gateway with VLOC_AUTH=required accepts. Keys live in a JSON file "
        "(--keys-file or VLOC_KEYS_FILE) holding only their SHA-256; a running gateway re-reads it when it "
        "changes. Clients send the token as 'Authorization: Bearer <token>' (gRPC: 'authorization' metadata).",
    )
    keys_sub = p.add_subparsers(dest="keys_command", required=True, metavar="ACTION")
    common = {"type": Path, "help": "the key file (default: $VLOC_KEYS_FILE)"}

    c = keys_sub.add_parser(
        "create",
        help="make a key and print its token (once)",
        description="Make a key and print its token on stdout, once: only its hash is stored. "
        "Example: vloc keys create --name app --maps corridor,town --rate 5 --burst 10",
    )
    c.add_argument("--name", required=True, help="who or what the key is for (shown in lists and logs)")
    c.add_argument("--maps", default="*", help="comma-separated maps the key may query; '*' (default): all")
    c.add_argument("--rate", type=float, default=5.0, help="requests per second, refilled continuously (5)")
    c.add_argument("--burst", type=int, default=10, help="requests that may come at once (10)")
    c.add_argument("--quota-per-day", type=int, help="requests per UTC day (default: no quota)")
    c.add_argument("--keys-file", **common)
    c.set_defaults(func=cmd_create)

    ls = keys_sub.add_parser(
        "list", help="list keys (ids, names, scopes, limits; never tokens)", description="List the keys."
    )
    ls.add_argument("--json", action="store_true", help="as JSON (still without hashes)")
    ls.add_argument("--keys-file", **common)
    ls.set_defaults(func=cmd_list)

    r = keys_sub.add_parser(
        "revoke",
        help="revoke a key by id",
        description="Revoke a key: running gateways refuse it from their next request (it stays listed).",
    )
    r.add_argument("id", help="the key's id (vloc keys list)")
    r.add_argument("--keys-file", **common)
    r.set_defaults(func=cmd_revoke)

"""``vloc probe`` and ``vloc localize``: ask a running server, print what it says."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from index_builder.cli.args import parse_floats, positive_number
from services.common.config import Settings, check_address
from services.common.geo import format_metres
from services.contracts.stages import STAGE_ORDER


def cmd_probe(args, settings: Settings) -> int:
    """Exit 0 when the server is ready: a gRPC health check (``HOST:PORT``) or a GET of a URL;
    with the process's TLS settings (VLOC_TLS_*) it speaks TLS, presenting its certificate."""
    from services.common.tls import TlsFiles

    tls = TlsFiles.from_settings(settings)
    if args.target.startswith(("http://", "https://")):
        import ssl

        import httpx

        try:
            verify = ssl.create_default_context(cafile=str(tls.ca)) if tls and tls.ca else True
            code = httpx.get(args.target, timeout=args.timeout, verify=verify).status_code
        except httpx.HTTPError as exc:  # nothing answered: not the same as a server that is not ready
            print(f"UNREACHABLE ({exc or type(exc).__name__})")
            return 1
        print("SERVING" if code == 200 else f"NOT_SERVING (HTTP {code})")
        return 0 if code == 200 else 1
    from services.common.grpc_service import check_health

    status = check_health(args.target, args.timeout, credentials=tls.channel_credentials() if tls else None)
    print(status)
    return 0 if status == "SERVING" else 1


def connection_options(args, settings: Settings) -> dict:
    """What ``vloc localize`` sends with every request: the API key (``--api-key``, default
    $VLOC_API_KEY) as a bearer token, and the CA that signed the server's certificate
    (``--cacert``, default $VLOC_TLS_CA) for https:// servers of a private PKI."""
    import ssl

    options = {}
    if args.api_key:
        options["headers"] = {"Authorization": f"Bearer {args.api_key}"}
    ca = args.cacert or settings.tls_ca
    if ca:
        if not Path(ca).is_file():
            raise ValueError(f"--cacert {ca}: no such file (the deployment's ca.pem, written by `vloc certs DIR`)")
        options["verify"] = ssl.create_default_context(cafile=str(ca))
    return options


def unreachable_message(server: str, exc: Exception) -> str:
    """Why nothing answered at ``server``: a certificate this client does not trust is not a
    server that is down (it said "is `vloc serve` running there?" of a running TLS server)."""
    if "Hostname mismatch" in str(exc) or "IP address mismatch" in str(exc):
        return (
            f"error: {server}'s certificate does not name the host called ({exc}): call it by a name the "
            "certificate has, or make certificates that name it (`vloc certs DIR --hosts NAME`)"
        )
    if "CERTIFICATE_VERIFY_FAILED" in str(exc):
        return (
            f"error: {server} presents a certificate this client does not trust ({exc}): pass --cacert with the CA "
            "that signed it (a `vloc certs` deployment: its ca.pem; or set VLOC_TLS_CA)"
        )
    return f"error: cannot reach {server} ({exc or type(exc).__name__}): is `vloc serve` running there?"


def cmd_localize(args, settings: Settings) -> int:
    import httpx

    params = {
        k: v
        for k, v in {"map": args.map, "until": args.until, "top_k": args.top_k, "budget_ms": args.budget_ms}.items()
        if v is not None
    }
    if args.prior:
        lat, lon, radius = parse_floats(args.prior, 3, "--prior")
        params.update(prior_lat=lat, prior_lon=lon, prior_radius_m=radius)
    if args.sequence:  # the same options as the JSON part of the request
        from index_builder.cli.localize_sequence import cmd_localize_sequence

        options = {k: v for k, v in params.items() if not k.startswith("prior_")}
        if args.prior:
            options["prior"] = {"lat": lat, "lon": lon, "radius_m": radius}
        return cmd_localize_sequence(args, options, connection_options(args, settings))
    if Path(args.image).is_dir():
        raise ValueError(f"{args.image} is a folder: add --sequence to localize its frames in order, or name one photo")
    if not Path(args.image).is_file():
        raise ValueError(f"no photo at {args.image}")
    connection = connection_options(args, settings)
    try:
        with open(args.image, "rb") as handle:
            response = httpx.post(
                f"{args.server.rstrip('/')}/localize",
                params=params,
                files={"image": (Path(args.image).name, handle)},
                timeout=args.timeout,
                **connection,
            )
    except httpx.HTTPError as exc:
        print(unreachable_message(args.server, exc), file=sys.stderr)
        return 2
    body = server_json(response, args.server)
    if args.json:
        body.pop("images", None)
        print(json.dumps(body, indent=2))
    elif "error" in body:
        print(f"error {response.status_code}: {error_message(body)}", file=sys.stderr)
    else:
        print(describe_answer(body))
    return 0 if response.status_code == 200 else 1


def server_json(response, server: str) -> dict:
    """The body of a vloc server's answer; a reason instead of a JSON traceback when whatever
    answered at ``server`` is not one (another service on the port, a proxy's error page)."""
    try:
        return response.json()
    except ValueError:
        kind = response.headers.get("content-type", "no content type")
        raise ValueError(
            f"{server} answered HTTP {response.status_code} ({kind}), not vloc's JSON: is `vloc serve` what runs there?"
        ) from None


def error_message(body: dict) -> str:
    """What a vloc error body says, or the body itself when it has no vloc error in it."""
    return body["error"]["message"] if isinstance(body.get("error"), dict) else str(body)


def describe_answer(body: dict) -> str:
    lines = [
        f"status: {body['status']}  (map {body['map']['name']}/{body['map']['version']}, request {body['request_id']})"
    ]
    loc = body.get("location")
    if loc:
        lines.append(
            f"location: {loc['lat']:.6f}, {loc['lon']:.6f}  within {format_metres(loc['accuracy_m'])} "
            f"(confidence {loc['confidence']:.2f}, from stage '{loc['stage']}')"
        )
        lines.append(f"  {openstreetmap_url(loc['lat'], loc['lon'])}")
    if body.get("pose"):
        p = body["pose"]
        heading = f", heading {p['heading_deg']:.1f} deg" if p.get("heading_deg") is not None else ""
        # how it was made: the refine method and the camera it assumed (as the web page says)
        refine = next((s.get("detail") or {} for s in body["stages"] if s["stage"] == "refine"), {})
        camera = refine.get("intrinsics_source")
        made = f" by {p['method']}" + (f" (intrinsics: {camera})" if camera else "")
        lines.append(f"pose{made}: centre {[round(v, 3) for v in p['position']]} in the {p['frame']}{heading}")
    for s in body["stages"]:
        lines.append(f"  {s['stage']:<9} {s['status']:<15} conf {s['confidence']:.2f} {s['ms']:8.1f} ms  {s['reason']}")
    for i, c in enumerate(body["candidates"], 1):
        inl = f", {c['inliers']} inliers" if c.get("inliers") is not None else ""
        lines.append(f"  #{i} {c['path']}  sim {c['score']:.3f}{inl}")
    return "\n".join(lines)


def openstreetmap_url(lat: float, lon: float) -> str:
    """A link that shows the point on a map, as the web page's does."""
    return f"https://www.openstreetmap.org/?mlat={lat:.6f}&mlon={lon:.6f}#map=19/{lat:.6f}/{lon:.6f}"


def probe_target(text: str) -> str:
    """A URL, or ``HOST:PORT`` with a port gRPC can dial (``[::1]:50061`` for IPv6): a bare host
    or a port out of range was dialled and reported UNAVAILABLE after the timeout, as if a
    server were down."""
    if text.startswith(("http://", "https://")):
        return text
    try:
        return check_address(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"{text!r} is neither HOST:PORT (a port 1-65535) nor a URL such as http://127.0.0.1:8000/readyz"
        ) from None


def server_url(text: str) -> str:
    """``127.0.0.1:8000`` means ``http://127.0.0.1:8000``, as curl reads it."""
    return text if "://" in text else f"http://{text}"


def add_parsers(sub) -> None:
    p = sub.add_parser("probe", help="exit 0 when a server is ready (gRPC health check, or HTTP GET of a URL)")
    p.add_argument(
        "target", type=probe_target, help="HOST:PORT of a gRPC service, or a URL such as http://127.0.0.1:8000/readyz"
    )
    p.add_argument("--timeout", type=float, default=2.0)
    p.set_defaults(func=cmd_probe)

    p = sub.add_parser("localize", help="send a photo (or a folder of frames) to a running server, print the answer")
    p.add_argument("image", help="photo to localize (with --sequence: a folder of frames)")
    p.add_argument(
        "--sequence",
        action="store_true",
        help="IMAGE is a folder of frames taken in file-name order: localize them as one sequence "
        "(POST /localize/sequence) and print each frame's answer beside the track",
    )
    p.add_argument(
        "--server",
        type=server_url,
        default="http://127.0.0.1:8000",
        help="the vloc server's URL (default %(default)s; http:// is assumed when no scheme is given)",
    )
    p.add_argument("--map", help="the map to localize in (default: the server's --map, or its only map)")
    p.add_argument("--until", choices=[stage.value for stage in STAGE_ORDER], help="the last stage to run")
    p.add_argument("--top-k", type=int, help="candidates to return")
    p.add_argument("--budget-ms", type=int, help="the request's time budget (default: the server's)")
    p.add_argument("--prior", help="LAT,LON,RADIUS_M: only consider candidates within the radius")
    p.add_argument(
        "--timeout", type=positive_number, default=60.0, help="seconds to wait for the answer (default %(default)s)"
    )
    p.add_argument(
        "--api-key",
        default=os.environ.get("VLOC_API_KEY"),
        help="the API key a server with VLOC_AUTH=required asks for (`vloc keys create`; default $VLOC_API_KEY)",
    )
    p.add_argument(
        "--cacert",
        type=Path,
        help="the CA that signed an https:// server's certificate (a `vloc certs` deployment: its ca.pem; "
        "default $VLOC_TLS_CA)",
    )
    p.add_argument("--json", action="store_true", help="print the raw JSON answer")
    p.set_defaults(func=cmd_localize)

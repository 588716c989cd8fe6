"""``vloc certs DIR``: a CA and one certificate per service for TLS and mutual TLS
(:mod:`index_builder.certs`, :mod:`services.common.tls`)."""

from __future__ import annotations

from pathlib import Path

from services.common.config import Settings


def cmd_certs(args, settings: Settings) -> int:
    from index_builder.certs import CA_FILE, DNS_LABEL, make_certificates

    directory = Path(args.directory)
    if directory.exists() and not directory.is_dir():
        raise ValueError(f"{directory} is a file: name a folder for the certificates")
    if (directory / CA_FILE).is_file():
        if args.keep:
            print(f"{directory / CA_FILE} exists: keeping the certificates there (--keep)")
            return 0
        # it was replaced without a word, and every certificate it had signed stopped verifying
        raise ValueError(
            f"{directory} already holds a CA ({CA_FILE}): --keep keeps it; a new CA invalidates every "
            "certificate the old one signed, so remove the folder first if that is what you want"
        )
    services = [s.strip() for s in args.services.split(",") if s.strip()]
    # each name becomes a file name and a DNS name: 'ca' would overwrite the CA, '../x' escape DIR
    bad = [s for s in services if f"{s}.pem" == CA_FILE or not DNS_LABEL.fullmatch(s)]
    if bad or not services:
        raise ValueError(
            f"--services {args.services!r}: give one or more names of letters, digits and '-' "
            f"(not 'ca', the CA's own file){'; refused: ' + ', '.join(map(repr, bad)) if bad else ''}"
        )
    twice = sorted({s for s in services if services.count(s) > 1})
    if twice:  # the second certificate overwrote the first's files
        raise ValueError(f"--services names {', '.join(map(repr, twice))} more than once")
    hosts = [h.strip() for h in args.hosts.split(",") if h.strip()]
    written = make_certificates(directory, services, hosts)
    print(
        f"wrote {written['ca']} (the CA; ca.key beside it signs, keep it off the servers) and, per service, "
        f"<name>.pem / <name>.key for: {', '.join(services)}"
    )
    print(
        "serve with VLOC_TLS_CERT=<dir>/<name>.pem VLOC_TLS_KEY=<dir>/<name>.key VLOC_TLS_CA=<dir>/ca.pem "
        "(stage services then require the gateway's certificate)"
    )
    return 0


def add_parsers(sub) -> None:
    from index_builder.certs import DEFAULT_SERVICES

    p = sub.add_parser(
        "certs",
        help="make a CA and per-service certificates for TLS between and in front of the services",
        description="Write ca.pem and, for each service, <service>.pem/.key valid for its compose host "
        "name, localhost and 127.0.0.1 (server and client auth), for a self-contained "
        "deployment; production deployments use their own PKI.",
    )
    p.add_argument("directory", help="folder to write the PEM files into (created)")
    p.add_argument(
        "--services", default=",".join(DEFAULT_SERVICES), help="comma-separated names (default: %(default)s)"
    )
    p.add_argument("--keep", action="store_true", help="do nothing when DIR already holds a CA (compose's one-shot)")
    p.add_argument("--hosts", default="", help="extra DNS names every certificate is valid for, comma-separated")
    p.set_defaults(func=cmd_certs)

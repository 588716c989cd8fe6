"""Certificates for a deployment: a private CA and one certificate per service, each valid for
its compose host name (and localhost), so the gateway and the stages can speak mutual TLS and
REST / the public gRPC API can be served over TLS. For production, use certificates from your
own PKI; these are for a self-contained deployment and for tests."""

from __future__ import annotations

import datetime as dt
import ipaddress
import os
import re
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

DEFAULT_SERVICES = ("gateway", "descriptor", "index", "rerank", "pose", "worker")
DNS_LABEL = re.compile(r"[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?")  # RFC 1123: no '-' at either end
CA_FILE = "ca.pem"  # the CA certificate; its key beside it, ca.key
VALIDITY = dt.timedelta(days=825)  # the longest validity clients accept for a server certificate


def _name(common_name: str) -> x509.Name:
    return x509.Name(
        [x509.NameAttribute(NameOID.ORGANIZATION_NAME, "vloc"), x509.NameAttribute(NameOID.COMMON_NAME, common_name)]
    )


def _write(path: Path, data: bytes, private: bool = False) -> None:
    path.write_bytes(data)
    if private:
        os.chmod(path, 0o600)


def _key_pem(key) -> bytes:
    return key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )


def host_name(host: str) -> x509.GeneralName:
    """The subject alternative name of a host a certificate is valid for: an IP address as an
    IP address (a client checks an address against those, never against DNS names), else a
    DNS name of dot-separated labels, the first may be ``*``. ValueError names what is wrong."""
    try:
        return x509.IPAddress(ipaddress.ip_address(host))
    except ValueError:
        pass
    name = host[:-1] if host.endswith(".") else host  # the root's dot of a fully qualified name
    labels = name.split(".")
    if labels[0] == "*":
        labels = labels[1:]
    # an all-digit last label is no top-level domain: a mistyped address such as 10.0.0.700
    if not labels or len(name) > 253 or not all(DNS_LABEL.fullmatch(label) for label in labels) or labels[-1].isdigit():
        raise ValueError(
            f"{host!r} is neither an IP address nor a DNS name (labels of letters, digits and '-', "
            "separated by dots, the last not all digits; the first may be '*')"
        )
    return x509.DNSName(name)


def make_certificates(directory: Path, services=DEFAULT_SERVICES, extra_hosts=()) -> dict[str, Path]:
    """Write ``ca.pem`` (+ ``ca.key``) and ``<service>.pem`` / ``<service>.key`` for each
    service into ``directory``; returns the paths written. Each certificate serves and
    authenticates (server and client auth), for ``<service>``, ``localhost``, 127.0.0.1 and
    ``extra_hosts``; a bad one raises ValueError (:func:`host_name`) before anything is written."""
    extra_names = [host_name(h) for h in extra_hosts]
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    now = dt.datetime.now(dt.UTC)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca = (
        x509.CertificateBuilder()
        .subject_name(_name("vloc CA"))
        .issuer_name(_name("vloc CA"))
        .public_key(ca_key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(now + VALIDITY)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True,
                key_cert_sign=True,
                crl_sign=True,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .sign(ca_key, hashes.SHA256())
    )
    written = {"ca": directory / CA_FILE}
    _write(written["ca"], ca.public_bytes(serialization.Encoding.PEM))
    _write(directory / "ca.key", _key_pem(ca_key), private=True)
    for service in services:
        key = ec.generate_private_key(ec.SECP256R1())
        # each name once (--hosts localhost,127.0.0.1 repeated the defaults)
        names = list(
            dict.fromkeys(
                [
                    x509.DNSName(service),
                    x509.DNSName("localhost"),
                    x509.IPAddress(ipaddress.ip_address("127.0.0.1")),
                    *extra_names,
                ]
            )
        )
        cert = (
            x509.CertificateBuilder()
            .subject_name(_name(service))
            .issuer_name(ca.subject)
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(minutes=5))
            .not_valid_after(now + VALIDITY)
            .add_extension(x509.SubjectAlternativeName(names), critical=False)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(
                x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                critical=False,
            )
            .sign(ca_key, hashes.SHA256())
        )
        _write(directory / f"{service}.pem", cert.public_bytes(serialization.Encoding.PEM))
        _write(directory / f"{service}.key", _key_pem(key), private=True)
        written[service] = directory / f"{service}.pem"
    return written

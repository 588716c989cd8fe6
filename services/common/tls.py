"""TLS for the public endpoints and mutual TLS between the gateway and the stage services.

Three PEM files, named by Settings (``VLOC_TLS_CERT``, ``VLOC_TLS_KEY``, ``VLOC_TLS_CA``):

* cert + key: this process's identity, served on REST (uvicorn) and on every gRPC server it runs;
* CA: the authority the deployment's certificates are signed by. A gRPC server given a CA
  requires its clients to present a certificate signed by it (mutual TLS: only the gateway
  reaches the stages); the gateway's stage clients verify the stages against it and present
  their own certificate.

``vloc certs DIR`` makes a CA and one certificate per service for a compose deployment.
"""

from __future__ import annotations

import ssl
from dataclasses import dataclass
from pathlib import Path

import grpc

from services.common.errors import InvalidOption


@dataclass(frozen=True)
class TlsFiles:
    cert: Path
    key: Path
    ca: Path | None = None

    @classmethod
    def from_settings(cls, settings) -> TlsFiles | None:
        """None when TLS is off (no cert configured); a clear error when half configured."""
        cert, key, ca = settings.tls_cert, settings.tls_key, settings.tls_ca
        if not cert and not key:
            if ca:
                raise InvalidOption(
                    "VLOC_TLS_CA is set but VLOC_TLS_CERT / VLOC_TLS_KEY are not: mutual TLS needs "
                    "this process's own certificate too (make them with `vloc certs DIR`)"
                )
            return None
        if not (cert and key):
            raise InvalidOption(
                "TLS needs both VLOC_TLS_CERT and VLOC_TLS_KEY (PEM files; `vloc certs DIR` makes them)"
            )
        files = cls(Path(cert), Path(key), Path(ca) if ca else None)
        for path in (files.cert, files.key, files.ca):
            if path is not None and path.is_dir():
                raise InvalidOption(
                    f"TLS file {path} is a folder: name the PEM file in it (`vloc certs DIR` wrote them)"
                )
            if path is not None and not path.is_file():
                raise InvalidOption(f"TLS file {path} does not exist")
        files.check_readable()
        return files

    def check_readable(self) -> None:
        """Load the files as a TLS server would, so that a swapped pair, a key of another
        certificate or a file that is not PEM is named here; gRPC only failed to bind ("the port
        is in use"), and uvicorn said "[SSL] PEM lib" after it had logged that it was serving."""
        context = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
        try:
            context.load_cert_chain(self.cert, self.key)
        except ssl.SSLError as exc:
            raise InvalidOption(
                f"VLOC_TLS_CERT {self.cert} and VLOC_TLS_KEY {self.key} are not a PEM certificate and its own "
                f"private key ({exc.reason or exc}); `vloc certs DIR` writes NAME.pem and NAME.key pairs"
            ) from None
        if self.ca is not None:
            try:
                context.load_verify_locations(cafile=self.ca)
            except ssl.SSLError as exc:
                raise InvalidOption(f"VLOC_TLS_CA {self.ca} is not a PEM certificate ({exc.reason or exc})") from None

    def _read(self) -> tuple[bytes, bytes, bytes | None]:
        return self.key.read_bytes(), self.cert.read_bytes(), self.ca.read_bytes() if self.ca else None

    def server_credentials(self, client_auth: bool) -> grpc.ServerCredentials:
        """``client_auth``: require a client certificate signed by the CA (the stage services:
        only the gateway may call them); the public API authenticates clients by API key."""
        key, cert, ca = self._read()
        if client_auth and ca is None:
            raise InvalidOption("mutual TLS needs VLOC_TLS_CA, the CA the gateway's certificate is signed by")
        return grpc.ssl_server_credentials(
            [(key, cert)], root_certificates=ca if client_auth else None, require_client_auth=client_auth
        )

    def channel_credentials(self) -> grpc.ChannelCredentials:
        key, cert, ca = self._read()
        return grpc.ssl_channel_credentials(root_certificates=ca, private_key=key, certificate_chain=cert)


def tls_mismatch_hint(details: str, over_tls: bool) -> str:
    """What to check when a call to a stage failed at the connection in the way a TLS mismatch
    fails, or "". gRPC reports a plaintext call to a mutual-TLS stage as "Socket closed" (the
    stage hangs up on bytes that are not a TLS hello) and a TLS call to a plaintext stage as a
    failed handshake, neither naming TLS as the cause."""
    if not over_tls and "Socket closed" in details:
        return (
            "; this call was plaintext: if that service serves TLS (VLOC_TLS_CERT set there), give "
            "this process VLOC_TLS_CERT, VLOC_TLS_KEY and VLOC_TLS_CA too, to call it over mutual TLS"
        )
    if over_tls and "handshake" in details.lower():
        return (
            "; the TLS handshake failed: the service may serve plaintext (give it the same VLOC_TLS_* "
            "variables), or its certificate is not signed by this process's VLOC_TLS_CA or does not "
            "name the host called (`vloc certs --hosts`)"
        )
    return ""

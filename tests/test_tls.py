"""TLS in front of the public endpoints and mutual TLS between the gateway and a stage, on real
servers with certificates made by `vloc certs` (the CLI, run as a user would)."""

from __future__ import annotations

import ssl
import subprocess
import sys
import time

import grpc
import httpx
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from services.common.errors import StageUnavailable
from services.common.grpc_service import check_health
from services.common.tls import TlsFiles
from services.contracts.stages import MapRef
from services.gateway.remote import RemoteIndex, StageClient
from tests.servers import free_port, running


@pytest.fixture(scope="module")
def certs(tmp_path_factory):
    directory = tmp_path_factory.mktemp("certs")
    done = subprocess.run(
        [sys.executable, "-m", "index_builder.cli", "certs", str(directory)], capture_output=True, text=True, timeout=60
    )
    assert done.returncode == 0, done.stderr
    return directory


def tls_env(certs, name: str) -> dict:
    return {
        "VLOC_TLS_CERT": str(certs / f"{name}.pem"),
        "VLOC_TLS_KEY": str(certs / f"{name}.key"),
        "VLOC_TLS_CA": str(certs / "ca.pem"),
    }


def wait_serving(address: str, credentials, timeout_s: float = 120.0) -> None:
    deadline = time.monotonic() + timeout_s
    while check_health(address, credentials=credentials) != "SERVING":
        assert time.monotonic() < deadline, f"{address} not SERVING over TLS after {timeout_s} s"
        time.sleep(0.3)


def test_rest_and_public_grpc_over_tls(certs, corridor_map, maps_dir, shared_data, tmp_path):
    port, grpc_port = free_port(), free_port()
    ca = ssl.create_default_context(cafile=str(certs / "ca.pem"))
    with running(
        ["serve", "--port", str(port), "--grpc-port", str(grpc_port), "--maps-dir", str(maps_dir)],
        env=tls_env(certs, "gateway"),
        log_path=tmp_path / "gateway.log",
    ):
        deadline = time.monotonic() + 120
        while True:
            try:
                if httpx.get(f"https://127.0.0.1:{port}/readyz", verify=ca, timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            assert time.monotonic() < deadline, (tmp_path / "gateway.log").read_text()
            time.sleep(0.3)
        with pytest.raises(httpx.HTTPError):  # plaintext is not served beside TLS
            httpx.get(f"http://127.0.0.1:{port}/readyz", timeout=5)
        with pytest.raises(httpx.HTTPError):  # a client that does not trust the deployment's CA
            httpx.get(f"https://127.0.0.1:{port}/readyz", timeout=5)
        # the public API: TLS, no client certificate needed (clients authenticate with API keys)
        public = grpc.ssl_channel_credentials(root_certificates=(certs / "ca.pem").read_bytes())
        with grpc.secure_channel(f"localhost:{grpc_port}", public) as channel:
            reply = health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(), timeout=10)
            assert reply.status == health_pb2.HealthCheckResponse.SERVING
        assert check_health(f"127.0.0.1:{grpc_port}") != "SERVING"  # plaintext gRPC is refused
        # the CLI client: told which CA to trust, it is answered; not told, it says so (it said
        # "is `vloc serve` running there?" of this running server)
        photo = tmp_path / "q.jpg"
        photo.write_bytes(next((shared_data / "corridor" / "queries").glob("*frame050*")).read_bytes())
        localize = [sys.executable, "-m", "index_builder.cli", "localize", str(photo), "--map", "corridor"]
        localize += ["--server", f"https://localhost:{port}"]
        trusted = subprocess.run(
            [*localize, "--cacert", str(certs / "ca.pem")], capture_output=True, text=True, timeout=120
        )
        assert trusted.returncode == 0 and trusted.stdout.startswith("status: "), trusted.stderr
        untrusted = subprocess.run(localize, capture_output=True, text=True, timeout=120)
        assert untrusted.returncode == 2 and "presents a certificate this client does not trust" in untrusted.stderr


def test_a_stage_answers_only_the_deployments_certificates(certs, corridor_map, maps_dir, tmp_path):
    port = free_port()
    env = {**tls_env(certs, "index"), "VLOC_MAPS_DIR": str(maps_dir)}
    gateway = TlsFiles(certs / "gateway.pem", certs / "gateway.key", certs / "ca.pem").channel_credentials()
    with running(["serve", "index", "--port", str(port)], env=env, log_path=tmp_path / "index.log"):
        wait_serving(f"localhost:{port}", gateway)
        ref = MapRef("corridor", corridor_map.manifest.version)
        query = np.load(corridor_map.path / "descriptors.npy")[3]
        hits = RemoteIndex(StageClient("index", f"localhost:{port}", credentials=gateway)).search(
            ref, query, 3, timeout_s=10
        )
        assert int(hits.ids[0]) == 3  # the database image itself, through mutual TLS
        # a client that trusts the CA but has no certificate of its own is turned away at the handshake
        anonymous = grpc.ssl_channel_credentials(root_certificates=(certs / "ca.pem").read_bytes())
        assert check_health(f"localhost:{port}", credentials=anonymous) == "UNAVAILABLE"
        assert check_health(f"127.0.0.1:{port}") == "UNAVAILABLE"  # and so is plaintext
        # a gateway started without the TLS variables: gRPC says only "Socket closed"
        with pytest.raises(StageUnavailable, match="this call was plaintext: .*VLOC_TLS_CA"):
            RemoteIndex(StageClient("index", f"127.0.0.1:{port}")).search(ref, query, 3, timeout_s=5)


def test_a_tls_call_to_a_plaintext_stage_names_the_handshake(certs):
    """The other mismatch: the gateway has the TLS variables, the stage was started without."""
    from concurrent import futures

    server = grpc.server(futures.ThreadPoolExecutor(1))
    port = server.add_insecure_port("localhost:0")
    server.start()
    try:
        gateway = TlsFiles(certs / "gateway.pem", certs / "gateway.key", certs / "ca.pem").channel_credentials()
        client = StageClient("index", f"localhost:{port}", credentials=gateway)
        with pytest.raises(StageUnavailable, match="TLS handshake failed: the service may serve plaintext"):
            RemoteIndex(client).search(MapRef("m", "v1"), np.zeros(8, np.float32), 3, timeout_s=5)
    finally:
        server.stop(None)


def test_half_configured_tls_says_what_is_missing(certs):
    from services.common.config import Settings
    from services.common.errors import InvalidOption

    with pytest.raises(InvalidOption, match="both VLOC_TLS_CERT and VLOC_TLS_KEY"):
        TlsFiles.from_settings(Settings(tls_cert=certs / "gateway.pem"))
    with pytest.raises(InvalidOption, match="needs this process's own certificate"):
        TlsFiles.from_settings(Settings(tls_ca=certs / "ca.pem"))
    assert TlsFiles.from_settings(Settings()) is None


def test_tls_files_that_are_not_a_matching_pem_pair_are_named_before_serving(certs, tmp_path):
    """A swapped certificate and key, a key of another certificate, a file that is not PEM:
    gRPC said "the port is in use", uvicorn "[SSL] PEM lib" after it had logged serving; a
    folder given for a file was "does not exist"."""
    from services.common.config import Settings
    from services.common.errors import InvalidOption

    (tmp_path / "junk.pem").write_text("not a certificate\n")
    pairs = [
        (certs / "gateway.key", certs / "gateway.pem", "are not a PEM certificate and its own private key"),
        (certs / "gateway.pem", certs / "index.key", "are not a PEM certificate and its own private key"),
        (tmp_path / "junk.pem", certs / "gateway.key", "are not a PEM certificate"),
        (certs, certs / "gateway.key", "is a folder: name the PEM file in it"),
    ]
    for cert, key, says in pairs:
        with pytest.raises(InvalidOption, match=says):
            TlsFiles.from_settings(Settings(tls_cert=cert, tls_key=key))
    with pytest.raises(InvalidOption, match="VLOC_TLS_CA .*junk.pem is not a PEM certificate"):
        TlsFiles.from_settings(
            Settings(tls_cert=certs / "gateway.pem", tls_key=certs / "gateway.key", tls_ca=tmp_path / "junk.pem")
        )
    assert TlsFiles.from_settings(Settings(**tls_env_paths(certs, "gateway"))) is not None


def tls_env_paths(certs, name: str) -> dict:
    return {"tls_cert": certs / f"{name}.pem", "tls_key": certs / f"{name}.key", "tls_ca": certs / "ca.pem"}


@pytest.mark.parametrize("services", ["gateway,ca", "../evil", "", " , ", "bad host"])
def test_certificate_names_that_would_overwrite_the_ca_or_leave_the_folder_are_refused(services, tmp_path, capsys):
    """'ca' replaced the CA with a leaf certificate, '../evil' wrote outside DIR, '' wrote a CA
    for no service."""
    from index_builder.cli import main

    assert main(["certs", str(tmp_path / "certs"), "--services", services]) == 2
    assert capsys.readouterr().err.startswith(f"error: --services {services!r}: give one or more names")
    assert not (tmp_path / "certs").exists() and not (tmp_path / "evil.pem").exists()


@pytest.mark.parametrize(
    "args, says",
    [
        (["--services", "gateway,index,gateway"], "--services names 'gateway' more than once"),
        (["--hosts", "vloc.example.org,bad host"], "'bad host' is neither an IP address nor a DNS name"),
        (["--hosts", "trail-.example.org"], "'trail-.example.org' is neither an IP address nor a DNS name"),
        (["--hosts", "10.0.0.700"], "'10.0.0.700' is neither an IP address nor a DNS name"),
    ],
)
def test_duplicate_services_and_hosts_that_are_no_host_name_are_refused(args, says, tmp_path, capsys):
    """A second 'gateway' overwrote the first's files; 'bad host' was written into every
    certificate as a DNS name no client can match."""
    from index_builder.cli import main

    assert main(["certs", str(tmp_path / "certs"), *args]) == 2
    assert says in capsys.readouterr().err
    assert not (tmp_path / "certs").exists()


def test_extra_hosts_are_names_and_addresses_a_client_can_check(tmp_path):
    """An IP address goes in as an IP address: a TLS client checks an address against those only."""
    import ipaddress

    from cryptography import x509

    from index_builder.cli import main

    hosts = "vloc.example.org.,*.lan,10.0.0.7,localhost,127.0.0.1"  # the defaults again: each name once
    assert main(["certs", str(tmp_path), "--services", "gateway", "--hosts", hosts]) == 0
    cert = x509.load_pem_x509_certificate((tmp_path / "gateway.pem").read_bytes())
    names = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert names.get_values_for_type(x509.DNSName) == ["gateway", "localhost", "vloc.example.org", "*.lan"]
    addresses = [ipaddress.ip_address(a) for a in ("127.0.0.1", "10.0.0.7")]
    assert names.get_values_for_type(x509.IPAddress) == addresses


def test_an_existing_ca_is_kept_or_refused_never_replaced_silently(tmp_path, capsys):
    from index_builder.cli import main

    folder = tmp_path / "certs"
    assert main(["certs", str(folder), "--services", "gateway"]) == 0
    ca = (folder / "ca.pem").read_bytes()
    assert main(["certs", str(folder), "--services", "gateway"]) == 2
    assert f"{folder} already holds a CA (ca.pem): --keep keeps it" in capsys.readouterr().err
    assert main(["certs", str(folder), "--keep"]) == 0 and (folder / "ca.pem").read_bytes() == ca
    (tmp_path / "file").write_text("")
    assert main(["certs", str(tmp_path / "file")]) == 2
    assert "is a file: name a folder" in capsys.readouterr().err

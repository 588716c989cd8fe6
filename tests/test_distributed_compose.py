"""docker-compose.yml can be checked without a Docker engine: it parses, every vloc service runs
a command the CLI accepts, addresses, ports, health checks and volumes agree with each other."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from index_builder.cli import build_parser
from index_builder.cli.serve import STAGE_PORTS

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def compose() -> dict:
    return yaml.safe_load((REPO / "docker-compose.yml").read_text())


def vloc_services(compose) -> dict:
    return {name: s for name, s in compose["services"].items() if s["command"][0] == "vloc"}


def option(command: list[str], flag: str) -> str:
    return command[command.index(flag) + 1]


def test_every_role_runs_and_every_command_parses(compose):
    services = vloc_services(compose)
    assert set(services) == {"gateway", *STAGE_PORTS, "worker", "certs"}
    parser = build_parser()
    for name, service in services.items():
        parser.parse_args(service["command"][1:])  # exits (fails the test) on an unknown option
        healthcheck = service.get("healthcheck", {}).get("test", [])
        if healthcheck:
            assert healthcheck[:3] == ["CMD", "vloc", "probe"], name
    for subcommand in sorted({s["command"][1] for s in services.values()} | {"probe"}):
        out = subprocess.run(
            [sys.executable, "-m", "index_builder.cli", subcommand, "--help"],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert out.returncode == 0, out.stderr


def test_addresses_ports_and_health_checks_agree(compose):
    services = vloc_services(compose)
    gateway = services["gateway"]["command"]
    for stage in STAGE_PORTS:
        command = services[stage]["command"]
        assert command[:3] == ["vloc", "serve", stage]
        port = option(command, "--port")
        assert option(gateway, f"--{stage}") == f"{stage}:{port}", "the gateway calls the stage where it listens"
        assert services[stage]["healthcheck"]["test"][-1] == f"127.0.0.1:{port}"
    assert services["gateway"]["healthcheck"]["test"][-1] == f"https://127.0.0.1:{option(gateway, '--port')}/readyz"
    published = {p.split(":")[1] for p in services["gateway"]["ports"]}
    assert published == {option(gateway, "--port"), option(gateway, "--grpc-port")}
    metrics_ports = [option(services[s]["command"], "--metrics-port") for s in STAGE_PORTS]
    assert len(set(metrics_ports)) == len(metrics_ports)
    waited_for = services["gateway"]["depends_on"]
    assert waited_for["descriptor"]["condition"] == waited_for["index"]["condition"] == "service_healthy"


def test_shared_maps_volume_and_redis(compose):
    services = vloc_services(compose)
    services.pop("certs")  # the one-shot that makes the certificates needs neither maps nor Redis
    assert "maps" in compose["volumes"]
    for name, service in services.items():
        env = service["environment"]
        mounts = {v.split(":")[1]: v.split(":")[0] for v in service["volumes"]}
        assert mounts.get(env["VLOC_MAPS_DIR"]) == "maps", f"{name} must see the shared maps volume at VLOC_MAPS_DIR"
        assert env["VLOC_REDIS_URL"].startswith("redis://redis:"), name
        assert service["depends_on"]["redis"]["condition"] == "service_healthy", name
        assert service["deploy"]["resources"]["limits"]["memory"], name
        assert (REPO / service["build"]["context"] / service["build"]["dockerfile"]).is_file()
    assert compose["services"]["redis"]["healthcheck"]["test"] == ["CMD", "redis-cli", "ping"]


def test_dockerfile_installs_cpu_torch_and_mesa():
    text = (REPO / "docker" / "Dockerfile").read_text()
    assert "download.pytorch.org/whl/cpu" in text and "torch==2.13.0" in text
    assert all(pkg in text for pkg in ("libegl1", "libgl1-mesa-dri", "libegl-mesa0"))


def test_mutual_tls_between_the_gateway_and_the_stages(compose):
    """Each long-running service presents its own certificate (made by the one-shot certs service,
    named as the host the others reach it by) and trusts the deployment's CA; the gateway's
    REST health check speaks https."""
    from index_builder.certs import DEFAULT_SERVICES

    services = vloc_services(compose)
    certs = services.pop("certs")
    assert certs["command"][:3] == ["vloc", "certs", "/certs"] and "--keep" in certs["command"]
    assert "certs:/certs" in certs["volumes"]
    for name, service in services.items():
        env = service["environment"]
        assert name in DEFAULT_SERVICES, f"vloc certs makes no certificate for {name}"
        assert env["VLOC_TLS_CERT"] == f"/certs/{name}.pem" and env["VLOC_TLS_KEY"] == f"/certs/{name}.key", name
        assert env["VLOC_TLS_CA"] == "/certs/ca.pem", name
        assert "certs:/certs:ro" in service["volumes"], name
        assert service["depends_on"]["certs"]["condition"] == "service_completed_successfully", name
    assert services["gateway"]["healthcheck"]["test"][-1].startswith("https://")

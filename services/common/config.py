"""Typed configuration. Every field can be set with an environment variable ``VLOC_<FIELD>``
(for example ``VLOC_MAPS_DIR=/data/maps``) or a ``.env`` file; CLI flags override both."""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path
from typing import Literal, get_args

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

# what runs a network: OpenVINO (fastest on the CPU, docs/speed.md) or PyTorch eager (the reference)
Runtime = Literal["openvino", "torch"]
RUNTIMES: tuple[str, ...] = get_args(Runtime)


LogLevel = Literal["DEBUG", "INFO", "WARNING", "ERROR"]
LOG_LEVELS: tuple[str, ...] = get_args(LogLevel)


PORTS = {"ge": 1, "le": 65535}  # a TCP port a server can listen on (0 is "any", never meant here)


def is_port(text: str) -> bool:
    """``text`` is a port number within :data:`PORTS`."""
    return text.isdigit() and PORTS["ge"] <= int(text) <= PORTS["le"]


def check_address(text: str) -> str:
    """``HOST:PORT`` a gRPC channel can dial (``[::1]:50061`` for IPv6). A bare host, a URL or a
    port out of range was dialled and failed every call with UNAVAILABLE (99999 wrapped round
    to 34463): a ValueError saying so instead."""
    host, sep, port = text.rpartition(":")
    if not sep or not host or "/" in host.removeprefix("dns:///") or not is_port(port):
        raise ValueError(f"{text!r} is not HOST:PORT with a port 1-65535 (for example 127.0.0.1:50061)")
    return text


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="VLOC_", env_file=".env", extra="ignore")

    maps_dir: Path = Field(Path("maps"), description="directory holding one sub-directory per map")
    default_map: str | None = Field(None, description="map used when a request names none")
    host: str = "127.0.0.1"
    port: int = Field(8000, **PORTS, description="gateway: REST port")
    max_upload_bytes: int = Field(20 * 1024 * 1024, ge=1, description="largest accepted upload")
    max_image_pixels: int = Field(40_000_000, ge=1, description="largest decoded image (width x height)")
    default_budget_ms: int = Field(10_000, ge=1, description="time budget of a request that sets none")
    torch_threads: int | None = Field(None, description="threads for PyTorch; None keeps its default")
    runtime: Runtime = Field(
        "openvino",
        description="what runs the global descriptor network and MCLoc's dense features: OpenVINO (the "
        "fastest on the CPU, docs/speed.md) or PyTorch eager (the reference; the one for VLOC_DEVICE=cuda)",
    )
    device: str = Field(
        "cpu",
        pattern=r"^(cpu|cuda(:[0-9]+)?)$",
        description="where the PyTorch networks run: cpu, cuda or cuda:N (a CUDA build of torch is needed); "
        "with cuda the pose renderer refuses a software OpenGL (docs/pose.md)",
    )
    batch_window_ms: float = Field(
        2.0,
        ge=0,
        le=100,
        description="the descriptor stage gathers concurrent requests this long into one forward "
        "(a request that finds no other in flight does not wait)",
    )
    max_batch: int = Field(8, ge=1, le=64, description="most images in one gathered descriptor forward")
    verify_checksums: bool = Field(True, description="verify every file checksum when a map is loaded")
    log_level: LogLevel = Field("INFO", description="the least severe log lines written")
    log_json: bool = Field(False, description="one JSON object per log line (for log shippers)")

    @field_validator("log_level", mode="before")
    @classmethod
    def _level_in_capitals(cls, value):
        return value.upper() if isinstance(value, str) else value

    # distributed deployment (docs/distributed.md); none of these is needed embedded
    grpc_host: str = Field("127.0.0.1", description="interface gRPC servers listen on (0.0.0.0 in containers)")
    grpc_port: int | None = Field(None, **PORTS, description="gateway: public gRPC API port; stage service: its port")
    metrics_port: int | None = Field(None, **PORTS, description="stage service: Prometheus metrics port")
    grpc_workers: int = Field(8, ge=1, description="threads answering gRPC calls per server")
    sequence_idle_s: float = Field(
        30.0, gt=0, description="a sequence stream or session that sends no frame this long is closed"
    )
    max_sequence_frames: int = Field(
        100_000, ge=1, le=100_000, description="frames one sequence stream or session may send"
    )
    max_sequence_streams: int = Field(
        32,
        ge=1,
        le=10_000,
        description="public gRPC sequence streams open at once (each holds a server thread while it is open); "
        "beyond it RESOURCE_EXHAUSTED",
    )
    max_sequence_sessions: int = Field(
        256,
        ge=1,
        le=100_000,
        description="REST sequence sessions kept at once (each holds its track's belief, 56 bytes per map "
        "image); beyond it 429 until one is forgotten",
    )
    grace_s: float = Field(10.0, ge=0, description="on SIGTERM, how long calls in flight may take to finish")
    # TLS (services/common/tls.py; `vloc certs DIR` makes a CA and per-service certificates)
    tls_cert: Path | None = Field(None, description="PEM certificate served on REST and gRPC (TLS on when set)")
    tls_key: Path | None = Field(None, description="PEM private key of tls_cert")
    tls_ca: Path | None = Field(
        None,
        description="PEM CA: stage services require client certificates signed by it "
        "(mutual TLS) and the gateway verifies the stages against it",
    )
    descriptor_addr: str | None = Field(None, description="host:port of the descriptor service (distributed gateway)")
    index_addr: str | None = Field(None, description="host:port of the index service")
    rerank_addr: str | None = Field(None, description="host:port of the re-rank service (optional)")
    pose_addr: str | None = Field(None, description="host:port of the pose service (optional)")

    @field_validator("descriptor_addr", "index_addr", "rerank_addr", "pose_addr")
    @classmethod
    def _dialable(cls, value: str | None) -> str | None:
        return check_address(value) if value else value

    stage_cooldown_s: float = Field(2.0, gt=0, description="after a stage fails, fail fast this long before probing it")
    redis_url: str | None = Field(None, description="Redis for the shared cache, build jobs and map notifications")
    cache_ttl_s: int = Field(300, ge=0, description="lifetime of cached descriptors and answers; 0 disables the cache")

    # back-pressure and health (services/common/admission.py, services/common/readiness.py)
    max_in_flight: int | None = Field(
        None,
        ge=1,
        description="concurrent localizations (gateway, REST and gRPC together) or calls (stage service) per "
        "process; beyond it 429 / RESOURCE_EXHAUSTED at once. None: twice the cores",
    )
    max_queued: int = Field(0, ge=0, description="callers that may wait for a free slot (within their deadline)")
    map_check_s: float = Field(5.0, gt=0, description="how often a server re-checks that its maps are readable")

    # public endpoints (README "Keys and limits"): API keys, per-key rate limits, CORS
    auth: Literal["off", "required"] = Field("off", description="required: data endpoints need an API key")
    keys_file: Path | None = Field(None, description="JSON file of API keys (`vloc keys create`); re-read on change")
    cors_origins: str = Field("", description="comma-separated origins allowed by CORS; empty: no CORS headers")


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    return Settings()

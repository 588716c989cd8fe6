"""Typed configuration. Every field can be set with an environment variable ``VLOC_<FIELD>``
(for example ``VLOC_MAPS_DIR=/data/maps``) or a ``.env`` file; CLI flags override both."""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="VLOC_", env_file=".env", extra="ignore")

    maps_dir: Path = Field(Path("maps"), description="directory holding one sub-directory per map")
    default_map: str | None = Field(None, description="map used when a request names none")
    host: str = "127.0.0.1"
    port: int = 8000
    max_upload_bytes: int = Field(20 * 1024 * 1024, description="largest accepted upload")
    max_image_pixels: int = Field(40_000_000, description="largest decoded image (width x height)")
    default_budget_ms: int = Field(10_000, ge=1, description="time budget of a request that sets none")
    torch_threads: int | None = Field(None, description="threads for PyTorch; None keeps its default")
    verify_checksums: bool = Field(True, description="verify every file checksum when a map is loaded")
    log_level: str = "INFO"
    log_json: bool = Field(False, description="one JSON object per log line (for log shippers)")


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    return Settings()

"""Shared fixtures. The real test data lives beside the project at ``../shared/data`` (it is
never copied into the repository); a missing folder fails loudly rather than skipping."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from hypothesis import settings

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("VLOC_SHARED_DATA", REPO_ROOT.parent / "shared" / "data"))

# two cores: keep PyTorch from oversubscribing them when tests run beside other work
os.environ.setdefault("OMP_NUM_THREADS", "2")

# CI runs the property tests on a fixed set of examples (`--hypothesis-profile=ci`), so a red CI
# is a regression, not an unlucky new draw; a developer's run keeps exploring new examples
settings.register_profile("ci", derandomize=True, print_blob=True)


@pytest.fixture(scope="session")
def shared_data() -> Path:
    if not SHARED_DATA.is_dir():
        pytest.fail(f"test data not found at {SHARED_DATA}; set VLOC_SHARED_DATA to the shared/data folder")
    return SHARED_DATA


@pytest.fixture(scope="session")
def maps_dir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("maps")


def _build(shared_data: Path, maps_dir: Path, dataset: str):
    from index_builder.build import BuildOptions, build_map

    return build_map(shared_data / dataset / "database", maps_dir, dataset, BuildOptions(progress=False))


@pytest.fixture(scope="session")
def corridor_map(shared_data, maps_dir):
    """The real corridor sequence built with the default model (built once per test session)."""
    return _build(shared_data, maps_dir, "corridor")


@pytest.fixture(scope="session")
def landmarks_map(shared_data, maps_dir):
    """Flickr photos of five landmarks in four UTM zones, default model."""
    return _build(shared_data, maps_dir, "landmarks")


@pytest.fixture(scope="session")
def town(tmp_path_factory):
    """The demo town generated and built exactly as `vloc demo` does (all four stages)."""
    from index_builder.demo import build_demo_map

    workdir = tmp_path_factory.mktemp("town")
    artifact, queries = build_demo_map(workdir, workdir / "maps")
    return artifact, queries


@pytest.fixture
def cpu_without_bf16(monkeypatch):
    """OpenVINO reports this CPU without native bf16 (AVX512_BF16, AMX), whatever it has."""
    import openvino as ov

    real = ov.Core.get_property

    def without_bf16(core, device, name, *args):
        value = real(core, device, name, *args)
        return [c for c in value if c != "BF16"] if name == "OPTIMIZATION_CAPABILITIES" else value

    monkeypatch.setattr(ov.Core, "get_property", without_bf16)

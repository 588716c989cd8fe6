"""Shared fixtures. The real test data lives beside the project at ``../shared/data`` (it is
never copied into the repository); a missing folder fails loudly rather than skipping."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("VLOC_SHARED_DATA", REPO_ROOT.parent / "shared" / "data"))

# two cores: keep PyTorch from oversubscribing them when tests run beside other work
os.environ.setdefault("OMP_NUM_THREADS", "2")


@pytest.fixture(scope="session")
def shared_data() -> Path:
    if not SHARED_DATA.is_dir():
        pytest.fail(f"test data not found at {SHARED_DATA}; set VLOC_SHARED_DATA to the shared/data folder")
    return SHARED_DATA

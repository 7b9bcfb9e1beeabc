"""Shared fixtures. Tests that need ../shared/data skip without it, or fail under CI's
CURATOR_REQUIRE_SHARED_DATA=1."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("CURATOR_SHARED_DATA", REPO_ROOT.parent / "shared" / "data"))


def _require(path: Path) -> Path:
    if not path.exists():
        if os.environ.get("CURATOR_REQUIRE_SHARED_DATA") == "1":
            pytest.fail(f"shared data required (CURATOR_REQUIRE_SHARED_DATA=1) but {path} is missing")
        pytest.skip(f"shared data not available at {path}")
    return path


@pytest.fixture(scope="session")
def shared_data() -> Path:
    return _require(SHARED_DATA)


@pytest.fixture(scope="session")
def eth_ucy_dir(shared_data: Path) -> Path:
    return _require(shared_data / "eth_ucy")


@pytest.fixture(scope="session")
def av2_val_dir(shared_data: Path) -> Path:
    return _require(shared_data / "argoverse2" / "motion_forecasting" / "val")

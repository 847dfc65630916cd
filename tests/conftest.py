"""Test fixtures: the real recordings in ../shared/data (FGO_SHARED_DATA)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]


def shared_data_dir() -> Path:
    return Path(os.environ.get("FGO_SHARED_DATA", REPO_ROOT.parent / "shared" / "data"))


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """Folder of the real recordings; skips (or fails under FGO_REQUIRE_SHARED_DATA=1) if absent."""
    root = shared_data_dir()
    if not (root / "berlin_potsdamer_platz").is_dir() or not (root / "walk_0827").is_dir():
        msg = f"shared data not found at {root} (set FGO_SHARED_DATA)"
        if os.environ.get("FGO_REQUIRE_SHARED_DATA") == "1":
            pytest.fail(msg)
        pytest.skip(msg)
    return root


@pytest.fixture(scope="session")
def berlin_dir(shared_data: Path) -> Path:
    return shared_data / "berlin_potsdamer_platz"


@pytest.fixture(scope="session")
def walk_dir(shared_data: Path) -> Path:
    return shared_data / "walk_0827"

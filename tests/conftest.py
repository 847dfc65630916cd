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


def run_slow_tests(config: pytest.Config) -> bool:
    """The slow tier runs with ``-m slow`` (or a marker expression naming it) or ``FGO_SLOW=1``."""
    mark = config.getoption("-m") or ""
    return os.environ.get("FGO_SLOW") == "1" or ("slow" in mark and "not slow" not in mark)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Tests marked ``slow`` (end-to-end runs of minutes, or spawning fresh interpreters that
    import torch) are skipped by the default ``pytest -q``, which must stay within ~3 min on
    two cores."""
    if run_slow_tests(config):
        return
    skip = pytest.mark.skip(reason="slow case (run with -m slow or FGO_SLOW=1)")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)


_SIMULATED: dict = {}


@pytest.fixture(scope="session")
def simulated():
    """``simulated(SimConfig(...))`` -> the simulator's result, made once per test session:
    modules that drive the same simulated scenario share it (equal configs give identical logs,
    so sharing changes no test's data). Callers must not mutate what they get."""
    from gnss_io.sim.scenario import simulate

    def get(config):
        if config not in _SIMULATED:
            _SIMULATED[config] = simulate(config)
        return _SIMULATED[config]

    return get

"""Shared fixtures. Real data is read in place from ../shared/data (never copied into the repo)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

SHARED_DATA = Path(os.environ.get("FLUOROKIN_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The real fluoroscopy folders, or a skip naming where they were looked for."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real data not found at {SHARED_DATA} (set FLUOROKIN_SHARED_DATA)")
    return SHARED_DATA


@pytest.fixture(scope="session")
def population():
    """The real bone population (right side), fetched once into assets/cache/."""
    from sessions.population import PopulationUnavailable, load_population

    try:
        return load_population()
    except PopulationUnavailable as exc:
        pytest.skip(str(exc))

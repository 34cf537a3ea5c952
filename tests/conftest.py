"""Shared fixtures. Real data lives in ../shared/data (beside the project); tests skip without it."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("CAMTELEOP_SHARED_DATA", ROOT.parent / "shared" / "data"))


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The ../shared/data folder, or skip with the reason."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real test data not found at {SHARED_DATA} (set CAMTELEOP_SHARED_DATA)")
    return SHARED_DATA


@pytest.fixture(scope="session")
def hand_photos(shared_data: Path) -> Path:
    path = shared_data / "hands" / "photos"
    if not (path / "labels.csv").is_file():
        pytest.skip(f"hand photos not found at {path}")
    return path


@pytest.fixture(scope="session")
def hand_landmark_files(shared_data: Path) -> list[Path]:
    files = sorted((shared_data / "hands" / "landmarks").glob("*.json"))
    if not files:
        pytest.skip(f"no landmark JSON files in {shared_data / 'hands' / 'landmarks'}")
    return files

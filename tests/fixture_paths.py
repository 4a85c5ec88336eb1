"""Where the real fixtures are (../shared/fixtures beside the clone); import as `fixture_paths`."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_FIXTURES = REPO_ROOT.parent / "shared" / "fixtures"
BANDAI = SHARED_FIXTURES / "bvh" / "bandai-namco"


def bandai_files(dataset: str = "dataset-2") -> list[Path]:
    return sorted((BANDAI / dataset).glob("*.bvh"))


def require_fixtures(path: Path = SHARED_FIXTURES) -> Path:
    """Skip (with the reason) when the real data is not beside this clone."""
    if not path.exists():
        pytest.skip(f"real fixtures not found at {path} (they live in ../shared, not in the repo)")
    return path


@pytest.fixture
def bandai_dataset2() -> list[Path]:
    require_fixtures(BANDAI / "dataset-2")
    return bandai_files("dataset-2")

"""Shared fixtures. Tests that need ../shared/data/real skip without it, unless BINPICK_REQUIRE_SHARED=1
(set by .ci/run), in which case a missing folder is a failure."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_REAL = REPO.parent / "shared" / "data" / "real"


@pytest.fixture
def shared_real() -> Path:
    """Path of ../shared/data/real (skip, or fail under BINPICK_REQUIRE_SHARED=1, when absent)."""
    if not SHARED_REAL.is_dir():
        if os.environ.get("BINPICK_REQUIRE_SHARED") == "1":
            pytest.fail(f"BINPICK_REQUIRE_SHARED=1 but {SHARED_REAL} is missing")
        pytest.skip("../shared/data/real not present")
    return SHARED_REAL

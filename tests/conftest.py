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


@pytest.fixture(scope="session")
def tiny_usb_dataset(tmp_path_factory) -> Path:
    """Six rendered 128 x 96 frames of 3-5 usb_packs (seed 0): a dataset folder for network tests."""
    from binpick_cli.stages import render_dataset

    out = tmp_path_factory.mktemp("tiny_usb") / "ds"
    p = render_dataset.Params(num_images=6, min_objects=3, max_objects=5, image_width_px=128, image_height_px=96,
                              camera_height_m=(0.45, 0.5), workers=1, preview_images=0)
    render_dataset.run(out, p, seed=0)
    return out


@pytest.fixture(scope="session")
def pose_usb_dataset(tmp_path_factory) -> Path:
    """Two rendered 320 x 240 frames of 3-5 usb_packs (seed 1) with depth: pose tests."""
    from binpick_cli.stages import render_dataset

    out = tmp_path_factory.mktemp("pose_usb") / "ds"
    p = render_dataset.Params(num_images=2, min_objects=3, max_objects=5, image_width_px=320, image_height_px=240,
                              camera_height_m=(0.45, 0.55), workers=1, preview_images=0)
    render_dataset.run(out, p, seed=1)
    return out

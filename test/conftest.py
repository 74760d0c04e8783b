"""Shared fixtures: where ../shared lives and whether its absence skips or fails."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get('VDNA_PR_SHARED', REPO.parent / 'shared'))


def require_shared(*parts: str) -> Path:
    """Return ``../shared/<parts>``; skip (or fail with VDNA_PR_REQUIRE_SHARED=1) if missing."""
    path = SHARED.joinpath(*parts)
    if not path.exists():
        msg = f"needs {path} (the project's ../shared data folder), which is not here"
        if os.environ.get('VDNA_PR_REQUIRE_SHARED') == '1':
            pytest.fail(msg + ' and VDNA_PR_REQUIRE_SHARED=1')
        pytest.skip(msg)
    return path


@pytest.fixture
def shared_dir() -> Path:
    """Return the ../shared folder."""
    return require_shared()


@pytest.fixture
def mobilenet_path() -> Path:
    """Return the real pretrained MobileNetV2 ONNX model."""
    return require_shared('models', 'mobilenet_v2_1.0_224.onnx')

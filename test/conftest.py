"""Shared fixtures: where ../shared lives and whether its absence skips or fails."""

from __future__ import annotations

import ctypes
import importlib.util
import os
from pathlib import Path
import shutil
import sys
from typing import Iterable

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get('VDNA_PR_SHARED', REPO.parent / 'shared'))
#: The colcon install of the interface package (scripts/setup.sh builds it).
MSGS_INSTALL = REPO / 'install' / 'vdna_pr_msgs'


def _use_msgs_install() -> None:
    """
    Make ``vdna_pr_msgs`` importable here and in the node processes tests start.

    ``source scripts/env.sh`` does this through install/setup.bash; a bare ``pytest`` run
    gets the same PYTHONPATH and LD_LIBRARY_PATH entries. This process's own dynamic loader
    read LD_LIBRARY_PATH at start-up, so the libraries that the type support loads by name
    are loaded here first (a loaded library is found by its name).
    """
    spec = importlib.util.find_spec('vdna_pr_msgs')
    # the source folder vdna_pr_msgs/ (no __init__.py) alone is a namespace package: no origin
    if (spec is not None and spec.origin is not None) or not MSGS_INSTALL.is_dir():
        return
    lib = MSGS_INSTALL / 'lib'
    site = next(lib.glob('python3*/site-packages'))
    sys.path.insert(0, str(site))
    for name, entry in (('PYTHONPATH', site), ('LD_LIBRARY_PATH', lib)):
        os.environ[name] = os.pathsep.join(filter(None, [str(entry), os.environ.get(name)]))
    for path in sorted(lib.glob('lib*.so'), key=lambda p: 'generator_c' not in p.name):
        ctypes.CDLL(str(path), mode=ctypes.RTLD_GLOBAL)


_use_msgs_install()


def require_shared(*parts: str) -> Path:
    """Return ``../shared/<parts>``; skip (or fail with VDNA_PR_REQUIRE_SHARED=1) if missing."""
    path = SHARED.joinpath(*parts)
    if not path.exists():
        msg = f"needs {path} (the project's ../shared data folder), which is not here"
        if os.environ.get('VDNA_PR_REQUIRE_SHARED') == '1':
            pytest.fail(msg + ' and VDNA_PR_REQUIRE_SHARED=1')
        pytest.skip(msg)
    return path


def skip_unless_required(msg: str) -> None:
    """
    Skip a test whose environment is missing (not ../shared: e.g. mounting a small disk).

    Under CI (``VDNA_PR_REQUIRE_SHARED=1``, as ``.ci/run`` sets, or ``CI=true``) it fails
    instead: a check that CI cannot run must not pass there silently.
    """
    required = [f'{name}={os.environ[name]}' for name, want in
                (('VDNA_PR_REQUIRE_SHARED', '1'), ('CI', 'true'))
                if os.environ.get(name, '').lower() == want]
    if required:
        pytest.fail(f'{msg}; not skipped because {" and ".join(required)}')
    pytest.skip(msg)


def copy_walk(dest: Path, walk: str, frames: Iterable[int]) -> Path:
    """Copy Gardens Point ``walk``'s ``frames`` to ``dest / walk``, renumbered from 0."""
    src = require_shared('data', 'gardens_point', walk)
    out = dest / walk
    out.mkdir()
    for n, i in enumerate(frames):
        shutil.copy(src / f'Image{i:03d}.jpg', out / f'Image{n:03d}.jpg')
    return out


@pytest.fixture
def shared_dir() -> Path:
    """Return the ../shared folder."""
    return require_shared()


@pytest.fixture
def mobilenet_path() -> Path:
    """Return the real pretrained MobileNetV2 ONNX model."""
    return require_shared('models', 'mobilenet_v2_1.0_224.onnx')

"""
Versioned, atomically written artefacts (calibrations, VDNAs, checkpoints, maps, caches).

Every artefact is one file holding a ``meta`` dict with ``kind`` and ``format_version`` plus
whatever its owner needs to check compatibility. Writes go to a temporary file in the same
folder and are renamed into place, so an interrupted write leaves the previous file or none.
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path
import tempfile
from typing import Any, Iterator

from vdna_pr_ros.errors import ArtefactFormatError, IncompatibleArtefactError


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; on success rename it over ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f'.{path.name}.', suffix='.tmp', dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        os.replace(tmp_path, path)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def save_artefact(path: str | Path, kind: str, version: int, meta: dict, tensors: dict) -> None:
    """Write ``{'meta': ..., 'tensors': ...}`` atomically with torch.save."""
    import torch  # lazy: lets torch-free modules (evaluation) use atomic_path

    payload = {'meta': {'kind': kind, 'format_version': version, **meta}, 'tensors': tensors}
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)


def load_artefact(path: str | Path, kind: str, version: int) -> tuple[dict, dict]:
    """Read an artefact written by :func:`save_artefact`, checking its kind and version."""
    path = Path(path)
    if not path.is_file():
        raise ArtefactFormatError(f'{kind} file {str(path)!r} does not exist')
    import torch

    try:
        payload = torch.load(path, map_location='cpu', weights_only=True)
    except Exception as err:  # torch raises many types for truncated/foreign files
        raise ArtefactFormatError(
            f'{str(path)!r} is not a readable {kind} file ({type(err).__name__}: {err})') from err
    if not isinstance(payload, dict) or 'meta' not in payload:
        raise ArtefactFormatError(f'{str(path)!r} is not a vdna_pr_ros artefact')
    meta = payload['meta']
    if meta.get('kind') != kind:
        raise ArtefactFormatError(
            f'{str(path)!r} holds a {meta.get("kind")!r}, expected a {kind!r}')
    if meta.get('format_version') != version:
        raise ArtefactFormatError(
            f'{str(path)!r}: {kind} format version {meta.get("format_version")!r}, this '
            f'vdna_pr_ros reads version {version}; rebuild the file with this version')
    return meta, payload.get('tensors', {})


def require_match(what: str, expected: Any, found: Any, hint: str = '') -> None:
    """Raise :class:`IncompatibleArtefactError` when two compatibility fields differ."""
    if expected != found:
        msg = f'{what} mismatch: expected {expected!r}, found {found!r}'
        raise IncompatibleArtefactError(f'{msg}. {hint}' if hint else msg)

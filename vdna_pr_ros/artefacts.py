"""
Versioned, atomically written artefacts (calibrations, VDNAs, checkpoints, maps, caches).

Every artefact is one file holding a ``meta`` dict with ``kind`` and ``format_version`` plus
whatever its owner needs to check compatibility. Writes go to a temporary file in the same
folder and are renamed into place, so an interrupted write leaves the previous file or none.
"""

from __future__ import annotations

import contextlib
import errno
import glob
import hashlib
import logging
import os
from pathlib import Path
import pickle
import re
import shutil
import tempfile
import time
from typing import Any, Iterable, Iterator

import numpy as np

from vdna_pr_ros.errors import (
    ArtefactFormatError, IncompatibleArtefactError, OutputError, VdnaPrError)
from vdna_pr_ros.memory.spill import ReleasingWriter
from vdna_pr_ros.safe_load import load_error_text, one_line

LOG = logging.getLogger(__name__)


#: Temporary files of a writer are ``.<name>.<pid>.<random>.tmp`` beside the target.
_TMP = re.compile(r'^\.(?P<name>.+)\.(?P<pid>\d+)\.[^.]+\.tmp$')
#: Temporaries in the older ``.<name>.<random>.tmp`` form (no pid) older than this are stale (s).
LEGACY_TMP_AGE_S = 3600.0


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    return True


def clean_stale_temporaries(path: str | Path) -> list[Path]:
    """
    Remove temporary files that killed writers of ``path`` left behind; return them.

    A temporary is stale when the process named in it is gone (or, for the older form without
    a pid, when it is over an hour old), so a concurrent writer's file is never touched.
    """
    path = Path(path)
    removed = []
    try:
        candidates = list(path.parent.glob(f'.{glob.escape(path.name)}.*.tmp'))
    except OSError:
        return removed
    for tmp in candidates:
        match = _TMP.match(tmp.name)
        try:
            if match and match['name'] == path.name:
                stale = not _pid_alive(int(match['pid']))
            else:
                stale = time.time() - tmp.stat().st_mtime > LEGACY_TMP_AGE_S
            if stale:
                tmp.unlink()
                removed.append(tmp)
        except OSError:
            continue  # gone already, or not ours to remove
    if removed:
        LOG.info('removed %d stale temporary file(s) of %s', len(removed), path)
    return removed


def check_output_path(path: str | Path, what: str = 'output', *, folder: bool = False) -> Path:
    """
    Fail now, before any expensive work, when ``path`` cannot be written.

    Checks that the target is not a folder (or, with ``folder``, not a file), that its parent
    folder exists or can be created, and that a file can be created there (a real probe, so
    read-only mounts and full disks count, whoever runs it). Raises :class:`OutputError`.
    """
    path = Path(path)
    where = path if folder else path.parent
    if folder and path.exists() and not path.is_dir():
        raise OutputError(f'{what} {str(path)!r} is a file; expected a folder (or a new name)')
    if not folder and path.is_dir():
        raise OutputError(f'{what} {str(path)!r} is a folder; expected a file name')
    try:
        where.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=f'.{path.name}.{os.getpid()}.', suffix='.tmp',
                                     dir=where)
        os.close(fd)
        os.unlink(probe)
    except OSError as err:
        raise OutputError(f'cannot write {what} {str(path)!r}: {err.strerror or err} '
                          f'(folder {str(where)!r})') from err
    return path


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """
    Yield a temporary path next to ``path``; on success rename it over ``path``.

    Whatever goes wrong (a full disk, a writer's own RuntimeError, Ctrl-C), the temporary is
    removed and the previous file stays as it was; failures other than the package's own
    errors and interrupts are raised as one :class:`OutputError` naming the path.
    """
    path = Path(path)
    if path.is_dir():
        raise OutputError(f'cannot write {str(path)!r}: it is a folder; expected a file name')
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        clean_stale_temporaries(path)
        fd, tmp = tempfile.mkstemp(prefix=f'.{path.name}.{os.getpid()}.', suffix='.tmp',
                                   dir=path.parent)
        os.close(fd)
    except OSError as err:
        raise OutputError(f'cannot write {str(path)!r}: {err.strerror or err}') from err
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        _fsync(tmp_path)  # a full disk shows up here, before the old file is replaced
        os.replace(tmp_path, path)
    except VdnaPrError:
        raise
    except Exception as err:  # torch raises RuntimeError on a full disk, OSError elsewhere
        raise OutputError(f'cannot write {str(path)!r} ({_write_failure(path, err)}); the '
                          'previous file, if any, is unchanged') from err
    finally:
        with contextlib.suppress(OSError):
            tmp_path.unlink()


#: Bytes free below which a failed write is put down to a full disk (torch's own message on
#: ENOSPC is "unexpected pos 254336 vs 254288", which names no cause).
FULL_DISK_BYTES = 1 << 20


def _write_failure(path: Path, err: BaseException) -> str:
    """Say why a write failed, naming a full disk (or quota) as such."""
    text = f'{type(err).__name__}: {one_line(str(err))}'
    if isinstance(err, OSError) and err.errno in (errno.ENOSPC, errno.EDQUOT):
        return f'no space left on the device of {str(path.parent)!r}: {err.strerror}'
    try:
        free = shutil.disk_usage(path.parent).free  # the temporary still holds its bytes
    except OSError:
        return text
    if free < FULL_DISK_BYTES:
        return f'no space left on the device of {str(path.parent)!r} ({free} bytes free; {text})'
    return text


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def save_artefact(path: str | Path, kind: str, version: int, meta: dict, tensors: dict,
                  pages: Any = None) -> None:
    """
    Write ``{'meta': ..., 'tensors': ...}`` atomically with torch.save.

    ``pages`` (a :class:`vdna_pr_ros.memory.spill.MappedPages`): tensors lying in those
    memory maps have their pages dropped as they are written (spilled map descriptors).
    """
    import torch  # lazy: lets torch-free modules (evaluation) use atomic_path

    payload = {'meta': {'kind': kind, 'format_version': version, **meta}, 'tensors': tensors}
    with atomic_path(path) as tmp:
        if pages is None:
            torch.save(payload, tmp)
        else:
            with open(tmp, 'wb') as file:
                torch.save(payload, ReleasingWriter(file, pages))


def load_artefact(path: str | Path, kind: str, version: int,
                  older: Iterable[int] = ()) -> tuple[dict, dict]:
    """
    Read an artefact written by :func:`save_artefact`, checking its kind and version.

    ``older`` lists earlier format versions the caller still reads (it checks
    ``meta['format_version']`` itself).
    """
    path = Path(path)
    if not path.is_file():
        raise ArtefactFormatError(f'{kind} file {str(path)!r} does not exist')
    import torch

    try:
        payload = torch.load(path, map_location='cpu', weights_only=True)
    except pickle.UnpicklingError as err:  # a name outside tensors and plain values
        raise ArtefactFormatError(
            f'{str(path)!r} is not a readable {kind} file: {load_error_text(err)}') from None
    except Exception as err:  # torch raises many types for truncated/foreign files
        raise ArtefactFormatError(
            f'{str(path)!r} is not a readable {kind} file ({load_error_text(err)})') from err
    if not isinstance(payload, dict) or 'meta' not in payload:
        raise ArtefactFormatError(f'{str(path)!r} is not a vdna_pr_ros artefact')
    meta = payload['meta']
    if meta.get('kind') != kind:
        raise ArtefactFormatError(
            f'{str(path)!r} holds a {meta.get("kind")!r}, expected a {kind!r}')
    if meta.get('format_version') != version and meta.get('format_version') not in older:
        raise ArtefactFormatError(
            f'{str(path)!r}: {kind} format version {meta.get("format_version")!r}, this '
            f'vdna_pr_ros reads version {version}; rebuild the file with this version')
    return meta, payload.get('tensors', {})


def tensors_checksum(tensors: dict, pages: Any = None) -> str:
    """
    SHA-256 over every tensor's name, dtype, shape and bytes, in name order.

    Generic over whatever arrays a file holds, so optional arrays that other writers add are
    covered as well (torch tensors or numpy arrays). ``pages`` (MappedPages): memory-mapped
    tensors are dropped from memory once hashed.
    """
    digest = hashlib.sha256()
    for name in sorted(tensors):
        value = tensors[name]
        arr = value.numpy() if hasattr(value, 'numpy') else value
        arr = np.ascontiguousarray(arr)
        digest.update(f'{name}|{arr.dtype.str}|{arr.shape}|'.encode())
        digest.update(memoryview(arr.reshape(-1).view(np.uint8)))
        if pages is not None:
            pages.release_array(arr)
    return digest.hexdigest()


def require_match(what: str, expected: Any, found: Any, hint: str = '') -> None:
    """Raise :class:`IncompatibleArtefactError` when two compatibility fields differ."""
    if expected != found:
        msg = f'{what} mismatch: expected {expected!r}, found {found!r}'
        raise IncompatibleArtefactError(f'{msg}. {hint}' if hint else msg)

"""
What a map holds per entry: the records given and returned, and the growing per-entry arrays.

:class:`EntryMeta` describes one window when it is added, :class:`MapEntry` is one stored
entry read back; :class:`GrowingRows` holds one per-entry array of a
:class:`~vdna_pr_ros.maps.map_db.MapDatabase` (descriptors, stamps, poses, ids), and the
functions below check what :meth:`~vdna_pr_ros.maps.map_db.MapDatabase.extend` is given.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from vdna_pr_ros.errors import ConfigError, IncompatibleArtefactError

#: Optional per-entry labels (robot and session), stored like sources and topics.
LABELS = ('robot', 'session')


@dataclass(frozen=True)
class EntryMeta:
    """Metadata of one window given to :meth:`MapDatabase.append`."""

    #: Stamps of the window's ``seq_len`` frames, nanoseconds.
    stamps_ns: Sequence[int]
    #: Bag path, image folder, or any name of where the frames came from.
    source: str = ''
    #: Image topic ('' for image folders).
    topic: str = ''
    #: Per-frame names (file names, or e.g. ``frame_id``); empty: unknown.
    frame_names: Sequence[str] = ()
    #: Per-frame index within the source; empty: unknown (-1).
    frame_indices: Sequence[int] = ()
    #: ``(x, y, z)`` in metres, map frame; ``None``: unknown.
    position: Sequence[float] | None = None
    #: Quaternion ``(x, y, z, w)``; ``None`` with a position means identity.
    orientation: Sequence[float] | None = None
    #: Robot that recorded the window ('' = unknown).
    robot: str = ''
    #: Mapping session (e.g. a drive or a bag) the window belongs to ('' = unknown).
    session: str = ''


@dataclass(frozen=True)
class MapEntry:
    """One stored entry, as returned by :meth:`MapDatabase.entry`."""

    index: int
    stamps_ns: tuple[int, ...]
    source: str
    topic: str
    frame_names: tuple[str, ...]
    frame_indices: tuple[int, ...]
    #: ``(x, y, z)`` or ``None`` when unknown.
    position: tuple[float, float, float] | None
    #: ``(qx, qy, qz, qw)`` or ``None`` when unknown.
    orientation: tuple[float, float, float, float] | None
    robot: str = ''
    session: str = ''


def plain_config(value: Any, where: str = 'descriptor_config') -> Any:
    """Return ``value`` made of str/int/float/bool/None/list/dict only (tuples become lists)."""
    if value is None or isinstance(value, (str, bool, int, float)):
        return value
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, (list, tuple)):
        return [plain_config(v, f'{where}[{i}]') for i, v in enumerate(value)]
    if isinstance(value, dict):
        bad = [k for k in value if not isinstance(k, str)]
        if bad:
            raise ConfigError(f'{where}: keys must be strings, got {bad!r}')
        return {k: plain_config(v, f'{where}.{k}') for k, v in value.items()}
    raise ConfigError(
        f'{where}: {value!r} ({type(value).__name__}) cannot be stored in a map file; use '
        f'str, int, float, bool, None, lists or dicts (e.g. str(path), a hash string)')


class GrowingRows:
    """A growable array of rows with amortised O(1) appends (capacity grows 1.5x)."""

    def __init__(self, initial: np.ndarray) -> None:
        """Start from ``initial`` (its rows are the first entries)."""
        self._buf = initial
        self._n = initial.shape[0]

    def extend(self, rows: np.ndarray, adopt: bool = False) -> None:
        """Append ``rows``; ``adopt``: an empty array takes ``rows`` as its buffer."""
        if adopt and self._n == 0:  # take the caller's array as the buffer: no copy
            self._buf, self._n = rows, rows.shape[0]
            return
        need = self._n + rows.shape[0]
        if need > self._buf.shape[0]:
            cap = max(need, int(self._buf.shape[0] * 1.5) + 16)
            grown = np.empty((cap,) + self._buf.shape[1:], self._buf.dtype)
            grown[:self._n] = self._buf[:self._n]
            self._buf = grown
        self._buf[self._n:need] = rows
        self._n = need

    @property
    def view(self) -> np.ndarray:
        """Return the filled rows (a view, no copy)."""
        return self._buf[:self._n]


def per_entry(value: str | Sequence[str], n: int, what: str) -> list[str]:
    """Return one string per entry: ``value`` repeated, or its ``n`` items."""
    if isinstance(value, str):
        return [value] * n
    values = [str(v) for v in value]
    if len(values) != n:
        raise IncompatibleArtefactError(f'{what}: got {len(values)} values for {n} entries')
    return values


def window_array(value: Any, n: int, seq_len: int, dtype: Any, what: str) -> np.ndarray:
    """Return ``value`` as an (n, seq_len) array of ``dtype`` (one row per window)."""
    try:
        arr = np.asarray(value, dtype=dtype)
    except (TypeError, ValueError) as err:
        raise IncompatibleArtefactError(f'map {what}: cannot read {value!r} ({err})') from err
    if arr.shape != (n, seq_len):
        raise IncompatibleArtefactError(
            f'map {what}: expected shape ({n}, {seq_len}) (entries, frames per '
            f'window), got {arr.shape!r}')
    return arr


def pose_array(poses: Any, n: int) -> np.ndarray:
    """Return (n, 7) float64 poses, rows of NaN where unknown (all of them for None)."""
    if poses is None:
        return np.full((n, 7), np.nan)
    arr = np.asarray(poses, dtype=np.float64)
    if arr.shape != (n, 7):
        raise IncompatibleArtefactError(
            f'map poses: expected shape ({n}, 7) (x y z qx qy qz qw), got {arr.shape!r}')
    nan = np.isnan(arr)
    if np.any(nan.any(axis=1) != nan.all(axis=1)) or np.isinf(arr).any():
        raise IncompatibleArtefactError(
            'map poses: each row must be all finite (known pose) or all NaN (unknown)')
    return arr


def name_codes(values: list[str], names: list[str]) -> np.ndarray:
    """Map strings to indices into ``names``, appending unseen ones."""
    uniq, inverse = np.unique(np.asarray(values, dtype=object).astype(str),
                              return_inverse=True)
    lookup = {name: i for i, name in enumerate(names)}
    for name in uniq:
        if name not in lookup:
            lookup[name] = len(names)
            names.append(str(name))
    table = np.array([lookup[name] for name in uniq], np.int32)
    return table[inverse.reshape(-1)] if len(values) else np.zeros(0, np.int32)


def readonly(arr: np.ndarray) -> np.ndarray:
    """Return a read-only view of ``arr``."""
    view = arr.view()
    view.flags.writeable = False
    return view

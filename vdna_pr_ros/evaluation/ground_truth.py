"""
Place-recognition ground truth: for each query, the map indices that show the same place.

Format: :class:`GroundTruth` holds the positives in compressed sparse row (CSR) form:
``indices[indptr[q]:indptr[q + 1]]`` are the positive map indices of query ``q`` (int64,
sorted ascending, unique), ``num_map`` the number of map entries they index into.
``gt[q]`` returns that slice, ``len(gt)`` the number of queries. A query may have no
positive; such queries are counted (:attr:`GroundTruth.num_without_positive`) and left out
of the "with positive" recall denominator.

Builders: :func:`gt_from_frame_tolerance`, :func:`gt_from_positions`,
:func:`gt_from_vprbench_npy` and :func:`gt_from_csv`. Each raises
:class:`~vdna_pr_ros.errors.DatasetError` on ground truth that does not cover the queries
or has no positive at all.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
import logging
from pathlib import Path
from typing import Sequence
import warnings

import numpy as np

from vdna_pr_ros.errors import DatasetError
from vdna_pr_ros.safe_load import load_error_text, load_npy, RefusedPickle

LOG = logging.getLogger(__name__)

#: Matrix elements per chunk of the query x map distance matrix in :func:`gt_from_positions`.
POSITION_CHUNK_ELEMENTS = 1 << 22


def _ranges(starts: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Concatenate ``arange(s, s + c)`` for each (start, count) pair, vectorised."""
    counts = np.asarray(counts, dtype=np.int64)
    offsets = np.repeat(np.asarray(starts, dtype=np.int64)
                        - np.concatenate([[0], np.cumsum(counts)[:-1]]), counts)
    return offsets + np.arange(int(counts.sum()), dtype=np.int64)


@dataclass(frozen=True)
class GroundTruth:
    """Positive map indices per query, in CSR form (see the module docstring)."""

    indptr: np.ndarray
    indices: np.ndarray
    num_map: int
    source: str = ''

    def __post_init__(self) -> None:
        """Check the CSR arrays and normalise their dtype."""
        indptr = np.asarray(self.indptr, dtype=np.int64).reshape(-1)
        indices = np.asarray(self.indices, dtype=np.int64).reshape(-1)
        where = f' ({self.source})' if self.source else ''
        if indptr.size == 0 or indptr[0] != 0 or np.any(np.diff(indptr) < 0):
            raise DatasetError(f'ground truth{where}: indptr must start at 0 and not decrease')
        if indptr[-1] != indices.size:
            raise DatasetError(
                f'ground truth{where}: indptr ends at {int(indptr[-1])} but there are '
                f'{indices.size} positives')
        if self.num_map < 0:
            raise DatasetError(f'ground truth{where}: num_map {self.num_map!r} is negative')
        if indices.size and (indices.min() < 0 or indices.max() >= self.num_map):
            bad = indices[(indices < 0) | (indices >= self.num_map)][0]
            raise DatasetError(
                f'ground truth{where} names map index {int(bad)!r}, but the map has '
                f'{self.num_map} entries (valid: 0..{self.num_map - 1})')
        object.__setattr__(self, 'indptr', indptr)
        object.__setattr__(self, 'indices', indices)

    @classmethod
    def from_pairs(cls, query_idx: np.ndarray, map_idx: np.ndarray, num_queries: int,
                   num_map: int, source: str = '') -> 'GroundTruth':
        """Build from (query, map) index pairs; duplicates are merged, order is free."""
        q = np.asarray(query_idx, dtype=np.int64).reshape(-1)
        m = np.asarray(map_idx, dtype=np.int64).reshape(-1)
        where = f' ({source})' if source else ''
        if q.size != m.size:
            raise DatasetError(f'ground truth{where}: {q.size} query indices but '
                               f'{m.size} map indices')
        if q.size and (q.min() < 0 or q.max() >= num_queries):
            bad = q[(q < 0) | (q >= num_queries)][0]
            raise DatasetError(
                f'ground truth{where} names query index {int(bad)!r}, but there are '
                f'{num_queries} queries (valid: 0..{num_queries - 1})')
        if m.size and (m.min() < 0 or m.max() >= num_map):
            bad = m[(m < 0) | (m >= num_map)][0]
            raise DatasetError(
                f'ground truth{where} names map index {int(bad)!r}, but the map has '
                f'{num_map} entries (valid: 0..{num_map - 1})')
        keys = np.unique(q * max(num_map, 1) + m)
        rows = keys // max(num_map, 1)
        indptr = np.zeros(num_queries + 1, dtype=np.int64)
        np.cumsum(np.bincount(rows, minlength=num_queries), out=indptr[1:])
        return cls(indptr, keys % max(num_map, 1), num_map, source)

    @classmethod
    def from_lists(cls, positives: Sequence[Sequence[int]], num_map: int,
                   source: str = '') -> 'GroundTruth':
        """Build from one sequence of positive map indices per query."""
        arrays = [np.asarray(p, dtype=np.int64).reshape(-1) for p in positives]
        counts = np.array([a.size for a in arrays], dtype=np.int64)
        rows = np.repeat(np.arange(len(arrays), dtype=np.int64), counts)
        flat = np.concatenate(arrays) if arrays else np.zeros(0, dtype=np.int64)
        return cls.from_pairs(rows, flat, len(arrays), num_map, source)

    @property
    def num_queries(self) -> int:
        """Return the number of queries."""
        return int(self.indptr.size - 1)

    def __len__(self) -> int:
        """Return the number of queries."""
        return self.num_queries

    def __getitem__(self, query: int) -> np.ndarray:
        """Return the sorted positive map indices of one query."""
        if not -self.num_queries <= query < self.num_queries:
            raise IndexError(f'query {query!r} out of range for {self.num_queries} queries')
        query %= self.num_queries
        return self.indices[self.indptr[query]:self.indptr[query + 1]]

    @property
    def counts(self) -> np.ndarray:
        """Return the number of positives per query, shape (num_queries,)."""
        return np.diff(self.indptr)

    @property
    def has_positive(self) -> np.ndarray:
        """Whether each query has at least one positive, shape (num_queries,)."""
        return self.counts > 0

    @property
    def num_with_positive(self) -> int:
        """Return the number of queries with at least one positive."""
        return int(np.count_nonzero(self.has_positive))

    @property
    def num_without_positive(self) -> int:
        """Return the number of queries without any positive."""
        return self.num_queries - self.num_with_positive

    def as_lists(self) -> list[np.ndarray]:
        """Return one int64 array of positive map indices per query."""
        return np.split(self.indices, self.indptr[1:-1])

    def pairs(self) -> tuple[np.ndarray, np.ndarray]:
        """Return the (query index, map index) arrays of every positive pair."""
        rows = np.repeat(np.arange(self.num_queries, dtype=np.int64), self.counts)
        return rows, self.indices.copy()

    def contains(self, query_idx: np.ndarray, map_idx: np.ndarray) -> np.ndarray:
        """
        Return, element-wise, whether ``map_idx`` is a positive of ``query_idx``.

        The arrays broadcast against each other; map indices outside the map (such as the
        -1 padding of a search that returned fewer than k results) are never positive.
        """
        q, m = np.broadcast_arrays(np.asarray(query_idx, dtype=np.int64),
                                   np.asarray(map_idx, dtype=np.int64))
        valid = (m >= 0) & (m < self.num_map) & (q >= 0) & (q < self.num_queries)
        width = max(self.num_map, 1)
        gt_keys = np.repeat(np.arange(self.num_queries, dtype=np.int64),
                            self.counts) * width + self.indices
        keys = np.where(valid, q * width + m, -1)
        if gt_keys.size == 0:
            return np.zeros(keys.shape, dtype=bool)
        pos = np.minimum(np.searchsorted(gt_keys, keys), gt_keys.size - 1)
        return valid & (gt_keys[pos] == keys)

    def subset(self, queries: np.ndarray | None = None,
               map_entries: np.ndarray | None = None) -> 'GroundTruth':
        """
        Restrict to some queries and/or map entries, renumbering both in the given order.

        ``queries`` and ``map_entries`` are index arrays into this ground truth (e.g. the
        last frame of each query / map window); positives outside ``map_entries`` drop out.
        """
        rows_q = np.arange(self.num_queries) if queries is None else np.asarray(
            queries, dtype=np.int64).reshape(-1)
        if rows_q.size and (rows_q.min() < 0 or rows_q.max() >= self.num_queries):
            raise DatasetError(f'query subset index out of range 0..{self.num_queries - 1}')
        starts, counts = self.indptr[rows_q], self.counts[rows_q]
        flat = self.indices[_ranges(starts, counts)]
        rows = np.repeat(np.arange(rows_q.size, dtype=np.int64), counts)
        num_map = self.num_map
        if map_entries is not None:
            entries = np.asarray(map_entries, dtype=np.int64).reshape(-1)
            if entries.size and (entries.min() < 0 or entries.max() >= self.num_map):
                raise DatasetError(f'map subset index out of range 0..{self.num_map - 1}')
            lookup = np.full(self.num_map, -1, dtype=np.int64)
            lookup[entries] = np.arange(entries.size)
            flat = lookup[flat]
            rows, flat, num_map = rows[flat >= 0], flat[flat >= 0], entries.size
        return GroundTruth.from_pairs(rows, flat, rows_q.size, num_map, self.source)

    def require_covers(self, num_queries: int, num_map: int, what: str = 'dataset') -> None:
        """Raise :class:`DatasetError` unless this covers exactly these query/map counts."""
        where = f' ({self.source})' if self.source else ''
        if self.num_queries != num_queries:
            raise DatasetError(
                f'ground truth{where} has {self.num_queries} query rows but the {what} has '
                f'{num_queries} queries; the ground truth must have one row per query')
        if self.num_map != num_map:
            raise DatasetError(
                f'ground truth{where} indexes a map of {self.num_map} entries but the {what} '
                f'map has {num_map}; use the ground truth file that belongs to this map')


def _finish(gt: GroundTruth, report: bool = True) -> GroundTruth:
    """
    Reject ground truth without queries or positives; log queries without positives.

    ``report`` False skips the log line, for frame-level ground truth that is turned into
    window-level ground truth next (which then reports the counts that apply).
    """
    if gt.num_queries == 0:
        raise DatasetError(f'ground truth ({gt.source}) has no queries')
    if gt.num_with_positive == 0:
        raise DatasetError(
            f'ground truth ({gt.source}) has no positive for any of its {gt.num_queries} '
            'queries; check that map and query cover the same route, or widen the '
            'tolerance/radius')
    if gt.num_without_positive and report:
        LOG.warning('%s: %d of %d queries have no positive; they are excluded from the '
                    '"with positive" recall denominator', gt.source, gt.num_without_positive,
                    gt.num_queries)
    return gt


def _int_vector(values: np.ndarray, what: str) -> np.ndarray:
    """Return ``values`` as a 1-D int64 array or raise :class:`DatasetError`."""
    arr = np.asarray(values)
    if arr.ndim != 1 or not (arr.size == 0 or np.issubdtype(arr.dtype, np.integer)):
        raise DatasetError(f'{what} must be a 1-D array of integers, got shape '
                           f'{arr.shape!r} and dtype {str(arr.dtype)!r}')
    return arr.astype(np.int64)


def gt_from_frame_tolerance(query_frame_ids: np.ndarray, map_frame_ids: np.ndarray,
                            tolerance: int, *, report: bool = True) -> GroundTruth:
    """
    Make map entry ``m`` a positive of query ``q`` when ``|q_id - m_id| <= tolerance``.

    The ids are the underlying frame indices of the entries (for windows: the index of the
    window's last frame), so a map and queries built with other window lengths or keyframe
    steps still line up. Map ids need not be sorted.
    """
    q = _int_vector(query_frame_ids, 'query_frame_ids')
    m = _int_vector(map_frame_ids, 'map_frame_ids')
    if isinstance(tolerance, bool) or not isinstance(tolerance, (int, np.integer)) \
            or tolerance < 0:
        raise DatasetError(f'frame tolerance {tolerance!r} must be an integer >= 0')
    order = np.argsort(m, kind='stable')
    sorted_ids = m[order]
    lo = np.searchsorted(sorted_ids, q - tolerance, side='left')
    hi = np.searchsorted(sorted_ids, q + tolerance, side='right')
    counts = hi - lo
    rows = np.repeat(np.arange(q.size, dtype=np.int64), counts)
    flat = order[_ranges(lo, counts)]
    return _finish(GroundTruth.from_pairs(rows, flat, q.size, m.size,
                                          f'frame tolerance +-{int(tolerance)}'), report)


def _xy(values: np.ndarray, what: str) -> np.ndarray:
    """Return ``values`` as a finite (n, 2) float64 array or raise :class:`DatasetError`."""
    arr = np.asarray(values, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise DatasetError(f'{what} must have shape (n, 2) (easting, northing), got '
                           f'{arr.shape!r}')
    if not np.all(np.isfinite(arr)):
        raise DatasetError(f'{what} holds NaN or inf positions (first at row '
                           f'{int(np.flatnonzero(~np.isfinite(arr).all(1))[0])})')
    return arr


def _group_codes(query_groups, map_groups, nq: int, nm: int):
    """Return integer codes for the optional query/map group labels (None if absent)."""
    if query_groups is None and map_groups is None:
        return None, None
    if query_groups is None or map_groups is None:
        raise DatasetError('give both query_groups and map_groups, or neither')
    qg, mg = np.asarray(query_groups).reshape(-1), np.asarray(map_groups).reshape(-1)
    if qg.size != nq or mg.size != nm:
        raise DatasetError(f'group labels: {qg.size} for {nq} queries and {mg.size} for '
                           f'{nm} map entries; need one label per entry')
    _, codes = np.unique(np.concatenate([qg, mg]), return_inverse=True)
    return codes[:nq], codes[nq:]


def _brute_pairs(q, m, r2, qg, mg) -> tuple[np.ndarray, np.ndarray]:
    """Return (query, map) pairs within sqrt(r2), from chunks of the full distance matrix."""
    chunk = max(1, POSITION_CHUNK_ELEMENTS // max(len(m), 1))
    rows, cols = [np.zeros(0, dtype=np.int64)], [np.zeros(0, dtype=np.int64)]
    for start in range(0, len(q), chunk):
        block = q[start:start + chunk]
        dx = block[:, 0, None] - m[None, :, 0]
        dy = block[:, 1, None] - m[None, :, 1]
        near = dx * dx + dy * dy <= r2
        if qg is not None:
            near &= qg[start:start + chunk, None] == mg[None, :]
        r, c = np.nonzero(near)
        rows.append(r + start)
        cols.append(c)
    return np.concatenate(rows), np.concatenate(cols)


def _grid_pairs(q, m, radius, qg, mg) -> tuple[np.ndarray, np.ndarray] | None:
    """
    Return (query, map) pairs within ``radius`` via a grid of radius-sized cells.

    Only the 3 x 3 cells around each query are compared, in chunks of at most
    ``POSITION_CHUNK_ELEMENTS`` candidates. None when the cell keys would overflow int64.
    """
    origin = np.minimum(q.min(axis=0), m.min(axis=0))
    cq = np.floor((q - origin) / radius).astype(np.int64) + 1
    cm = np.floor((m - origin) / radius).astype(np.int64) + 1
    nx = int(max(cq[:, 0].max(), cm[:, 0].max())) + 2
    ny = int(max(cq[:, 1].max(), cm[:, 1].max())) + 2
    ng = 1 if qg is None else int(max(qg.max(), mg.max())) + 1
    if float(nx) * ny * ng >= 2.0 ** 62:
        return None
    gq = 0 if qg is None else qg.astype(np.int64)
    gm = 0 if mg is None else mg.astype(np.int64)
    kq = (gq * nx + cq[:, 0]) * ny + cq[:, 1]
    km = (gm * nx + cm[:, 0]) * ny + cm[:, 1]
    order = np.argsort(km, kind='stable')
    keys = km[order]
    near = (np.array([-1, 0, 1])[:, None] * ny + np.array([-1, 0, 1])[None, :]).ravel()
    cells = kq[:, None] + near[None, :]
    lo = np.searchsorted(keys, cells, side='left')
    counts = np.searchsorted(keys, cells, side='right') - lo
    per_query = np.cumsum(counts.sum(axis=1))
    rows, cols = [np.zeros(0, dtype=np.int64)], [np.zeros(0, dtype=np.int64)]
    start, r2 = 0, radius * radius
    while start < len(q):
        done = per_query[start - 1] if start else 0
        stop = max(start + 1, int(np.searchsorted(per_query, done + POSITION_CHUNK_ELEMENTS,
                                                  side='right')))
        c = counts[start:stop].ravel()
        qi = np.repeat(np.repeat(np.arange(start, stop), near.size), c)
        mi = order[_ranges(lo[start:stop].ravel(), c)]
        d = q[qi] - m[mi]
        hit = np.einsum('ij,ij->i', d, d) <= r2
        rows.append(qi[hit])
        cols.append(mi[hit])
        start = stop
    return np.concatenate(rows), np.concatenate(cols)


def gt_from_positions(query_xy: np.ndarray, map_xy: np.ndarray, radius_m: float,
                      query_groups: np.ndarray | None = None,
                      map_groups: np.ndarray | None = None, *,
                      report: bool = True) -> GroundTruth:
    """
    Make map entries within ``radius_m`` metres (Euclidean, planar UTM) positives.

    Positions are (n, 2) easting/northing arrays. Optional group labels (e.g. MSLS city
    names, whose UTM zones differ) restrict positives to entries of the same group. Pairs
    are found on a grid of radius-sized cells, in chunks that bound memory.
    """
    q, m = _xy(query_xy, 'query positions'), _xy(map_xy, 'map positions')
    if not np.isfinite(radius_m) or radius_m <= 0:
        raise DatasetError(f'positive radius {radius_m!r} m must be a positive number')
    qg, mg = _group_codes(query_groups, map_groups, len(q), len(m))
    pairs = _grid_pairs(q, m, float(radius_m), qg, mg) if len(q) and len(m) else None
    if pairs is None:
        pairs = _brute_pairs(q, m, float(radius_m) ** 2, qg, mg)
    return _finish(GroundTruth.from_pairs(pairs[0], pairs[1], len(q), len(m),
                                          f'within {float(radius_m):g} m'), report)


def _load_npy(path: Path) -> np.ndarray:
    """Load a pickled object .npy (numpy arrays, lists and numbers only) or raise."""
    if not path.is_file():
        raise DatasetError(f'ground truth file {str(path)!r} does not exist')
    try:
        return load_npy(path)
    except RefusedPickle as err:
        raise DatasetError(f'{str(path)!r}: {err}; a VPR-Bench ground truth holds only '
                           'numpy arrays, lists and numbers') from None
    except Exception as err:  # numpy/pickle raise many types for foreign files
        raise DatasetError(f'{str(path)!r} is not a readable .npy ground truth file '
                           f'({load_error_text(err)})') from err


def _vprbench_row(row, index: int, path: Path) -> tuple[int, np.ndarray]:
    """Return (query index, map indices) of one ``[query_index, [map indices]]`` row."""
    try:
        query = int(row[0])
        refs = np.atleast_1d(np.asarray(row[1])).reshape(-1)
        if refs.size and not np.issubdtype(refs.dtype, np.number):
            raise TypeError(f'map indices of dtype {str(refs.dtype)!r}')
        if refs.size and np.any(refs != np.round(refs)):
            raise TypeError('non-integer map indices')
        return query, refs.astype(np.int64)
    except (TypeError, ValueError, IndexError) as err:
        raise DatasetError(
            f'{str(path)!r} row {index}: {row!r} is not [query_index, [map indices]] '
            f'({err})') from err


def gt_from_vprbench_npy(path: str | Path, num_queries: int | None = None,
                         num_map: int | None = None, *, report: bool = True) -> GroundTruth:
    """
    Read a VPR-Bench ``ground_truth_new.npy``: rows of ``[query_index, [map indices]]``.

    The file is a pickled object array, shape (num_queries, 2). Every query index
    0..num_queries-1 must appear exactly once. ``num_map`` defaults to the largest map
    index + 1; give the real map size to catch indices past its end.
    """
    path = Path(path)
    data = _load_npy(path)
    if data.ndim == 0 or len(data) == 0:
        raise DatasetError(f'{str(path)!r} holds no ground truth rows')
    rows = [_vprbench_row(row, i, path) for i, row in enumerate(data)]
    queries = np.array([r[0] for r in rows], dtype=np.int64)
    n_q = len(rows) if num_queries is None else int(num_queries)
    if len(rows) < n_q:
        raise DatasetError(f'{str(path)!r} has {len(rows)} rows but there are {n_q} queries; '
                           'the ground truth must have one row per query')
    seen = np.bincount(queries[(queries >= 0) & (queries < n_q)], minlength=n_q)
    if queries.min() < 0 or queries.max() >= n_q or np.any(seen != 1):
        bad = queries[(queries < 0) | (queries >= n_q)]
        detail = (f'query index {int(bad[0])!r} is outside 0..{n_q - 1}' if bad.size else
                  f'query index {int(np.flatnonzero(seen != 1)[0])!r} appears '
                  f'{int(seen[np.flatnonzero(seen != 1)[0]])} times')
        raise DatasetError(f'{str(path)!r}: {detail}; expected each of the {n_q} queries '
                           'exactly once')
    counts = np.array([r[1].size for r in rows], dtype=np.int64)
    flat = np.concatenate([r[1] for r in rows])
    n_m = int(flat.max()) + 1 if num_map is None and flat.size else int(num_map or 0)
    return _finish(GroundTruth.from_pairs(np.repeat(queries, counts), flat, n_q, n_m,
                                          f'VPR-Bench {path.name}'), report)


def gt_from_csv(path: str | Path, num_queries: int | None = None,
                num_map: int | None = None, *, report: bool = True) -> GroundTruth:
    """
    Read a CSV of positive pairs with a header row naming ``query_index,map_index``.

    Extra columns are ignored. Queries that appear in no row have no positive;
    ``num_queries`` / ``num_map`` default to the largest index + 1.
    """
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f'ground truth file {str(path)!r} does not exist')
    with open(path, newline='') as f:
        header = next(csv.reader(f), None)
    names = [h.strip().lower() for h in header or []]
    if 'query_index' not in names or 'map_index' not in names:
        raise DatasetError(f'{str(path)!r}: header row {header!r} must name the columns '
                           "'query_index' and 'map_index'")
    cols = (names.index('query_index'), names.index('map_index'))
    try:
        with warnings.catch_warnings():  # an empty body is reported below, not warned
            warnings.simplefilter('ignore', UserWarning)
            pairs = np.loadtxt(path, delimiter=',', skiprows=1, usecols=cols,
                               dtype=np.int64, ndmin=2)
    except ValueError as err:
        raise DatasetError(f'{str(path)!r}: rows must hold integer query_index,map_index '
                           f'pairs ({err})') from err
    if pairs.size == 0:
        raise DatasetError(f'{str(path)!r} has a header but no positive pairs')
    n_q = int(pairs[:, 0].max()) + 1 if num_queries is None else int(num_queries)
    n_m = int(pairs[:, 1].max()) + 1 if num_map is None else int(num_map)
    return _finish(GroundTruth.from_pairs(pairs[:, 0], pairs[:, 1], n_q, n_m,
                                          f'CSV {path.name}'), report)


#: How a window pair becomes a positive: 'any' frame pair (SeqVLAD), or the 'last' frames.
WINDOW_RULES = ('any', 'last')


def consecutive_windows(n_frames: int, seq_len: int) -> np.ndarray:
    """Return the (n_frames - L + 1, L) frame indices of the sliding windows of L frames."""
    n_windows = max(int(n_frames) - int(seq_len) + 1, 0)
    return np.arange(n_windows, dtype=np.int64)[:, None] + np.arange(int(seq_len))[None, :]


def _windows_of_frames(windows: np.ndarray, n_frames: int) -> tuple[np.ndarray, np.ndarray]:
    """CSR from frame index to the windows that hold it: ``(indptr, window ids)``."""
    flat = windows.reshape(-1)
    ids = np.repeat(np.arange(windows.shape[0], dtype=np.int64), windows.shape[1])
    keep = (flat >= 0) & (flat < n_frames)
    flat, ids = flat[keep], ids[keep]
    order = np.argsort(flat, kind='stable')
    indptr = np.zeros(n_frames + 1, dtype=np.int64)
    np.cumsum(np.bincount(flat, minlength=n_frames), out=indptr[1:])
    return indptr, ids[order]


def window_ground_truth(frame_gt: GroundTruth, query_windows: np.ndarray,
                        map_windows: np.ndarray, rule: str = 'any') -> GroundTruth:
    """
    Turn frame-level ground truth into window-level ground truth.

    ``query_windows`` / ``map_windows``: (windows, L) frame indices of each window (rows of
    a saved map's ``frame_indices``, or :func:`consecutive_windows`). Rule ``'any'`` (the
    SeqVLAD convention): map window m is a positive of query window q when any frame of m is
    a positive of any frame of q, so positives on the first L - 1 frames of a traverse are
    kept. Rule ``'last'``: only the newest frames of the two windows are compared. Queries
    without a positive are logged here, in window terms; none at all raises DatasetError.
    """
    if rule not in WINDOW_RULES:
        raise DatasetError(f'window ground-truth rule {rule!r} is unknown; expected one of '
                           f'{", ".join(WINDOW_RULES)}')
    qw = np.atleast_2d(np.asarray(query_windows, dtype=np.int64))
    mw = np.atleast_2d(np.asarray(map_windows, dtype=np.int64))
    source = ', '.join(filter(None, [frame_gt.source, (
        f'{rule} frame of {qw.shape[1]}-frame query windows vs {mw.shape[1]}-frame map '
        f'windows')]))
    if rule == 'last':
        qw, mw = qw[:, -1:], mw[:, -1:]
    q_ptr, q_ids = _windows_of_frames(qw, frame_gt.num_queries)
    m_ptr, m_ids = _windows_of_frames(mw, frame_gt.num_map)
    frame_q, frame_m = frame_gt.pairs()
    nq, nm = np.diff(q_ptr)[frame_q], np.diff(m_ptr)[frame_m]
    per_pair = nq * nm
    pair = np.repeat(np.arange(frame_q.size, dtype=np.int64), per_pair)
    local = np.arange(int(per_pair.sum()), dtype=np.int64) - np.repeat(
        np.cumsum(per_pair) - per_pair, per_pair)
    rows = q_ids[q_ptr[frame_q][pair] + local // nm[pair]]
    cols = m_ids[m_ptr[frame_m][pair] + local % nm[pair]]
    return _finish(GroundTruth.from_pairs(rows, cols, qw.shape[0], mw.shape[0], source))

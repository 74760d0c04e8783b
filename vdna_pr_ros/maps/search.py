"""L2 nearest-neighbour search over map descriptors, exact or approximate with exact re-ranking.

Index kinds (``SearchIndex(kind=...)``):

``flat``
    Exhaustive exact search (``faiss.IndexFlatL2``; with ``storage='float16'`` a float16
    ``faiss.IndexScalarQuantizer``, exact for the float16-rounded vectors).
``approx``
    Once ``train_size`` entries exist, a PCA projection to ``reduce_dim`` dimensions (fitted
    deterministically: an evenly spaced sample of ``pca_sample`` entries, randomized range
    finder with a fixed seed, fixed component signs) feeds an HNSW graph over the reduced
    vectors. It returns a shortlist of ``rerank`` candidates that ``faiss.IndexRefine``
    re-ranks with exact L2 against the stored full vectors (float32, or float16 with
    ``storage='float16'`` to halve memory). Until
    ``train_size`` entries exist the index is exact and flat. Entries added after training are
    projected with the PCA fitted at training time; with ``retrain_growth=g`` the PCA and
    graph are rebuilt whenever the index has grown g-fold since (a pause of about a build).
``auto``
    ``flat`` below ``auto_threshold`` entries, then switches to ``approx`` (a one-off training
    pass over every entry stored so far).

Entries are numbered 0, 1, ... in insertion order. Distances returned by :meth:`SearchIndex.search`
are true Euclidean distances (the square root of faiss' squared L2), ``inf`` where the index is
``-1`` (fewer than ``k`` admissible entries). ``max_entry`` is applied inside faiss with an
``IDSelectorRange``, so the restriction costs no Python work per entry.

The approximate index answers from the exact store instead when ``max_entry`` hides so much
of the map that a filtered graph walk would cost more than an exact scan of the admissible
entries.

Single-query latency on a busy CPU: faiss' OpenMP threads spin while idle; run processes that
search one query at a time with ``OMP_WAIT_POLICY=PASSIVE`` (set before faiss loads) or with
``faiss.omp_set_num_threads(1)``, otherwise a 0.5 ms search can take 5-10 ms.

Graph construction under several OpenMP threads may link nodes in a slightly different order
from run to run; exact re-ranking hides this unless the true neighbour leaves the shortlist.
"""

from __future__ import annotations

import logging
from typing import Any, Callable

import faiss
import numpy as np

from vdna_pr_ros.errors import (
    ActivationError, ConfigError, DatasetError, IncompatibleArtefactError)

LOG = logging.getLogger(__name__)

KINDS = ('auto', 'flat', 'approx')
STORAGES = ('float32', 'float16')
#: Bytes of full vectors handled at once when copying or projecting stored entries.
_CHUNK_BYTES = 256 << 20


def _faiss_call(what: str, fn: Callable[[], Any]) -> Any:
    """Run a faiss call, turning its exceptions into a package error that says what failed."""
    try:
        return fn()
    except (RuntimeError, MemoryError, AssertionError) as err:
        raise IncompatibleArtefactError(
            f'faiss failed to {what} ({type(err).__name__}: {err or "no message"})') from err


def _positive_int(name: str, value: Any, minimum: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ConfigError(f'{name} must be an integer >= {minimum}, got {value!r}')
    return int(value)


def as_descriptor_matrix(x: Any, dim: int, what: str = 'descriptors') -> np.ndarray:
    """Return ``x`` as a C-contiguous float32 ``(n, dim)`` array (a 1-D vector becomes one row)."""
    try:
        arr = np.asarray(x, dtype=np.float32)
    except (TypeError, ValueError) as err:
        raise IncompatibleArtefactError(
            f'{what}: cannot read {type(x).__name__} as a float32 array ({err})') from err
    if arr.ndim == 1:
        arr = arr[None, :]
    if arr.ndim != 2:
        raise IncompatibleArtefactError(
            f'{what}: expected an array shaped (n, {dim}), got shape {arr.shape!r}')
    if arr.shape[1] != dim:
        raise IncompatibleArtefactError(
            f'{what}: descriptor dimension {arr.shape[1]!r} does not match the index/map '
            f'dimension {dim!r}; were they computed with another backbone, neuron selection '
            f'or method?')
    if not np.isfinite(arr).all():
        bad = int(np.count_nonzero(~np.isfinite(arr).all(axis=1)))
        raise ActivationError(f'{what}: {bad} of {arr.shape[0]} row(s) contain NaN or inf')
    return np.ascontiguousarray(arr)


def _orthonormalise(y: np.ndarray) -> np.ndarray:
    """Return an orthonormal basis of the columns of ``y`` (eigen-QR, applied twice).

    Only a small (k, k) eigendecomposition runs in LAPACK: multi-threaded LAPACK QR/SVD calls
    on tall matrices are very slow on shared, oversubscribed CPUs, GEMMs are not.
    """
    for _ in range(2):
        evals, evecs = np.linalg.eigh((y.T @ y).astype(np.float64))
        keep = evals > max(evals.max(initial=0.0), 0.0) * 1e-10
        y = y @ (evecs[:, keep] / np.sqrt(evals[keep])).astype(np.float32)
    return y


def fit_pca(sample: np.ndarray, out_dim: int, seed: int = 0,
            power_iters: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Fit a PCA on ``sample`` (m, d); return ``(mean (d,), components (r, d))``, r <= out_dim.

    Uses a randomized range finder (Halko et al.) with a fixed ``seed`` and ``power_iters``
    power iterations, so the result is reproducible and costs O(m d out_dim). Each
    component's largest-magnitude weight is made positive.
    """
    sample = np.asarray(sample, dtype=np.float32)
    mean = sample.mean(axis=0, dtype=np.float64).astype(np.float32)
    centred = sample - mean
    m, d = centred.shape
    width = min(out_dim + 16, m, d)
    rng = np.random.default_rng(seed)
    basis = _orthonormalise(centred @ rng.standard_normal((d, width), dtype=np.float32))
    for _ in range(power_iters):
        basis = _orthonormalise(centred @ _orthonormalise(centred.T @ basis))
    proj = basis.T @ centred
    evals, evecs = np.linalg.eigh((proj @ proj.T).astype(np.float64))
    order = np.argsort(evals)[::-1][:out_dim]
    order = order[evals[order] > max(evals.max(initial=0.0), 0.0) * 1e-10]
    if order.size == 0 or not np.any(centred):
        raise DatasetError(
            f'cannot train the approximate index: the {m} sampled descriptors are all equal')
    comps = (evecs[:, order].T / np.sqrt(evals[order])[:, None]).astype(np.float32) @ proj
    rows = np.arange(comps.shape[0])
    signs = np.sign(comps[rows, np.abs(comps).argmax(axis=1)])
    comps *= np.where(signs == 0, 1.0, signs).astype(np.float32)[:, None]
    return mean, np.ascontiguousarray(comps)


def _linear_transform(mean: np.ndarray, comps: np.ndarray) -> faiss.LinearTransform:
    """Build a trained faiss transform computing ``comps @ (x - mean)``."""
    out_dim, in_dim = comps.shape
    transform = faiss.LinearTransform(in_dim, out_dim, True)
    faiss.copy_array_to_vector(comps.ravel(), transform.A)
    faiss.copy_array_to_vector((-(comps @ mean)).astype(np.float32), transform.b)
    transform.is_trained = True
    return transform


class SearchIndex:
    """Incremental L2 search over float32 descriptors (see the module docstring for the kinds)."""

    def __init__(self, dim: int, kind: str = 'auto', auto_threshold: int = 20000,
                 rerank: int = 100, *, reduce_dim: int = 128, train_size: int = 2048,
                 pca_sample: int = 2048, hnsw_m: int = 32, ef_construction: int = 200,
                 ef_search: int = 128, storage: str = 'float32',
                 retrain_growth: float | None = None) -> None:
        """Create an empty index for ``dim``-dimensional descriptors."""
        if kind not in KINDS:
            raise ConfigError(f'search index kind {kind!r} is unknown; expected one of {KINDS}')
        if storage not in STORAGES:
            raise ConfigError(f'index storage {storage!r} is unknown; expected one of {STORAGES}')
        self._dim = _positive_int('index dimension', dim)
        self.kind = kind
        self.storage = storage
        self.rerank = _positive_int('rerank', rerank)
        self.reduce_dim = _positive_int('reduce_dim', reduce_dim)
        self.pca_sample = _positive_int('pca_sample', pca_sample, 2)
        self.hnsw_m = _positive_int('hnsw_m', hnsw_m, 2)
        self.ef_construction = _positive_int('ef_construction', ef_construction)
        self.ef_search = _positive_int('ef_search', ef_search)
        threshold = auto_threshold if kind == 'auto' else train_size
        name = 'auto_threshold' if kind == 'auto' else 'train_size'
        self._switch_at = _positive_int(name, threshold, 2) if kind != 'flat' else None
        if kind == 'flat' and storage == 'float16':
            self._exact = faiss.IndexScalarQuantizer(
                self._dim, faiss.ScalarQuantizer.QT_fp16, faiss.METRIC_L2)
        else:
            self._exact = faiss.IndexFlatL2(self._dim)
        if retrain_growth is not None and not (isinstance(retrain_growth, (int, float))
                                               and retrain_growth > 1):
            raise ConfigError(f'retrain_growth must be None or > 1, got {retrain_growth!r}')
        self.retrain_growth = retrain_growth
        self._approx: faiss.IndexRefine | None = None
        self._keep: tuple = ()  # Python owners of the faiss objects inside _approx
        self._reduced_dim = 0
        self._trained_at = 0

    # -- properties -------------------------------------------------------------------------
    @property
    def dim(self) -> int:
        """Descriptor dimension."""
        return self._dim

    @property
    def ntotal(self) -> int:
        """Number of entries."""
        return int(self._exact.ntotal)

    def __len__(self) -> int:
        """Return the number of entries."""
        return self.ntotal

    @property
    def is_approximate(self) -> bool:
        """Whether searches currently go through the trained approximate index."""
        return self._approx is not None

    def __repr__(self) -> str:
        """Summarise kind, size and state."""
        state = 'approximate' if self.is_approximate else 'exact'
        return (f'SearchIndex(dim={self._dim}, kind={self.kind!r}, ntotal={self.ntotal}, '
                f'{state}, storage={self.storage!r})')

    # -- adding -----------------------------------------------------------------------------
    def add(self, descriptors: Any) -> None:
        """Append descriptors ``(n, dim)``; they get the next entry numbers in order."""
        x = as_descriptor_matrix(descriptors, self._dim)
        if x.shape[0] == 0:
            return
        if self._approx is not None:
            _faiss_call('add descriptors to the approximate index', lambda: self._approx.add(x))
            if self.retrain_growth and self.ntotal >= self.retrain_growth * self._trained_at:
                self._retrain()
        elif self._switch_at is not None and self.ntotal + x.shape[0] >= self._switch_at:
            self._train_with(x)
        else:
            _faiss_call('add descriptors to the flat index', lambda: self._exact.add(x))

    def vectors(self, start: int = 0, stop: int | None = None) -> np.ndarray:
        """Return stored entries ``start:stop`` as float32 (decoded when stored as float16)."""
        stop = self.ntotal if stop is None else min(int(stop), self.ntotal)
        start = max(0, int(start))
        if stop <= start:
            return np.zeros((0, self._dim), np.float32)
        return _faiss_call('read stored vectors',
                           lambda: self._exact.reconstruct_n(start, stop - start))

    def _chunk_rows(self) -> int:
        return max(1, _CHUNK_BYTES // (4 * self._dim))

    def train(self, sample: Any | None = None) -> None:
        """Switch to the approximate index now, fitting its PCA on ``sample`` (n, dim).

        Without ``sample``, an evenly spaced sample of the stored entries is used. Entries
        already stored are indexed; later :meth:`add` calls go straight to the trained index.
        Normally unnecessary: ``auto``/``approx`` indexes train themselves on reaching their
        threshold; this lets a caller that adds in chunks train on a sample of the whole map.
        """
        if self.kind == 'flat':
            raise ConfigError("a 'flat' SearchIndex has nothing to train; use kind='approx'")
        if self._approx is not None:
            raise ConfigError('this SearchIndex is already trained')
        if sample is not None:
            sample = as_descriptor_matrix(sample, self._dim, 'training sample')
        self._train_with(np.zeros((0, self._dim), np.float32), sample)

    def _pca_sample(self, new: np.ndarray) -> np.ndarray:
        """Evenly spaced entries over the stored ones followed by ``new``."""
        n_old = self.ntotal
        total = n_old + new.shape[0]
        ids = np.unique(np.linspace(0, total - 1, min(total, self.pca_sample)).round())
        ids = ids.astype(np.int64)
        old_ids = ids[ids < n_old]
        old = (_faiss_call('read stored vectors', lambda: self._exact.reconstruct_batch(old_ids))
               if old_ids.size else np.zeros((0, self._dim), np.float32))
        return np.concatenate([old, new[ids[ids >= n_old] - n_old]])

    def _train_with(self, new: np.ndarray, sample: np.ndarray | None = None) -> None:
        """Fit the PCA, then index the stored + ``new`` entries with HNSW + exact re-ranking."""
        base, parts = self._untrained_base(self._pca_sample(new) if sample is None else sample)
        exact = self._exact
        if self.storage == 'float16':
            exact = faiss.IndexScalarQuantizer(
                self._dim, faiss.ScalarQuantizer.QT_fp16, faiss.METRIC_L2)
        step = self._chunk_rows()
        for start in range(0, self.ntotal, step):
            chunk = self.vectors(start, start + step)
            _faiss_call('build the approximate index', lambda: base.add(chunk))
            if exact is not self._exact:
                _faiss_call('store full vectors', lambda: exact.add(chunk))
        for start in range(0, new.shape[0], step):
            chunk = new[start:start + step]
            _faiss_call('build the approximate index', lambda: base.add(chunk))
            _faiss_call('store full vectors', lambda: exact.add(chunk))
        self._install(base, parts, exact)

    def _retrain(self) -> None:
        """Refit the PCA on the entries stored now and rebuild the graph over all of them."""
        LOG.info('retraining the approximate index at %d entries', self.ntotal)
        base, parts = self._untrained_base(self._pca_sample(np.zeros((0, self._dim), np.float32)))
        step = self._chunk_rows()
        for start in range(0, self.ntotal, step):
            chunk = self.vectors(start, start + step)
            _faiss_call('rebuild the approximate index', lambda: base.add(chunk))
        self._install(base, parts, self._exact)

    def _install(self, base: faiss.Index, parts: tuple, exact: faiss.Index) -> None:
        self._approx = _faiss_call('build the re-ranking index',
                                   lambda: faiss.IndexRefine(base, exact))
        self._keep = (*parts, base, exact)
        self._exact = exact
        self._reduced_dim = parts[1].d
        self._trained_at = self.ntotal

    def _untrained_base(self, sample: np.ndarray) -> tuple[faiss.Index, tuple]:
        """Fit the PCA on ``sample``; return an empty PCA + HNSW index and its parts."""
        if sample.shape[0] < 2:
            raise DatasetError(
                f'cannot train the approximate index on {sample.shape[0]} descriptor(s); '
                f'it needs at least 2')
        mean, comps = fit_pca(sample, min(self.reduce_dim, sample.shape[0] - 1))
        LOG.info('training the approximate index: PCA %d -> %d dims from %d samples',
                 self._dim, comps.shape[0], sample.shape[0])
        transform = _linear_transform(mean, comps)
        hnsw = faiss.IndexHNSWFlat(comps.shape[0], self.hnsw_m, faiss.METRIC_L2)
        hnsw.hnsw.efConstruction = self.ef_construction
        return faiss.IndexPreTransform(transform, hnsw), (transform, hnsw)

    # -- searching --------------------------------------------------------------------------
    def search(self, queries: Any, k: int, max_entry: int | None = None,
               exact: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Return the ``k`` nearest entries of each query: ``(distances, indices)``, (q, k) each.

        Distances are true L2 (not squared), float32, ascending; indices int64, padded with
        -1 (distance ``inf``) when fewer than ``k`` entries are admissible. ``max_entry``
        admits only entries numbered below it (e.g. to keep online loop closure off its own
        recent past). ``exact=True`` scans every stored full vector even once trained.
        """
        q = as_descriptor_matrix(queries, self._dim, 'queries')
        k = _positive_int('k', k)
        if self.ntotal == 0:
            raise DatasetError('cannot search an empty index: add descriptors (or load a map '
                               'with at least one entry) first')
        limit = self.ntotal
        if max_entry is not None:
            if isinstance(max_entry, bool) or not isinstance(max_entry, (int, np.integer)):
                raise ConfigError(f'max_entry must be an integer or None, got {max_entry!r}')
            limit = min(int(max_entry), limit)
        if limit <= 0 or q.shape[0] == 0:
            return (np.full((q.shape[0], k), np.inf, np.float32),
                    np.full((q.shape[0], k), -1, np.int64))
        sel = faiss.IDSelectorRange(0, limit) if limit < self.ntotal else None
        use_approx = self._approx is not None and not exact
        params = self._approx_params(k, limit, sel) if use_approx else None
        index = self._approx if params is not None else self._exact
        if params is None and sel is not None:
            params = faiss.SearchParameters(sel=sel)
        dist2, idx = _faiss_call('search the index', lambda: index.search(q, k, params=params))
        dist = np.sqrt(np.maximum(dist2, 0.0)).astype(np.float32)
        dist[idx < 0] = np.inf
        return dist, idx.astype(np.int64, copy=False)

    def _approx_params(self, k: int, limit: int, sel: faiss.IDSelector | None,
                       ) -> faiss.SearchParameters | None:
        """Return search parameters for the approximate index, or None where exact is cheaper.

        A selector hides entries from the graph walk's results, not from the walk, so the
        walk's breadth ``efSearch`` grows with the hidden fraction; when that walk would cost
        more than scanning the admissible prefix exactly, the exact scan is used instead.
        """
        shortlist = max(self.rerank, k)
        ef = -(-max(self.ef_search, shortlist) * self.ntotal // limit)
        walk_cost = ef * self.hnsw_m * self._reduced_dim
        if limit <= 4 * shortlist or limit * self._dim <= walk_cost:
            return None
        # Passed as keywords so that faiss' wrappers keep the sub-objects alive.
        extra = {'sel': sel} if sel is not None else {}
        hnsw_params = faiss.SearchParametersHNSW(efSearch=ef, **extra)
        pre = faiss.SearchParametersPreTransform(index_params=hnsw_params)
        # IndexRefine truncates k * k_factor to an integer: the 0.5 keeps exactly `shortlist`.
        return faiss.IndexRefineSearchParameters(
            k_factor=(shortlist + 0.5) / k, base_index_params=pre)

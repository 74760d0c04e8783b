"""
L2 nearest-neighbour search over map descriptors, exact or approximate with exact re-ranking.

Index kinds (``SearchIndex(kind=...)``):

``flat``
    Exhaustive exact search over the stored full vectors: ``faiss.IndexFlatL2``, or with
    ``storage='float16'`` (any kind) a float16 ``faiss.IndexScalarQuantizer``, whose search
    is exact for the float16-rounded vectors and whose memory is half.
``approx``
    Once ``train_size`` entries exist: a linear projection to ``reduce_dim`` dimensions, an
    inverted file (``faiss.IndexIVFFlat``, ``nlist`` k-means cells, ``nprobe`` visited) over
    the reduced vectors proposes ``rerank`` candidates, and ``faiss.IndexRefine`` re-ranks
    them with exact L2 against the stored full vectors. The projection is ``'random'``
    (default: a seeded random orthonormal matrix, centred on the sample mean; it treats
    entries unlike the training sample, e.g. a map growing into new areas, as well as the
    sample, and keeps the cells balanced) or ``'pca'`` (fitted on ``pca_sample`` evenly
    spaced entries with a seeded randomized range finder; better when the descriptors'
    variance lies in few directions, but entries outside the sample's span project short and
    crowd a few cells) or ``'none'`` (identity: for descriptors that are already compact, see
    :mod:`vdna_pr_ros.maps.compact`). ``codes='pq'`` stores product-quantised residuals
    (``faiss.IndexIVFPQ``, ``pq_bytes`` bytes per entry) instead of the reduced vectors: the
    million-entry setting, where the inverted file must cost tens of bytes per entry; the
    shortlist is still re-ranked exactly on the stored vectors. Training is deterministic:
    fixed seeds for the projection and for k-means, which runs on an evenly spaced sample of
    at most ``kmeans_points_per_cell`` reduced vectors per cell. Until ``train_size`` entries exist
    the index is exact and flat. Later entries are projected and assigned with the model
    fitted at training time, and the model is refitted on all entries whenever the index has
    grown ``retrain_growth``-fold since (default 2; None: never), so the cell count keeps up
    with the map; each refit pauses ``add`` for about one build (a minute at 100k x 36864).
``auto``
    ``flat`` below ``auto_threshold`` entries, then switches to ``approx`` (a one-off training
    pass over every entry stored so far).

Entries are numbered 0, 1, ... in insertion order. Distances returned by :meth:`SearchIndex.search`
are true Euclidean distances (the square root of faiss' squared L2), ``inf`` where the index is
``-1`` (fewer than ``k`` admissible entries). ``max_entry`` is applied inside faiss with a
sorted ``IDSelectorRange`` (inverted lists hold increasing ids, so faiss bisects them), so the
restriction costs no Python work per entry. When it hides so much of the map that the
inverted file would have to visit nearly every cell, the exact store is scanned instead.

Single-query latency on a busy CPU: idle OpenMP (faiss) and OpenBLAS (numpy) threads spin;
run processes that search one query at a time with ``OMP_WAIT_POLICY=PASSIVE`` set before
faiss loads (or ``faiss.omp_set_num_threads(1)``), otherwise a 1 ms search can take 5-10 ms.
"""

from __future__ import annotations

import logging
import math
from typing import Any, Callable

import faiss
import numpy as np

from vdna_pr_ros.errors import (
    ActivationError, ConfigError, DatasetError, IncompatibleArtefactError)
from vdna_pr_ros.memory.spill import row_chunks

LOG = logging.getLogger(__name__)

KINDS = ('auto', 'flat', 'approx')
STORAGES = ('float32', 'float16')
PROJECTIONS = ('pca', 'random', 'none')
CODES = ('flat', 'pq')
#: Bytes of full vectors handled at once when copying or projecting stored entries.
_CHUNK_BYTES = 256 << 20
#: Fixed seeds: the random projection / PCA range finder, and faiss' k-means.
PCA_SEED = 0
KMEANS_SEED = 1234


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
    # bounded temporaries for huge maps; spilled (memory-mapped) rows are dropped once checked
    bad = sum(int(np.count_nonzero(~np.isfinite(rows).all(axis=1)))
              for _, rows in row_chunks(arr))
    if bad:
        raise ActivationError(f'{what}: {bad} of {arr.shape[0]} row(s) contain NaN or inf')
    return np.ascontiguousarray(arr)


def _orthonormalise(y: np.ndarray) -> np.ndarray:
    """
    Return an orthonormal basis of the columns of ``y`` (eigen-QR, applied twice).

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
    """
    Fit a PCA on ``sample`` (m, d); return ``(mean (d,), components (r, d))``, r <= out_dim.

    Uses a randomized range finder (Halko et al.) with a fixed ``seed`` and ``power_iters``
    power iterations, so the result is reproducible and costs O(m d out_dim). Each
    component's largest-magnitude weight is made positive.
    """
    sample = np.asarray(sample, dtype=np.float32)
    mean = sample.mean(axis=0, dtype=np.float64).astype(np.float32)
    centred = sample - mean
    m, d = centred.shape
    if not np.any(centred):
        raise DatasetError(
            f'cannot train the approximate index: the {m} sampled descriptors are all equal')
    width = min(out_dim + 16, m, d)
    rng = np.random.default_rng(seed)
    basis = _orthonormalise(centred @ rng.standard_normal((d, width), dtype=np.float32))
    for _ in range(power_iters):
        basis = _orthonormalise(centred @ _orthonormalise(centred.T @ basis))
    proj = basis.T @ centred
    evals, evecs = np.linalg.eigh((proj @ proj.T).astype(np.float64))
    order = np.argsort(evals)[::-1][:out_dim]
    order = order[evals[order] > max(evals.max(initial=0.0), 0.0) * 1e-10]
    if order.size == 0:
        raise DatasetError(f'cannot train the approximate index: the {m} sampled '
                           f'descriptors span no direction')
    comps = (evecs[:, order].T / np.sqrt(evals[order])[:, None]).astype(np.float32) @ proj
    rows = np.arange(comps.shape[0])
    signs = np.sign(comps[rows, np.abs(comps).argmax(axis=1)])
    comps *= np.where(signs == 0, 1.0, signs).astype(np.float32)[:, None]
    return mean, np.ascontiguousarray(comps)


def random_projection(sample: np.ndarray, out_dim: int,
                      seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """
    Return ``(sample mean, orthonormal random components (r, d))``, r = min(out_dim, d).

    Data-independent apart from the centring, so entries unlike the sample (a map that grows
    into new areas) are reduced as faithfully as the sample itself.
    """
    sample = np.asarray(sample, dtype=np.float32)
    mean = sample.mean(axis=0, dtype=np.float64).astype(np.float32)
    dim = sample.shape[1]
    gauss = np.random.default_rng(seed).standard_normal((dim, min(out_dim, dim)),
                                                        dtype=np.float32)
    return mean, np.ascontiguousarray(_orthonormalise(gauss).T)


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
                 pca_sample: int = 2048, nlist: int | None = None, nprobe: int = 32,
                 storage: str = 'float32', retrain_growth: float | None = 2.0,
                 projection: str = 'random', codes: str = 'flat', pq_bytes: int = 32,
                 kmeans_points_per_cell: int = 256) -> None:
        """
        Create an empty index for ``dim``-dimensional descriptors.

        ``nlist`` None picks ``min(4 sqrt(n), n / 39)`` cells for the n entries present at
        training time (faiss' k-means wants >= 39 points per cell). k-means (and the PQ
        codebooks) train on at most ``kmeans_points_per_cell * nlist`` sampled entries.
        """
        if kind not in KINDS:
            raise ConfigError(f'search index kind {kind!r} is unknown; expected one of {KINDS}')
        if storage not in STORAGES:
            raise ConfigError(f'index storage {storage!r} is unknown; expected one of {STORAGES}')
        if projection not in PROJECTIONS:
            raise ConfigError(f'projection {projection!r} is unknown; expected one of '
                              f'{PROJECTIONS}')
        self.projection = projection
        if codes not in CODES:
            raise ConfigError(f'index codes {codes!r} are unknown; expected one of {CODES}')
        self.codes = codes
        self.pq_bytes = _positive_int('pq_bytes', pq_bytes)
        self.kmeans_points = _positive_int('kmeans_points_per_cell', kmeans_points_per_cell, 39)
        if retrain_growth is not None and not (
                isinstance(retrain_growth, (int, float)) and retrain_growth > 1):
            raise ConfigError(f'retrain_growth must be None or > 1, got {retrain_growth!r}')
        self._dim = _positive_int('index dimension', dim)
        self.kind, self.storage, self.retrain_growth = kind, storage, retrain_growth
        self.rerank = _positive_int('rerank', rerank)
        self.reduce_dim = _positive_int('reduce_dim', reduce_dim)
        self.pca_sample = _positive_int('pca_sample', pca_sample, 2)
        self.nlist = None if nlist is None else _positive_int('nlist', nlist)
        self.nprobe = _positive_int('nprobe', nprobe)
        threshold = auto_threshold if kind == 'auto' else train_size
        name = 'auto_threshold' if kind == 'auto' else 'train_size'
        self._switch_at = _positive_int(name, threshold, 2) if kind != 'flat' else None
        self._exact = (self._float16_store() if storage == 'float16'
                       else faiss.IndexFlatL2(self._dim))
        self._approx: faiss.IndexRefine | None = None
        self._keep: tuple = ()  # Python owners of the faiss objects inside _approx
        self._ivf: faiss.IndexIVFFlat | None = None
        self._trained_at = 0

    def _float16_store(self) -> faiss.Index:
        return faiss.IndexScalarQuantizer(
            self._dim, faiss.ScalarQuantizer.QT_fp16, faiss.METRIC_L2)

    # -- properties -------------------------------------------------------------------------
    @property
    def dim(self) -> int:
        """Descriptor dimension."""
        return self._dim

    @property
    def ntotal(self) -> int:
        """Return the number of entries."""
        return int(self._exact.ntotal)

    def __len__(self) -> int:
        """Return the number of entries."""
        return self.ntotal

    @property
    def is_approximate(self) -> bool:
        """Whether searches currently go through the trained approximate index."""
        return self._approx is not None

    @property
    def cells(self) -> int:
        """Inverted-file cell count, 0 while the index is exact."""
        return int(self._ivf.nlist) if self._ivf is not None else 0

    def __repr__(self) -> str:
        """Summarise kind, size and state."""
        state = f'approximate, {self.cells} cells' if self.is_approximate else 'exact'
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
                self._build(np.zeros((0, self._dim), np.float32), None)
        elif self._switch_at is not None and self.ntotal + x.shape[0] >= self._switch_at:
            self._build(x, None)
        else:
            _faiss_call('add descriptors to the flat index', lambda: self._exact.add(x))

    def train(self, sample: Any | None = None) -> None:
        """
        Switch to the approximate index now, fitting its PCA on ``sample`` (n, dim).

        Without ``sample``, an evenly spaced sample of the stored entries is used. Entries
        already stored are indexed; later :meth:`add` calls go straight to the trained index.
        Normally unnecessary: ``auto``/``approx`` indexes train themselves on reaching their
        threshold; this lets a caller that adds in chunks train on a sample of the whole map.
        The PCA uses ``pca_sample`` evenly spaced rows of the sample; k-means uses all of it
        (or the stored entries, if more), which also sets the automatic ``nlist``.
        """
        if self.kind == 'flat':
            raise ConfigError("a 'flat' SearchIndex has nothing to train; use kind='approx'")
        if self._approx is not None:
            raise ConfigError('this SearchIndex is already trained')
        if sample is not None:
            sample = as_descriptor_matrix(sample, self._dim, 'training sample')
        self._build(np.zeros((0, self._dim), np.float32), sample)

    def vectors(self, start: int = 0, stop: int | None = None) -> np.ndarray:
        """Return stored entries ``start:stop`` as float32 (decoded when stored as float16)."""
        stop = self.ntotal if stop is None else min(int(stop), self.ntotal)
        start = max(0, int(start))
        if stop <= start:
            return np.zeros((0, self._dim), np.float32)
        return _faiss_call('read stored vectors',
                           lambda: self._exact.reconstruct_n(start, stop - start))

    def _chunks(self, new: np.ndarray):
        """Yield the stored entries, then ``new``, in chunks of about _CHUNK_BYTES."""
        step = max(1, _CHUNK_BYTES // (4 * self._dim))
        for start in range(0, self.ntotal, step):
            yield self.vectors(start, start + step), False
        for start in range(0, new.shape[0], step):
            yield new[start:start + step], True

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

    def _build(self, new: np.ndarray, sample: np.ndarray | None) -> None:
        """(Re)fit PCA + k-means and index the stored entries followed by ``new``."""
        if sample is None:
            sample = self._pca_sample(new)
        if sample.shape[0] < 2:
            raise DatasetError(f'cannot train the approximate index on {sample.shape[0]} '
                               f'descriptor(s); it needs at least 2')
        rows = np.unique(np.linspace(0, len(sample) - 1, min(len(sample), self.pca_sample))
                         .round().astype(np.int64))
        transform = self._fit_projection(sample[rows])
        reduce = (lambda x: x) if transform is None else transform.apply
        reduced = []
        for chunk, is_new in self._chunks(new):
            reduced.append(_faiss_call('project descriptors', lambda: reduce(chunk)))
            if is_new:
                _faiss_call('store full vectors', lambda: self._exact.add(chunk))
        out_dim = self._dim if transform is None else transform.d_out
        reduced = np.concatenate(reduced) if reduced else np.zeros((0, out_dim), np.float32)
        # k-means on whichever is larger: the entries indexed now or the given sample.
        ivf = self._fit_ivf(reduced if len(reduced) >= len(sample) else reduce(sample))
        _faiss_call('fill the inverted file', lambda: ivf.add(reduced))
        base = ivf if transform is None else faiss.IndexPreTransform(transform, ivf)
        self._approx = _faiss_call('build the re-ranking index',
                                   lambda: faiss.IndexRefine(base, self._exact))
        self._keep, self._ivf = (transform, ivf, base), ivf
        self._trained_at = self.ntotal
        LOG.info('approximate index trained on %d entries: %s %d -> %d dims from %d '
                 'samples, %d cells, %s codes', self.ntotal, self.projection, self._dim,
                 out_dim, sample.shape[0], ivf.nlist, self.codes)

    def _fit_projection(self, sample: np.ndarray) -> faiss.LinearTransform | None:
        """Return the fitted reducing transform (None for ``projection='none'``)."""
        if self.projection == 'none':
            return None
        if self.projection == 'pca':
            mean, comps = fit_pca(sample, min(self.reduce_dim, len(sample) - 1), PCA_SEED)
        else:
            mean, comps = random_projection(sample, self.reduce_dim, PCA_SEED)
        return _linear_transform(mean, comps)

    def _fit_ivf(self, reduced: np.ndarray) -> faiss.IndexIVF:
        """Return an empty inverted file whose k-means cells are fitted on ``reduced``."""
        n, dim = reduced.shape
        nlist = self.nlist or max(1, min(int(4 * math.sqrt(n)), n // 39))
        if nlist > n:
            raise ConfigError(f'nlist={nlist} cells need at least as many training '
                              f'descriptors; only {n} are available')
        quantizer = faiss.IndexFlatL2(dim)
        if self.codes == 'pq':
            ivf = self._ivf_pq(quantizer, dim, nlist, n)
        else:
            ivf = faiss.IndexIVFFlat(quantizer, dim, nlist, faiss.METRIC_L2)
        ivf.cp.seed = KMEANS_SEED
        ivf.cp.max_points_per_centroid = self.kmeans_points
        if nlist == 1 and self.codes == 'flat':  # nothing to cluster (faiss would warn)
            quantizer.add(reduced.mean(axis=0, keepdims=True))
            ivf.is_trained = True
        else:
            # An evenly spaced, bounded sample: k-means and the PQ codebooks see the same rows.
            cap = nlist * self.kmeans_points
            if self.codes == 'pq':  # 256 codewords per sub-quantiser want >= 39 points each
                cap = max(cap, 256 * 39)
            rows = np.linspace(0, n - 1, min(n, cap)).round().astype(np.int64)
            train = np.ascontiguousarray(reduced[np.unique(rows)]) if n > cap else reduced
            _faiss_call('train the inverted file', lambda: ivf.train(train))
        return ivf

    def _ivf_pq(self, quantizer: faiss.Index, dim: int, nlist: int, n: int) -> faiss.IndexIVFPQ:
        """Return an untrained IVF-PQ of ``pq_bytes`` 8-bit sub-quantisers per entry."""
        if dim % self.pq_bytes:
            raise ConfigError(f'pq_bytes={self.pq_bytes} must divide the indexed dimension '
                              f'{dim} (each byte codes {dim}/pq_bytes components)')
        if n < 256:
            raise DatasetError(f'an IVF-PQ index needs at least 256 training descriptors '
                               f'(one per codeword); only {n} are available')
        # 8-bit codewords; sub-vectors of >= 8 components: faiss' k-means on 4-component
        # sub-vectors was 30x slower to train here (28 s vs 0.9 s for 65k x 256).
        return faiss.IndexIVFPQ(quantizer, dim, nlist, self.pq_bytes, 8, faiss.METRIC_L2)

    # -- searching --------------------------------------------------------------------------
    def search(self, queries: Any, k: int, max_entry: int | None = None,
               exact: bool = False, allowed: Any = None) -> tuple[np.ndarray, np.ndarray]:
        """
        Return the ``k`` nearest entries of each query: ``(distances, indices)``, (q, k) each.

        Distances are true L2 (not squared), float32, ascending; indices int64, padded with
        -1 (distance ``inf``) when fewer than ``k`` entries are admissible. ``max_entry``
        admits only entries numbered below it (e.g. to keep online loop closure off its own
        recent past). ``allowed`` (bool, one per entry) admits only the marked entries, e.g.
        a robot/session filter; it becomes a faiss bitmap selector, no Python loop.
        ``exact=True`` scans every stored full vector even once trained.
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
        bitmap = None
        if allowed is not None and limit > 0:
            mask = np.zeros(self.ntotal, bool)
            mask[:limit] = self._allowed_mask(allowed)[:limit]
            limit = int(np.count_nonzero(mask))  # admissible entries from here on
            bitmap = np.packbits(mask, bitorder='little')  # kept alive for the search
        if limit <= 0 or q.shape[0] == 0:
            return (np.full((q.shape[0], k), np.inf, np.float32),
                    np.full((q.shape[0], k), -1, np.int64))
        if bitmap is not None:
            sel = faiss.IDSelectorBitmap(self.ntotal, faiss.swig_ptr(bitmap))
        else:
            sel = faiss.IDSelectorRange(0, limit, True) if limit < self.ntotal else None
        use_approx = self._approx is not None and not exact
        params = self._approx_params(k, limit, sel) if use_approx else None
        index = self._approx if params is not None else self._exact
        if params is None and sel is not None:
            params = faiss.SearchParameters(sel=sel)
        dist2, idx = _faiss_call('search the index', lambda: index.search(q, k, params=params))
        dist = np.sqrt(np.maximum(dist2, 0.0)).astype(np.float32)
        dist[idx < 0] = np.inf
        return dist, idx.astype(np.int64, copy=False)

    def _allowed_mask(self, allowed: Any) -> np.ndarray:
        mask = np.asarray(allowed)
        if mask.dtype != bool or mask.shape != (self.ntotal,):
            raise ConfigError(f'allowed must be a bool array with one value per entry '
                              f'({self.ntotal}), got {mask.dtype} {mask.shape}')
        return mask

    def _approx_params(self, k: int, limit: int, sel: faiss.IDSelector | None,
                       ) -> faiss.SearchParameters | None:
        """
        Return search parameters for the approximate index, or None where exact is cheaper.

        Hidden entries still occupy the visited cells, so ``nprobe`` grows with the hidden
        fraction; once that reaches every cell (or few entries remain) the exact store is
        scanned instead.
        """
        shortlist = max(self.rerank, k)
        nlist = self.cells
        nprobe = -(-self.nprobe * self.ntotal // limit)
        if limit <= 4 * shortlist or nprobe >= nlist:
            return None
        # Passed as keywords so that faiss' wrappers keep the sub-objects alive.
        extra = {'sel': sel} if sel is not None else {}
        ivf_params = faiss.SearchParametersIVF(nprobe=nprobe, **extra)
        pre = (ivf_params if self._keep[0] is None
               else faiss.SearchParametersPreTransform(index_params=ivf_params))
        # IndexRefine truncates k * k_factor to an integer: the 0.5 keeps exactly `shortlist`.
        return faiss.IndexRefineSearchParameters(
            k_factor=(shortlist + 0.5) / k, base_index_params=pre)


class ArrayKnn:
    """
    Exact L2 search over a caller's descriptor array, without copying it into an index.

    The same brute-force scan and distances as a ``flat`` :class:`SearchIndex`; the array is
    checked once (shape, finite values) and then searched as it is, one batch of queries at a
    time (evaluations match a whole traverse's windows in stream order).
    """

    def __init__(self, db: Any) -> None:
        """Check ``db`` (n, dim) once; a float32 C-contiguous array is used without a copy."""
        self.db = as_descriptor_matrix(db, np.shape(db)[-1], 'map descriptors')
        if self.db.shape[0] == 0:
            raise DatasetError('cannot search an empty map: it has no descriptors')

    def search(self, queries: Any, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Return ``(distances, indices)`` of the ``k`` nearest rows (true L2, ascending)."""
        q = np.ascontiguousarray(queries, np.float32).reshape(-1, self.db.shape[1])
        k = min(_positive_int('k', k), self.db.shape[0])
        dist2, idx = _faiss_call('search the descriptors', lambda: faiss.knn(q, self.db, k))
        return (np.sqrt(np.maximum(dist2, 0.0)).astype(np.float32),
                idx.astype(np.int64, copy=False))


def exact_knn(db: Any, queries: Any, k: int) -> tuple[np.ndarray, np.ndarray]:
    """
    (distances, indices) of the ``k`` nearest rows of ``db`` for every query: exact L2.

    The same brute-force scan and distances as a ``flat`` :class:`SearchIndex`, without
    copying ``db`` into an index (evaluations rank a whole traverse once).
    """
    knn = ArrayKnn(db)
    return knn.search(as_descriptor_matrix(queries, knn.db.shape[1], 'queries'), k)

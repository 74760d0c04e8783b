"""SearchIndex: exact search, approximate agreement, max_entry, incremental adds, errors."""

from __future__ import annotations

import numpy as np
import pytest

from vdna_pr_ros.errors import (
    ActivationError, ConfigError, DatasetError, IncompatibleArtefactError)
from vdna_pr_ros.maps import fit_pca, SearchIndex

DIM = 256  # 64 neurons x 4-d codes


def _unit_codes(x: np.ndarray) -> np.ndarray:
    """L2-normalise each neuron's 4-d code, as VDNA-PR descriptors are."""
    x = x.reshape(x.shape[0], -1, 4)
    return (x / np.linalg.norm(x, axis=2, keepdims=True)).reshape(x.shape[0], -1)


def structured(n_places: int, per_place: int = 10, n_queries: int = 200, seed: int = 0,
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return (entries, queries, query source ids): places, noisy entries, noisier queries."""
    rng = np.random.default_rng(seed)
    places = _unit_codes(rng.standard_normal((n_places, DIM), dtype=np.float32))
    entries = _unit_codes(np.repeat(places, per_place, axis=0)
                          + 0.3 * rng.standard_normal((n_places * per_place, DIM),
                                                      dtype=np.float32))
    src = rng.choice(len(entries), size=n_queries, replace=False)
    noise = rng.standard_normal((n_queries, DIM), dtype=np.float32)
    queries = _unit_codes(entries[src] + 0.3 * noise)
    return entries, queries, src


def brute_force(entries: np.ndarray, queries: np.ndarray, k: int,
                ) -> tuple[np.ndarray, np.ndarray]:
    """Exact k nearest neighbours in float64 numpy."""
    q, e = queries.astype(np.float64), entries.astype(np.float64)
    d = np.sqrt(np.maximum((q ** 2).sum(1)[:, None] + (e ** 2).sum(1)[None] - 2 * q @ e.T, 0))
    idx = np.argsort(d, axis=1, kind='stable')[:, :k]
    return np.take_along_axis(d, idx, 1), idx


def walks_cells(index: SearchIndex, max_entry: int | None = None) -> bool:
    """Whether a search would use the inverted file (rather than the exact fallback)."""
    limit = index.ntotal if max_entry is None else max_entry
    return index.is_approximate and index._approx_params(1, limit, None) is not None


@pytest.fixture(scope='module')
def data() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """3000 entries (300 places) and 200 queries."""
    return structured(300)


def test_flat_matches_numpy_brute_force(data):
    """Exact search equals a float64 numpy brute force, distances not squared."""
    entries, queries, _ = data
    index = SearchIndex(DIM, kind='flat')
    index.add(entries)
    dist, idx = index.search(queries, 5)
    ref_d, ref_i = brute_force(entries, queries, 5)
    assert dist.dtype == np.float32 and idx.dtype == np.int64 and idx.shape == (200, 5)
    np.testing.assert_array_equal(idx, ref_i)
    np.testing.assert_allclose(dist, ref_d, rtol=1e-4)  # true L2, not squared
    assert len(index) == index.ntotal == 3000 and index.dim == DIM


@pytest.mark.parametrize('projection', ['random', 'pca'])
def test_approx_agrees_with_exact_and_adds_incrementally(data, projection):
    """Approximate top-1 agrees with exact on >= 99% of queries; numbering survives training."""
    entries, queries, _ = data
    index = SearchIndex(DIM, kind='approx', train_size=1000, reduce_dim=64, nprobe=8,
                        retrain_growth=None, projection=projection)
    for chunk in np.array_split(entries, 5):  # trains during the second add
        index.add(chunk)
    assert index.is_approximate and index.ntotal == 3000 and index.cells == 30
    assert walks_cells(index)
    dist, idx = index.search(queries, 3)
    ref_d, ref_i = brute_force(entries, queries, 1)
    agree = idx[:, 0] == ref_i[:, 0]
    assert agree.mean() >= 0.99
    np.testing.assert_allclose(dist[agree, 0], ref_d[agree, 0], rtol=1e-4)
    assert np.all(np.diff(dist, axis=1) >= 0)
    # Entries keep their insertion numbers: an exact copy of entry j finds j at distance 0.
    probe = np.array([0, 999, 1000, 2999])
    dist, idx = index.search(entries[probe], 1)
    np.testing.assert_array_equal(idx[:, 0], probe)
    assert np.all(dist[:, 0] < 1e-3)


def test_auto_switches_at_threshold_and_float16_storage(data):
    """'auto' stays exact below its threshold; float16 storage still re-ranks exactly."""
    entries, queries, _ = data
    index = SearchIndex(DIM, kind='auto', auto_threshold=2000, storage='float16', nprobe=8)
    index.add(entries[:1999])
    assert not index.is_approximate
    index.add(entries[1999:])
    assert index.is_approximate and walks_cells(index)
    _, idx = index.search(queries, 1)
    _, exact_idx = index.search(queries, 1, exact=True)
    _, ref_i = brute_force(entries, queries, 1)
    assert (idx[:, 0] == ref_i[:, 0]).mean() >= 0.99
    assert (exact_idx[:, 0] == ref_i[:, 0]).mean() >= 0.99  # float16 rounding may tie
    np.testing.assert_allclose(index.vectors(10, 12), entries[10:12], atol=1e-3)


@pytest.mark.parametrize('kind', ['flat', 'approx'])
def test_max_entry_restricts_results(data, kind):
    """Only entries below max_entry come back, padded with -1 / inf when too few."""
    entries, queries, src = data
    index = SearchIndex(DIM, kind=kind, train_size=1000, reduce_dim=64, nprobe=8)
    index.add(entries)
    assert walks_cells(index, 2500) == (kind == 'approx')
    assert not walks_cells(index, 2)
    # 2500 of 3000 admissible: the approximate kind walks its graph with a range selector.
    dist, idx = index.search(queries, 5, max_entry=2500)
    assert np.all(idx < 2500) and np.all(idx >= 0)
    ref_d, ref_i = brute_force(entries[:2500], queries, 5)
    if kind == 'flat':
        np.testing.assert_array_equal(idx, ref_i)
    else:  # queries whose true place is admissible
        has_match = src < 2500
        assert (idx[has_match, 0] == ref_i[has_match, 0]).mean() >= 0.99
    # 2 admissible: both kinds scan them exactly.
    dist, idx = index.search(queries[:2], 3, max_entry=2)
    np.testing.assert_array_equal(idx[:, 2], [-1, -1])
    assert np.all(np.isinf(dist[:, 2])) and set(idx[:, :2].ravel()) <= {0, 1}
    dist, idx = index.search(queries[:2], 3, max_entry=0)
    assert np.all(idx == -1) and np.all(np.isinf(dist))


def test_k_larger_than_index_is_padded():
    """Asking for more neighbours than entries pads with -1 and inf."""
    entries, queries, _ = structured(2, per_place=2, n_queries=3)
    index = SearchIndex(DIM)
    index.add(entries)
    dist, idx = index.search(queries[0], 6)  # one 1-D query
    assert idx.shape == (1, 6) and sorted(idx[0, :4]) == [0, 1, 2, 3]
    assert np.all(idx[0, 4:] == -1) and np.all(np.isinf(dist[0, 4:]))


def test_explicit_training_on_a_sample(data):
    """train(sample) switches to the approximate index before any add."""
    entries, queries, _ = data
    index = SearchIndex(DIM, kind='approx', reduce_dim=64, nprobe=8, retrain_growth=None)
    index.train(entries[::3])
    assert index.is_approximate and index.ntotal == 0
    index.add(entries)
    assert walks_cells(index)
    _, idx = index.search(queries, 1)
    assert (idx[:, 0] == brute_force(entries, queries, 1)[1][:, 0]).mean() >= 0.99
    with pytest.raises(ConfigError, match='already trained'):
        index.train()


def test_retrain_growth_refits_on_the_grown_map(data):
    """retrain_growth=2 refits whenever the index doubled, keeping agreement."""
    entries, queries, _ = data
    index = SearchIndex(DIM, kind='approx', train_size=500, reduce_dim=64, nprobe=8,
                        retrain_growth=2)
    for chunk in np.array_split(entries, 6):
        index.add(chunk)
    assert index._trained_at == 2000 and index.cells == 51  # 500, then refits at 1000, 2000
    assert walks_cells(index)
    _, idx = index.search(queries, 1)
    assert (idx[:, 0] == brute_force(entries, queries, 1)[1][:, 0]).mean() >= 0.99


def test_pca_is_deterministic_and_orthonormal(data):
    """Two PCA fits on the same sample are identical and orthonormal."""
    entries = data[0][:500]
    mean1, comps1 = fit_pca(entries, 16)
    mean2, comps2 = fit_pca(entries, 16)
    np.testing.assert_array_equal(comps1, comps2)
    np.testing.assert_array_equal(mean1, mean2)
    np.testing.assert_allclose(comps1 @ comps1.T, np.eye(16), atol=1e-4)


def test_errors_are_clear():
    """Empty, mismatched, non-finite and invalid inputs raise package errors."""
    index = SearchIndex(DIM)
    with pytest.raises(DatasetError, match='empty index'):
        index.search(np.zeros((1, DIM), np.float32), 1)
    with pytest.raises(IncompatibleArtefactError, match='dimension 10 does not match .* 256'):
        index.add(np.zeros((3, 10), np.float32))
    bad = np.zeros((2, DIM), np.float32)
    bad[1, 5] = np.nan
    with pytest.raises(ActivationError, match='1 of 2 row'):
        index.add(bad)
    index.add(np.ones((1, DIM), np.float32))
    with pytest.raises(IncompatibleArtefactError, match='dimension 12 does not match'):
        index.search(np.zeros((1, 12), np.float32), 1)
    with pytest.raises(ConfigError, match='k must be an integer >= 1, got 0'):
        index.search(np.zeros((1, DIM), np.float32), 0)
    with pytest.raises(ConfigError, match="projection 'svd' is unknown"):
        SearchIndex(DIM, projection='svd')
    with pytest.raises(ConfigError, match="kind 'ivf' is unknown"):
        SearchIndex(DIM, kind='ivf')
    with pytest.raises(ConfigError, match="'flat' SearchIndex has nothing to train"):
        SearchIndex(DIM, kind='flat').train()

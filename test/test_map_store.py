"""Map stores: the same tests on the FAISS map file and on Milvus (embedded milvus-lite)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from vdna_pr_ros.errors import ArtefactFormatError, ConfigError, IncompatibleArtefactError
from vdna_pr_ros.maps.compact import fit_projection
from vdna_pr_ros.maps.milvus_store import milvus_filter, MilvusStore
from vdna_pr_ros.maps.store import FileStore, open_store, parse_uri, StoreFilter

DIM, L = 16, 3
CONFIG = {'method': 'vdna-quantile', 'backbone_id': 'tiny:1', 'seq_len': L, 'bins': 20}
COMPAT = {'method': 'vdna-quantile', 'backbone_id': 'tiny:1'}


@pytest.fixture(params=['file', 'milvus'])
def uri(request, tmp_path: Path) -> str:
    """Return a fresh store location of each backend."""
    return (str(tmp_path / 'map.pt') if request.param == 'file'
            else f'milvus:{tmp_path / "fleet.db"}')


def open_(uri: str, **kw):
    """Open a store of the test settings."""
    args = {'dim': DIM, 'seq_len': L, 'descriptor_config': CONFIG, 'compat': COMPAT, **kw}
    return open_store(uri, **args)


def fill(store, rng: np.random.Generator) -> tuple[np.ndarray, list[int]]:
    """Two robots, two sessions, 20 entries each; robot b has poses."""
    x = rng.standard_normal((40, DIM)).astype(np.float32)
    stamps = np.arange(40 * L, dtype=np.int64).reshape(40, L) * 10
    poses = np.concatenate([rng.normal(size=(20, 3)), np.tile([0, 0, 0, 1.0], (20, 1))], 1)
    ids = store.add(x[:20], stamps[:20], robot='a', session='a-1', source='bag_a')
    ids += store.add(x[20:], stamps[20:], robot='b', session='b-1', poses=poses)
    store.flush()
    return x, ids


def brute(x: np.ndarray, q: np.ndarray, keep: np.ndarray, k: int) -> tuple:
    """Return the exact L2 neighbours among the kept rows (positions, distances)."""
    d = np.linalg.norm(x[None] - q[:, None], axis=2)
    d[:, ~keep] = np.inf
    order = np.argsort(d, axis=1, kind='stable')[:, :k]
    return order, np.take_along_axis(d, order, 1)


def check(store, x, ids, queries, keep, where=None, k=5, reference=None, atol=1e-4):
    """Search the store and compare with the brute-force reference (of ``reference``)."""
    hits = store.search(queries, k, where)
    order, dist = brute(x, queries if reference is None else reference, keep, k)
    for row, o, d in zip(hits, order, dist):
        n = int(np.isfinite(d).sum())
        assert [h.entry for h in row] == [ids[i] for i in o[:n]]
        np.testing.assert_allclose([h.distance for h in row], d[:n], rtol=1e-4, atol=atol)
    return hits


def test_search_matches_exact_l2_with_metadata(uri: str):
    """Unfiltered search returns the exact neighbours with robot, session, stamp and pose."""
    store = open_(uri)
    x, ids = fill(store, np.random.default_rng(0))
    assert len(store) == 40 and len(set(ids)) == 40
    q = x[[2, 25]] + 0.01
    hits = check(store, x, ids, q, np.ones(40, bool))
    a, b = hits[0][0], hits[1][0]
    assert (a.robot, a.session, a.stamp_ns, a.pose) == ('a', 'a-1', (2 * L + L - 1) * 10, None)
    assert (b.robot, b.session) == ('b', 'b-1') and b.pose is not None and b.pose[6] == 1.0
    store.close()


def test_filters_other_robots_and_own_recent_past(uri: str):
    """Robot, session and recent-past filters hide exactly the right entries."""
    store = open_(uri)
    x, ids = fill(store, np.random.default_rng(1))
    q = x[[3, 30]]
    robot_a = np.arange(40) < 20
    check(store, x, ids, q, ~robot_a, StoreFilter(exclude_robots=('a',)))
    check(store, x, ids, q, robot_a, StoreFilter(only_robots=('a', 'nobody')))
    check(store, x, ids, q, ~robot_a, StoreFilter(only_sessions=('b-1',)))
    newest = np.arange(40) * L * 10 + (L - 1) * 10
    recent = robot_a & (newest > 100)
    check(store, x, ids, q, ~recent, StoreFilter(recent_robot='a', newest_ns=100))
    assert store.search(q, 3, StoreFilter(only_robots=('nobody',))) == [[], []]
    store.close()


def test_reopen_keeps_entries_and_rejects_other_settings(uri: str):
    """Entries survive a reopen; other descriptor settings fail with the differing key."""
    store = open_(uri)
    x, ids = fill(store, np.random.default_rng(2))
    store.close()
    again = open_(uri)
    assert len(again) == 40
    check(again, x, ids, x[:2], np.ones(40, bool))
    more = again.add(x[:1] + 5, np.full((1, L), 10**6), robot='c', session='c-1')
    assert more[0] not in ids
    again.close()
    with pytest.raises(IncompatibleArtefactError, match=r"method: store has 'vdna-quantile'"):
        open_(uri, compat={**COMPAT, 'method': 'vdna-pr'})
    with pytest.raises(IncompatibleArtefactError, match='dim: store has 16, this client 8'):
        open_(uri, dim=8)


def test_compact_store_projects_full_descriptors(uri: str):
    """A store opened with a projection takes full descriptors and searches in compact space."""
    rng = np.random.default_rng(3)
    full = rng.standard_normal((60, 40)).astype(np.float32)
    proj = fit_projection(full, DIM, whiten=0.5)
    store = open_(uri, projection=proj)
    ids = store.add(full, np.zeros((60, L), np.int64), robot='a', session='s')
    store.flush()
    compact = proj.apply(full)
    # a compact map file keeps float16 vectors (maps.compact.index_options): atol for that
    check(store, compact, ids, full[:3], np.ones(60, bool), reference=compact[:3], atol=2e-3)
    check(store, compact, ids, compact[:3], np.ones(60, bool), atol=2e-3)
    with pytest.raises(IncompatibleArtefactError, match='dimension 7 does not match'):
        store.add(np.zeros((1, 7)), np.zeros((1, L)), robot='a', session='s')
    store.close()
    with pytest.raises(IncompatibleArtefactError, match='projection_id'):
        open_(uri)  # the same store without its projection


def test_bad_stamps_are_rejected_with_shape(uri: str):
    """Stamps must be one window of L per entry."""
    store = open_(uri)
    with pytest.raises(IncompatibleArtefactError, match=r'expected \(2, 3\)'):
        store.add(np.zeros((2, DIM)), np.zeros((2, 2)), robot='a', session='s')
    store.close()


def test_uri_parsing_and_filter_expression():
    """Plain paths are files; unknown schemes are named; filters become Milvus expressions."""
    assert parse_uri('maps/a.pt') == ('file', 'maps/a.pt', '')
    assert parse_uri('file:maps/a.pt')[:2] == ('file', 'maps/a.pt')
    assert parse_uri('milvus:http://127.0.0.1:19530#fleet') == (
        'milvus', 'http://127.0.0.1:19530', 'fleet')
    with pytest.raises(ConfigError, match="unknown scheme 'qdrant'"):
        parse_uri('qdrant:http://x')
    expr = milvus_filter(StoreFilter(exclude_robots=('r"1',), recent_robot='r2', newest_ns=5))
    assert expr == '(robot not in ["r\\"1"]) and (not (robot == "r2" and stamp_ns > 5))'
    assert FileStore.__mro__[1] is MilvusStore.__mro__[1]


def test_session_records_are_checked_on_reopen(tmp_path: Path):
    """Sessions are recorded; a robot's earlier ones come back; a reused name is refused."""
    uri = f'milvus:{tmp_path / "fleet.db"}'
    store = open_(uri)
    assert store.begin_session('r1', 'r1@1', 'map-a') == []
    store.close()
    again = open_(uri)
    earlier = again.begin_session('r1', 'r1@2', 'map-b')
    assert [(s['robot'], s['session'], s['map_id']) for s in earlier] == [('r1', 'r1@1', 'map-a')]
    assert again.begin_session('r2', 'r2@1') == []  # another robot: not its sessions
    with pytest.raises(IncompatibleArtefactError, match="session 'r1@1' was recorded by robot "
                                                        "'r1', not 'r2'"):
        again.begin_session('r2', 'r1@1')
    assert [s['session'] for s in again.sessions()] == ['r1@1', 'r1@2', 'r2@1']
    again.close()
    assert open_(str(tmp_path / 'map.pt')).begin_session('r1', 'x') == []  # files keep none


def test_a_damaged_store_record_is_one_line_and_never_unpickled(tmp_path: Path):
    """Records are JSON: a pickle (or any non-JSON value) is refused, never executed."""
    import pickle
    marker = tmp_path / 'ran'

    class Payload:
        def __reduce__(self):
            return (open, (str(marker), 'w'))

    uri = f'milvus:{tmp_path / "fleet.db"}'
    store = open_(uri)
    store.client.upsert(store.meta, [{'key': 'record', 'value': pickle.dumps(Payload()).hex(),
                                      'v': [0.0, 0.0]}])
    store.close()
    with pytest.raises(ArtefactFormatError, match="record 'record' .* is not JSON") as err:
        open_(uri)
    assert '\n' not in str(err.value) and not marker.exists()

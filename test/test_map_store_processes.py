"""
Map stores across processes: reopen, racing first opens, a locked embedded file, kill -9.

Every client runs in a process of its own (``store_worker.py``) against the real embedded
engine (milvus-lite in process, a ``.db`` folder) or a real ``milvus-lite server`` process.
"""

from __future__ import annotations

import signal
import subprocess

from milvus_support import MilvusServer, worker, worker_env
import numpy as np
import pytest
from store_worker import DIM, L, open_

from vdna_pr_ros.maps.milvus_store import MilvusStore, StoreLockedError
from vdna_pr_ros.maps.store import parse_uri


def run_worker(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    """Run a worker to its end; fail with its output if it fails."""
    done = subprocess.run(worker(*args), env=worker_env(), capture_output=True, text=True,
                          timeout=timeout)
    assert done.returncode == 0, done.stdout + done.stderr
    return done


def acked(stdout: str) -> dict[int, int]:
    """Return ``{entry id: i}`` of the ``ack`` lines a writer printed."""
    rows = [line.split() for line in stdout.splitlines() if line.startswith('ack ')]
    return {int(r[1]): int(r[2]) for r in rows if len(r) == 3}


def all_rows(store: MilvusStore) -> list[dict]:
    """Return every entry row with all its fields."""
    return store.client.query(store.collection, filter='id >= 0',
                              output_fields=['id', 'vec', 'robot', 'session', 'stamp_ns',
                                             'stamps', 'pose'], consistency_level='Strong')


def check_rows(rows: list[dict], acks: dict[int, int]) -> None:
    """Every row is well formed and every acknowledged entry is there with its values."""
    by_id = {int(r['id']): r for r in rows}
    assert set(acks) <= set(by_id)
    for r in rows:
        vec = np.asarray(r['vec'], np.float32)
        i = int(round(float(vec[0])))
        assert vec.shape == (DIM,) and np.isfinite(vec).all() and not vec[1:].any(), r
        assert list(r['stamps']) == [i, i + 1] and int(r['stamp_ns']) == i + 1, r
        assert r['robot'] == 'w' and r['session'] == 'w-1' and list(r['pose']) == [], r
    for entry, i in acks.items():
        assert int(round(float(by_id[entry]['vec'][0]))) == i


@pytest.fixture
def server(tmp_path):
    """Return a running milvus-lite server over a fresh data folder."""
    srv = MilvusServer(tmp_path / 'milvus', tmp_path / 'milvus.log')
    yield srv
    srv.stop()


def test_embedded_store_reopens_in_a_new_process(tmp_path):
    """A second and third session (processes) find, search and extend the first's entries."""
    uri = f'milvus:{tmp_path / "fleet.db"}'
    acks = acked(run_worker('write', uri, 'w', '6').stdout)
    acks.update({k + 1000: v for k, v in acked(run_worker('write', uri, 'w', '3').stdout).items()})
    store = open_(uri)
    assert len(store) == 9
    hit = store.search(np.eye(1, DIM, dtype=np.float32) * 5, 1)[0][0]
    assert (hit.robot, hit.stamp_ns, hit.distance) == ('w', 6, 0.0)
    assert [s['session'] for s in store.sessions()] == []  # raw clients record no session
    store.close()


def test_server_store_reopens_after_a_server_restart(tmp_path, server):
    """Entries written through a server survive its restart and are searched."""
    acks = acked(run_worker('write', server.uri, 'w', '5').stdout)
    server.stop()
    again = MilvusServer(server.data_dir, server.log)
    try:
        store = open_(again.uri)
        assert len(store) == 5
        check_rows(all_rows(store), acks)
        hit = store.search(np.eye(1, DIM, dtype=np.float32) * 3, 1)[0][0]
        assert hit.stamp_ns == 4 and hit.distance == 0.0
        store.close()
    finally:
        again.stop()


def test_clients_opening_a_fresh_server_store_at_the_same_moment_both_run(tmp_path, server):
    """Ten rounds: two processes open a new collection at one signal; both add their entry."""
    go = tmp_path / 'go'
    go.mkdir()
    logs = [tmp_path / f'{name}.err' for name in ('r1', 'r2')]
    procs = []
    for name, log in zip(('r1', 'r2'), logs):
        with open(log, 'w') as err:
            procs.append(subprocess.Popen(worker('race', server.uri, name, '10', str(go)),
                                          env=worker_env(), stdout=subprocess.PIPE,
                                          stderr=err, text=True))
    try:
        for i in range(10):
            (go / str(i)).touch()
            for proc, log in zip(procs, logs):
                line = proc.stdout.readline()
                assert line == f'round {i} ok\n', line + log.read_text()
        assert [proc.wait(60) for proc in procs] == [0, 0]
    finally:
        for proc in procs:
            proc.kill() if proc.poll() is None else None
    # nothing but the libraries' start-up lines: no traceback, no 'already exists' noise
    for log in logs:
        assert 'Traceback' not in log.read_text() and 'ERROR' not in log.read_text()
    for i in range(10):
        store = open_(f'{server.uri}#race_{i}')
        assert len(store) == 2
        assert sorted(h.robot for h in store.search(np.zeros((1, DIM)), 5)[0]) == ['r1', 'r2']
        store.close()


def test_locked_embedded_store_is_one_line_naming_the_lock(tmp_path):
    """A second process on an open ``.db`` gets StoreLockedError, not pymilvus' traceback."""
    uri = f'milvus:{tmp_path / "fleet.db"}'
    holder = subprocess.Popen(worker('hold', uri), env=worker_env(), stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline() == 'holding\n'
        with pytest.raises(StoreLockedError, match=r'is open in another process .*LOCK') as err:
            open_(uri)
        assert '\n' not in str(err.value)
    finally:
        holder.stdin.close()
        assert holder.wait(60) == 0
    store = open_(uri)  # the lock went with the holder
    assert len(store) == 0
    store.close()


@pytest.mark.parametrize('target', ['embedded', 'server'])
def test_kill_9_during_writes_loses_no_acknowledged_entry(tmp_path, target):
    """SIGKILL the writing engine mid-stream: reopened, every acked row is there, none broken."""
    data = tmp_path / 'fleet.db'
    srv = MilvusServer(data, tmp_path / 'milvus.log') if target == 'server' else None
    uri = srv.uri if srv else f'milvus:{data}'
    with open(tmp_path / 'writer.err', 'w') as err:
        writer = subprocess.Popen(worker('write', uri, 'w', '100000'), env=worker_env(),
                                  stdout=subprocess.PIPE, stderr=err, text=True)
    lines = []
    try:
        while len(lines) < 40:
            line = writer.stdout.readline()
            assert line.startswith('ack '), line + (tmp_path / 'writer.err').read_text()
            lines.append(line)
        (srv.proc if srv else writer).send_signal(signal.SIGKILL)  # the engine dies mid-write
        lines += writer.stdout.read().splitlines(keepends=True)
    finally:
        writer.kill()
        writer.wait(30)
    acks = acked(''.join(lines))
    again = MilvusServer(data, tmp_path / 'milvus.log') if srv else None
    try:
        store = open_(again.uri if again else uri)
        rows = all_rows(store)
        check_rows(rows, acks)
        # at most the one insert in flight when it died may have landed unacknowledged
        assert len(acks) <= len(store) == len(rows) <= len(acks) + 1
        store.close()
    finally:
        if again:
            again.stop()


def test_store_uri_of_a_missing_folder_is_one_line(tmp_path):
    """An embedded store in a folder that does not exist is a ConfigError saying so."""
    scheme, location, _ = parse_uri(f'milvus:{tmp_path / "none" / "fleet.db"}')
    with pytest.raises(Exception, match='does its folder exist') as err:
        MilvusStore(location, 'c', {'dim': DIM, 'seq_len': L, 'compat': {},
                                    'projection_id': ''}, None)
    assert '\n' not in str(err.value)

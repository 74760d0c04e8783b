"""
The Milvus backend of :mod:`vdna_pr_ros.maps.store`: an embedded ``.db`` or a server by URI.

Opening is safe to repeat and to race: each collection is created if missing, indexed if it has
no index and loaded (a collection that a previous session flushed comes back *released*, and
Milvus refuses every query on it until it is loaded). Several clients opening a fresh server
store at once retry the steps another one is doing until it is done (:data:`READY_WAIT_S`).
An embedded ``.db`` folder can be open in one process only (milvus-lite holds a ``flock``);
a second process is told so in one line (:class:`StoreLockedError`).

The ``_meta`` collection keeps the store record (descriptor settings, :func:`check_record`)
and one session record per session that wrote to the store (robot, map id, the record's
digest), which a reopening session checks (:meth:`MilvusStore.begin_session`).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import socket
import time
from typing import Iterator, Sequence

import numpy as np

from vdna_pr_ros.errors import ArtefactFormatError, ConfigError, IncompatibleArtefactError
from vdna_pr_ros.maps.compact import CompactProjection
from vdna_pr_ros.maps.store_base import check_record, Hit, MapStore, StoreFilter

LOG = logging.getLogger(__name__)
#: Seconds a client waits for another one that is creating / indexing / loading a collection.
READY_WAIT_S = 60.0
#: Third-party loggers whose start-up noise says nothing to the user (their errors are
#: re-raised here as one line): milvus-lite logs a refused lock with a traceback, grpc every
#: call the embedded server does not implement, pymilvus every failed call (with a traceback)
#: before raising it, e.g. the "already exists" of a create that another client won.
QUIET_LOGGERS = ('milvus_lite.server_manager', 'grpc._server', 'pymilvus.decorators')


class StoreLockedError(ConfigError):
    """An embedded store folder is held open by another process."""


class _Captured(logging.Handler):
    """Keep the records of a logger instead of printing them."""

    def __init__(self) -> None:
        super().__init__(logging.DEBUG)
        self.records: list[logging.LogRecord] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record)


@contextlib.contextmanager
def quiet_third_party() -> Iterator[_Captured]:
    """Collect (not print) what :data:`QUIET_LOGGERS` log while the block runs."""
    handler = _Captured()
    loggers = [logging.getLogger(name) for name in QUIET_LOGGERS]
    saved = [(lg.propagate, lg.handlers[:]) for lg in loggers]
    for lg in loggers:
        lg.handlers, lg.propagate = [handler], False
    try:
        yield handler
    finally:
        for lg, (propagate, handlers) in zip(loggers, saved):
            lg.handlers, lg.propagate = handlers, propagate


def _lock_error(handler: _Captured) -> BaseException | None:
    """Return milvus-lite's refused-lock error among the captured records, if any."""
    for record in handler.records:
        err = record.exc_info[1] if record.exc_info else None
        while err is not None:
            if type(err).__name__ == 'DataDirLockedError':
                return err
            err = err.__cause__ or err.__context__
    return None


def connect(uri: str):
    """Return a MilvusClient for ``uri``; a locked embedded folder raises StoreLockedError."""
    try:
        from pymilvus import MilvusClient
    except ImportError as err:
        raise ConfigError(f'map store {uri!r} needs pymilvus (pip install -r '
                          f'requirements.txt): {err}') from err
    with quiet_third_party() as captured:
        try:
            return MilvusClient(uri=uri)
        except Exception as err:  # pymilvus raises its own hierarchy and grpc errors
            if _lock_error(captured) is not None:
                raise StoreLockedError(
                    f'map store {uri!r} is open in another process (milvus-lite locks '
                    f'{os.path.join(uri, "LOCK")!r}): stop that process, or share one store '
                    'between processes through a server (milvus-lite server --data-dir DIR '
                    '--port 19530, then milvus:http://HOST:19530)') from err
            hint = ('is the server running?' if uri.startswith(('http', 'tcp', 'grpc', 'unix'))
                    else 'does its folder exist and is it writable?')
            raise ConfigError(f'cannot open the Milvus map store {uri!r} '
                              f'({type(err).__name__}: {err}); {hint}') from err


def record_digest(record: dict) -> str:
    """Return a short digest of a store record (what a session record names)."""
    text = json.dumps(record, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _one_line(err: BaseException) -> str:
    return ' '.join(f'{type(err).__name__}: {err}'.split())


def _string_list(values: Sequence[str]) -> str:
    return '[' + ', '.join(json.dumps(str(v)) for v in values) + ']'


def milvus_filter(where: StoreFilter | None) -> str:
    """Return the Milvus boolean expression of a filter ('' = everything)."""
    if where is None:
        return ''
    terms = []
    if where.only_robots:
        terms.append(f'robot in {_string_list(where.only_robots)}')
    if where.exclude_robots:
        terms.append(f'robot not in {_string_list(where.exclude_robots)}')
    if where.only_sessions:
        terms.append(f'session in {_string_list(where.only_sessions)}')
    if where.recent_robot and where.newest_ns is not None:
        terms.append(f'not (robot == {json.dumps(where.recent_robot)} and '
                     f'stamp_ns > {int(where.newest_ns)})')
    return ' and '.join(f'({t})' for t in terms)


class MilvusStore(MapStore):
    """A Milvus collection (embedded milvus-lite file, or a server by URI)."""

    #: Milvus' L2 metric returns squared distances; FLAT keeps the file backend's exactness.
    INDEX = {'index_type': 'FLAT', 'metric_type': 'L2'}

    def __init__(self, uri: str, collection: str, record: dict,
                 projection: CompactProjection | None) -> None:
        """Connect, create/load the collections (idempotently), check the stored settings."""
        super().__init__(record['dim'], record['seq_len'], projection)
        self.uri, self.collection, self.record = uri, collection, record
        self.meta = f'{collection}_meta'
        self.client = connect(uri)
        with quiet_third_party():
            self._ready(self.collection, *self._entry_schema(record))
            self._ready(self.meta, *self._meta_schema())
        self._check_or_write_record(record)

    # -- opening ----------------------------------------------------------------------------
    def _entry_schema(self, record: dict):
        from pymilvus import DataType, MilvusClient

        schema = MilvusClient.create_schema(auto_id=True)
        schema.add_field('id', DataType.INT64, is_primary=True)
        schema.add_field('vec', DataType.FLOAT_VECTOR, dim=record['dim'])
        for name in ('robot', 'session', 'source'):
            schema.add_field(name, DataType.VARCHAR, max_length=512)
        schema.add_field('stamp_ns', DataType.INT64)
        schema.add_field('stamps', DataType.ARRAY, element_type=DataType.INT64,
                         max_capacity=record['seq_len'])
        schema.add_field('pose', DataType.ARRAY, element_type=DataType.DOUBLE, max_capacity=7)
        index = self.client.prepare_index_params()
        index.add_index('vec', **self.INDEX)
        return schema, index

    def _meta_schema(self):
        from pymilvus import DataType, MilvusClient

        meta = MilvusClient.create_schema(auto_id=False)
        meta.add_field('key', DataType.VARCHAR, is_primary=True, max_length=64)
        meta.add_field('value', DataType.VARCHAR, max_length=65535)
        meta.add_field('v', DataType.FLOAT_VECTOR, dim=2)  # Milvus needs a vector field
        index = self.client.prepare_index_params()
        index.add_index('v', **self.INDEX)
        return meta, index

    def _ready(self, name: str, schema, index) -> None:
        """Create, index and load ``name`` as needed; retry what a racing client is doing."""
        deadline = time.monotonic() + READY_WAIT_S
        while True:
            try:
                if not self.client.has_collection(name):
                    self.client.create_collection(name, schema=schema)
                if not self.client.list_indexes(name):
                    # sync=False: waiting calls AllocTimestamp, which milvus-lite lacks
                    self.client.create_index(name, index, sync=False)
                self.client.load_collection(name)
                return
            except Exception as err:  # "already exists", "index not found", ... from a race
                if time.monotonic() > deadline:
                    raise ConfigError(f'map store {self.uri!r}: collection {name!r} did not '
                                      f'become ready in {READY_WAIT_S:.0f} s '
                                      f'({_one_line(err)})') from err
                LOG.debug('collection %s not ready yet (%s); retrying', name, err)
                time.sleep(0.2)

    def _meta_rows(self, expr: str) -> list[dict]:
        return self.client.query(self.meta, filter=expr, output_fields=['key', 'value'],
                                 consistency_level='Strong')

    def _decode(self, row: dict) -> dict:
        """Read one JSON store record (records are never pickles); one line when damaged."""
        try:
            value = json.loads(row['value'])
        except (TypeError, ValueError) as err:
            raise ArtefactFormatError(
                f'map store {self.uri!r}: record {row.get("key")!r} of collection '
                f'{self.meta!r} is not JSON ({type(err).__name__}: {err}); the store is '
                'damaged: remove that record or use another collection') from err
        if not isinstance(value, dict):
            raise ArtefactFormatError(f'map store {self.uri!r}: record {row.get("key")!r} '
                                      f'holds {type(value).__name__}, expected a JSON object')
        return value

    def _put_meta(self, key: str, value: dict) -> None:
        self.client.upsert(self.meta, [{'key': key, 'value': json.dumps(value),
                                        'v': [0.0, 0.0]}])

    def _check_or_write_record(self, record: dict) -> None:
        where = f'Milvus collection {self.collection!r} at {self.uri}'
        rows = self._meta_rows('key == "record"')
        if not rows:
            self._put_meta('record', record)
            # two first clients race: the record that stayed must be this client's too
            rows = self._meta_rows('key == "record"')
        for row in rows:
            check_record(self._decode(row), record, where)

    # -- sessions ---------------------------------------------------------------------------
    def sessions(self) -> list[dict]:
        """Return the session records of the store (every robot's), oldest first."""
        rows = self._meta_rows('key like "session:%"')
        found = [self._decode(r) for r in rows]
        return sorted(found, key=lambda s: s.get('opened_ns', 0))

    def begin_session(self, robot: str, session: str, map_id: str = '') -> list[dict]:
        """
        Record this session (robot, map id, settings digest); return the robot's earlier ones.

        A session name already recorded for another robot, or with other settings, is refused:
        its entries would be filtered (own recent past) as if they were this robot's.
        """
        digest = record_digest(self.record)
        mine = {'robot': robot, 'session': session, 'map_id': map_id, 'record': digest,
                'host': socket.gethostname(), 'pid': os.getpid(), 'opened_ns': time.time_ns()}
        earlier = self.sessions()
        for old in earlier:
            if old.get('session') != session:
                continue
            if old.get('robot') != robot:
                raise IncompatibleArtefactError(
                    f'map store {self.uri!r}: session {session!r} was recorded by robot '
                    f'{old.get("robot")!r}, not {robot!r}; give this node its own '
                    'node.session_id (or leave it empty for robot + start time)')
            if old.get('record') != digest:
                raise IncompatibleArtefactError(
                    f'map store {self.uri!r}: session {session!r} was recorded with other '
                    f'descriptor settings (digest {old.get("record")} vs {digest})')
        self._put_meta('session:' + hashlib.sha256(session.encode()).hexdigest()[:24], mine)
        return [s for s in earlier if s.get('robot') == robot and s.get('session') != session]

    # -- entries ----------------------------------------------------------------------------
    def add(self, descriptors, stamps_ns, *, robot, session, poses=None, source=''):
        """Insert rows (see MapStore.add); the engine assigns the ids."""
        x = self.prepare(descriptors, 'store descriptors')
        stamps = self._stamps(stamps_ns, len(x))
        pose = np.full((len(x), 7), np.nan) if poses is None else np.asarray(poses, np.float64)
        rows = [{'vec': v, 'robot': str(robot), 'session': str(session), 'source': str(source),
                 'stamp_ns': int(s[-1]), 'stamps': [int(t) for t in s],
                 'pose': [float(p) for p in pr] if np.isfinite(pr[:3]).all() else []}
                for v, s, pr in zip(x, stamps, pose)]
        result = self.client.insert(self.collection, rows)
        return [int(i) for i in result['ids']]

    def search(self, queries, k, where=None):
        """Search on the engine, filtered by an expression (see MapStore.search)."""
        q = self.prepare(queries, 'queries')
        found = self.client.search(
            self.collection, data=list(q), limit=int(k),
            filter=milvus_filter(where), anns_field='vec',
            output_fields=['robot', 'session', 'stamp_ns', 'pose'],
            search_params={'metric_type': 'L2'}, consistency_level='Strong')
        out = []
        for hits in found:
            row = []
            for hit in hits:
                ent = hit['entity']
                pose = tuple(float(v) for v in ent['pose']) if ent.get('pose') else None
                row.append(Hit(int(hit['id']), float(np.sqrt(max(hit['distance'], 0.0))),
                               ent['robot'], ent['session'], int(ent['stamp_ns']), pose))
            out.append(row)
        return out

    def __len__(self) -> int:
        """Return the number of entries (a strongly consistent count)."""
        rows = self.client.query(self.collection, filter='', output_fields=['count(*)'],
                                 consistency_level='Strong')
        return int(rows[0]['count(*)'])

    def flush(self) -> None:
        """Seal the written rows into indexed segments."""
        self.client.flush(self.collection)
        self.client.flush(self.meta)

    def close(self) -> None:
        """Flush and disconnect."""
        self.flush()
        self.client.close()

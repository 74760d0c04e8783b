"""Open ROS 1 / ROS 2 bags with rosbags, pick topics, and turn reader failures into SourceError."""

from __future__ import annotations

from collections.abc import Collection, Iterator
import functools
import os
from pathlib import Path
from typing import Any

from rosbags.highlevel import AnyReader
from rosbags.typesys import get_types_from_msg, get_typestore, Stores

from vdna_pr_ros.errors import DecodeError, SourceError, VdnaPrError
from vdna_pr_ros.io.images import decode_error

ROS2_SUFFIXES = ('.db3', '.mcap')
#: Frame magic of zstd. A CDR message starts with its encapsulation (00 01 00 00 / 00 00 ...),
#: so a message that starts with this was compressed per message by the recorder.
ZSTD_MAGIC = b'\x28\xb5\x2f\xfd'


def _zstd() -> Any:
    try:
        from compression import zstd  # Python 3.14
    except ImportError:
        from backports import zstd  # rosbags' own dependency before 3.14
    return zstd


def unpack_message(raw: Any, source: str) -> Any:
    """
    Return a message's CDR bytes, decompressing a per-message zstd frame.

    A bag recorded with ``--compression-mode message`` says so in its metadata.yaml, and
    rosbags then decompresses; a bare .db3/.mcap of such a bag has lost that file, and its
    messages arrive here still compressed.
    """
    if bytes(raw[:4]) != ZSTD_MAGIC:
        return raw
    try:
        return _zstd().decompress(bytes(raw))
    except Exception as err:  # zstd raises its own error type (and ImportError without it)
        raise SourceError(
            f'{source}: the messages are compressed (zstd, per message) and cannot be '
            f'decompressed here ({type(err).__name__}: {err}); pass the bag folder with its '
            'metadata.yaml instead of the bare storage file') from err


def canonical_msgtype(name: str) -> str:
    """Return ``pkg/msg/Type`` for the ROS 1 style ``pkg/Type`` (other names unchanged)."""
    parts = str(name).strip().split('/')
    if len(parts) == 2 and all(parts):
        return f'{parts[0]}/msg/{parts[1]}'
    return str(name).strip()


def _canonical_connections(connections: list[Any]) -> None:
    connections[:] = [c._replace(msgtype=canonical_msgtype(c.msgtype)) for c in connections]


def _open_canonical(reader: Any) -> None:
    """
    Open a rosbags ROS 2 reader, then spell its message types ``pkg/msg/Type``.

    Several recorders and converters write ``sensor_msgs/Image`` into a ROS 2 bag. rosbags
    matches definitions by the stored name while opening, so the renaming comes after: the
    reader's own table and every storage file's table are renamed alike, so that message
    filtering (which compares the two) and the typestore (which registers definitions under
    ``pkg/msg/Type``) agree.
    """
    type(reader).open(reader)
    storage = reader.storage
    for table in [storage] + list(getattr(storage, 'storages', [])):
        _canonical_connections(table.connections)


class _Reader(AnyReader):
    """AnyReader that accepts both spellings of message type names in ROS 2 bags."""

    def __init__(self, paths: list[Path], **kwargs: Any) -> None:
        super().__init__(paths, **kwargs)
        if self.is2:
            for reader in self.readers:
                reader.open = functools.partial(_open_canonical, reader)


#: The project's interface package: its .msg files define the node's messages for rosbags.
MSGS_PACKAGE = 'vdna_pr_msgs'


def msg_folder() -> Path | None:
    """
    Return the folder of ``vdna_pr_msgs``' .msg files (None: neither built nor checked out).

    The source checkout's ``vdna_pr_msgs/msg`` first, else ``share/vdna_pr_msgs/msg`` of each
    AMENT_PREFIX_PATH entry (an installed or colcon-built package).
    """
    roots = [Path(__file__).resolve().parents[2] / MSGS_PACKAGE / 'msg']
    roots += [Path(p) / 'share' / MSGS_PACKAGE / 'msg'
              for p in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep) if p]
    return next((r for r in roots if any(r.glob('*.msg'))), None)


def project_types(folder: Path | None = None) -> dict:
    """Return the rosbags definitions of the ``vdna_pr_msgs`` messages, from their .msg text."""
    folder = msg_folder() if folder is None else folder
    types: dict = {}
    for path in sorted(folder.glob('*.msg')) if folder is not None else []:
        types.update(get_types_from_msg(path.read_text(), f'{MSGS_PACKAGE}/msg/{path.stem}'))
    return types


@functools.lru_cache(maxsize=None)
def typestore(store: str = 'ROS2_JAZZY') -> Any:
    """
    Return a shared rosbags typestore, by ``Stores`` member name (default ROS2_JAZZY).

    It also knows the node's own messages (:func:`project_types`), so bags recorded from its
    topics read without the definitions that rosbag2 may store beside them.
    """
    store = get_typestore(getattr(Stores, store))
    store.register(project_types())
    return store


def bag_paths(path: str | Path) -> list[Path] | None:
    """
    Return what AnyReader should open for ``path``, or None if it is not a bag.

    A ``.db3``/``.mcap`` file that its folder's ``metadata.yaml`` lists opens the whole folder
    (all split files); a bare storage file is read on its own.
    """
    path = Path(path)
    if path.is_dir():
        return [path] if (path / 'metadata.yaml').is_file() else None
    if path.suffix == '.bag':
        return [path]
    if path.suffix in ROS2_SUFFIXES:
        meta = path.parent / 'metadata.yaml'
        if meta.is_file() and path.name in meta.read_text(errors='replace'):
            return [path.parent]
        return [path]
    return None


def header_stamp_ns(msg: Any, fallback_ns: int) -> int:
    """Return a message's header stamp in ns, or ``fallback_ns`` when it is zero or absent."""
    stamp = getattr(getattr(msg, 'header', None), 'stamp', None)
    if stamp is None:
        return int(fallback_ns)
    ns = int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)
    return ns if ns != 0 else int(fallback_ns)


def _describe(topics: dict[str, tuple[str, int]]) -> str:
    return ', '.join(f'{t!r} ({m}, {n} msgs)' for t, (m, n) in sorted(topics.items())) or 'none'


class Bag:
    """An open bag: topic table, topic picking, and message iteration with wrapped errors."""

    def __init__(self, path: str | Path) -> None:
        """Open the bag at ``path`` (a ROS 2 folder or storage file, or a ROS 1 ``.bag``)."""
        self.path = Path(path)
        paths = bag_paths(self.path)
        if paths is None:
            raise SourceError(
                f'{str(self.path)!r} is not a bag: expected a ROS 2 bag folder (with '
                f'metadata.yaml), a .db3/.mcap file, or a ROS 1 .bag file')
        self.kind = 'rosbag1' if paths[0].suffix == '.bag' else 'rosbag2'
        try:
            self.reader = _Reader(paths, default_typestore=typestore())
            self.reader.open()
        except VdnaPrError:
            raise
        except Exception as err:  # rosbags, sqlite3, struct and OSError all signal bad files
            raise SourceError(
                f'cannot read bag {str(self.path)!r} ({type(err).__name__}: {err}); expected '
                f'a complete, readable {self.kind} recording') from err
        self.topics = {name: (info.msgtype or '?', int(info.msgcount))
                       for name, info in self.reader.topics.items()}

    def close(self) -> None:
        """Close the underlying reader."""
        if self.reader.stack is not None:
            self.reader.close()

    def __enter__(self) -> Bag:
        """Return the open bag."""
        return self

    def __exit__(self, *exc: object) -> None:
        """Close the bag."""
        self.close()

    def pick_topic(self, topic: str | None, msgtypes: Collection[str],
                   what: str) -> tuple[str, str]:
        """Return ``(topic, msgtype)``: the named topic, or the only one of ``msgtypes``."""
        wanted = {t: v for t, v in self.topics.items() if v[0] in msgtypes}
        if topic is not None:
            if topic not in self.topics:
                raise SourceError(
                    f'{str(self.path)!r} has no topic {topic!r}; available topics: '
                    f'{_describe(self.topics)}')
            if topic not in wanted:
                raise SourceError(
                    f'{str(self.path)!r}: topic {topic!r} is a {self.topics[topic][0]}; '
                    f'supported {what} types: {", ".join(sorted(msgtypes))}; {what} topics '
                    f'found: {_describe(wanted)}')
            return topic, wanted[topic][0]
        if len(wanted) == 1:
            topic = next(iter(wanted))
            return topic, wanted[topic][0]
        if not wanted:
            raise SourceError(
                f'{str(self.path)!r} has no {what} topic; supported {what} types: '
                f'{", ".join(sorted(msgtypes))}; topics found: {_describe(self.topics)}')
        raise SourceError(
            f'{str(self.path)!r} has {len(wanted)} {what} topics, choose one with topic=...: '
            f'{_describe(wanted)}')

    def raw_messages(self, topic: str) -> Iterator[tuple[int, int, Any]]:
        """Yield ``(n, receive_ns, rawdata)`` of one topic; a damaged bag raises SourceError."""
        conns = [c for c in self.reader.connections if c.topic == topic]
        n = 0
        try:
            for _, recv_ns, raw in self.reader.messages(connections=conns):
                yield n, int(recv_ns), unpack_message(raw, f'bag {str(self.path)!r}')
                n += 1
        except VdnaPrError:
            raise
        except Exception as err:  # damaged chunks surface from deep inside rosbags
            raise SourceError(
                f'bag {str(self.path)!r} is truncated or damaged: reading {topic!r} failed after '
                f'{n} messages ({type(err).__name__}: {err})') from err

    def deserialize(self, raw: Any, msgtype: str, source: str) -> Any:
        """Deserialize one message; a bad one raises DecodeError (reason 'deserialize')."""
        try:
            return self.reader.deserialize(raw, msgtype)
        except Exception as err:  # rosbags raises several types for malformed payloads
            raise decode_error(
                'deserialize', f'{source}: cannot deserialize {msgtype} ({err})') from err

    def messages(self, topic: str) -> Iterator[tuple[int, int, Any]]:
        """Yield ``(n, receive_ns, message)``; a message that cannot be read raises SourceError."""
        msgtype = self.topics[topic][0]
        for n, recv_ns, raw in self.raw_messages(topic):
            try:
                yield n, recv_ns, self.deserialize(raw, msgtype, f'{self.path}:{topic}#{n}')
            except DecodeError as err:
                raise SourceError(str(err)) from err


def open_bag(path: str | Path) -> Bag:
    """Open a bag (usable as a context manager)."""
    return Bag(path)


def list_topics(path: str | Path, msgtypes: Collection[str]) -> dict[str, tuple[str, int]]:
    """Return ``{topic: (msgtype, count)}`` for the topics of ``path`` whose type is wanted."""
    with open_bag(path) as bag:
        return {t: v for t, v in bag.topics.items() if v[0] in msgtypes}

"""Write image (and odometry) bags with rosbags, for tests and the synthetic-route demo."""

from __future__ import annotations

from collections.abc import Iterable, Sequence
import os
from pathlib import Path
import shutil
import tempfile
from typing import Any

import numpy as np
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer as Writer2

from vdna_pr_ros.errors import SourceError
from vdna_pr_ros.io.bagio import typestore
from vdna_pr_ros.io.images import encode_compressed, encode_raw

STORAGES = ('sqlite3', 'mcap', 'ros1')
IMAGE = 'sensor_msgs/msg/Image'
COMPRESSED = 'sensor_msgs/msg/CompressedImage'
ODOMETRY = 'nav_msgs/msg/Odometry'
Pose = tuple[int, Sequence[float], Sequence[float]]


class _Messages:
    """Builds messages from one typestore (ROS 2 Jazzy, or ROS 1 Noetic for .bag files)."""

    def __init__(self, store: Any, ros1: bool) -> None:
        self.store, self.ros1, self.t = store, ros1, store.types
        self.seq: dict[str, int] = {}

    def header(self, stamp_ns: int, frame_id: str) -> Any:
        stamp = self.t['builtin_interfaces/msg/Time'](
            sec=int(stamp_ns // 1_000_000_000), nanosec=int(stamp_ns % 1_000_000_000))
        if not self.ros1:
            return self.t['std_msgs/msg/Header'](stamp=stamp, frame_id=frame_id)
        # ROS 1 numbers messages per publisher; one publisher per frame_id here.
        self.seq[frame_id] = seq = self.seq.get(frame_id, -1) + 1
        return self.t['std_msgs/msg/Header'](seq=seq, stamp=stamp, frame_id=frame_id)

    def image(self, stamp_ns: int, rgb: np.ndarray, frame_id: str, compressed: bool,
              encoding: str, fmt: str) -> Any:
        header = self.header(stamp_ns, frame_id)
        if compressed:
            data = np.frombuffer(encode_compressed(rgb, fmt), np.uint8)
            return self.t[COMPRESSED](header=header, format=fmt, data=data)
        step, data = encode_raw(rgb, encoding)
        return self.t[IMAGE](header=header, height=rgb.shape[0], width=rgb.shape[1],
                             encoding=encoding, is_bigendian=0, step=step,
                             data=np.frombuffer(data, np.uint8))

    def odometry(self, stamp_ns: int, xyz: Sequence[float], quat: Sequence[float]) -> Any:
        t = self.t
        vec = t['geometry_msgs/msg/Vector3']
        pose = t['geometry_msgs/msg/Pose'](
            position=t['geometry_msgs/msg/Point'](*map(float, xyz)),
            orientation=t['geometry_msgs/msg/Quaternion'](*map(float, quat)))
        twist = t['geometry_msgs/msg/Twist'](linear=vec(0.0, 0.0, 0.0), angular=vec(0.0, 0.0, 0.0))
        return t[ODOMETRY](
            header=self.header(stamp_ns, 'odom'), child_frame_id='base_link',
            pose=t['geometry_msgs/msg/PoseWithCovariance'](pose=pose, covariance=np.zeros(36)),
            twist=t['geometry_msgs/msg/TwistWithCovariance'](
                twist=twist, covariance=np.zeros(36)))

    def serialize(self, msg: Any) -> Any:
        if self.ros1:
            return self.store.serialize_ros1(msg, msg.__msgtype__)
        return self.store.serialize_cdr(msg, msg.__msgtype__)


def _open_writer(path: Path, storage: str, zstd_messages: bool = False) -> Any:
    if storage == 'ros1':
        return Writer1(path)
    plugin = StoragePlugin.MCAP if storage == 'mcap' else StoragePlugin.SQLITE3
    writer = Writer2(path, version=Writer2.VERSION_LATEST, storage_plugin=plugin)
    if zstd_messages:  # as `ros2 bag record --compression-mode message` writes them
        writer.set_compression(CompressionMode.MESSAGE, CompressionFormat.ZSTD)
    return writer


def _add_connection(writer: Any, topic: str, msgtype: str, store: Any,
                    short_names: bool) -> Any:
    if not short_names:
        return writer.add_connection(topic, msgtype, typestore=store)
    # The ROS 1 spelling (pkg/Type) that some recorders and converters write into ROS 2 bags.
    msgdef, _ = store.generate_msgdef(msgtype, ros_version=2)
    return writer.add_connection(topic, msgtype.replace('/msg/', '/'), msgdef=msgdef,
                                 rihs01=store.hash_rihs01(msgtype))


def _write(path: Path, frames: Iterable[tuple[int, np.ndarray]], topic: str, compressed: bool,
           storage: str, encoding: str, frame_id: str, poses: list[Pose], pose_topic: str,
           fmt: str, short_names: bool = False, zstd_messages: bool = False) -> int:
    ros1 = storage == 'ros1'
    store = typestore('ROS1_NOETIC' if ros1 else 'ROS2_JAZZY')
    build = _Messages(store, ros1)
    short_names = short_names and not ros1
    count = 0
    with _open_writer(path, storage, zstd_messages) as writer:
        img_conn = _add_connection(writer, topic, COMPRESSED if compressed else IMAGE, store,
                                   short_names)
        odo_conn = _add_connection(writer, pose_topic, ODOMETRY, store,
                                   short_names) if poses else None
        pending = iter(poses)
        nxt = next(pending, None)
        for item in frames:
            stamp_ns, rgb = item[0], item[1]
            # Interleave odometry in time order, as a recorder would.
            while nxt is not None and nxt[0] <= stamp_ns:
                writer.write(odo_conn, int(nxt[0]), build.serialize(build.odometry(*nxt)))
                nxt = next(pending, None)
            msg = build.image(int(stamp_ns), rgb, frame_id, compressed,
                              item[2] if len(item) > 2 else encoding, fmt)
            writer.write(img_conn, int(stamp_ns), build.serialize(msg))
            count += 1
        while nxt is not None:
            writer.write(odo_conn, int(nxt[0]), build.serialize(build.odometry(*nxt)))
            nxt = next(pending, None)
    return count


def write_image_bag(path: str | Path, frames: Iterable[tuple[int, np.ndarray]],
                    topic: str | None = None, compressed: bool = False,
                    storage: str = 'sqlite3', encoding: str = 'rgb8', frame_id: str = 'camera',
                    poses: Iterable[Pose] | None = None, *, pose_topic: str = '/odom',
                    fmt: str = 'jpeg', overwrite: bool = False,
                    short_type_names: bool = False, zstd_messages: bool = False) -> int:
    """
    Write ``(stamp_ns, rgb)`` frames as an image bag; return the number of frames written.

    A frame given as ``(stamp_ns, rgb, encoding)`` is written in its own raw encoding.

    ``storage``: 'sqlite3' or 'mcap' (a ROS 2 bag folder at ``path``) or 'ros1' (a ``.bag``
    file, written with the ROS 1 Noetic typestore so that its definitions and MD5 sums are
    genuine ROS 1). Images are ``sensor_msgs/Image`` in ``encoding`` or, when ``compressed``,
    ``sensor_msgs/CompressedImage`` in ``fmt`` ('jpeg'/'png'); ``topic`` defaults to
    ``/camera/image_raw`` (``/camera/image_raw/compressed`` when compressed). ``poses``
    ``(stamp_ns, xyz, quat_xyzw)`` go to ``pose_topic`` as ``nav_msgs/Odometry``. Receive
    time = header stamp. The bag appears at ``path`` only once complete.
    ``short_type_names`` writes the types of a ROS 2 bag as ``sensor_msgs/Image`` (the ROS 1
    spelling some recorders and converters use) instead of ``sensor_msgs/msg/Image``.
    ``zstd_messages`` compresses each message with zstd (ROS 2; metadata.yaml says so).
    """
    if storage not in STORAGES:
        raise SourceError(f'unknown bag storage {storage!r}; expected one of {STORAGES}')
    path = Path(path)
    if (storage == 'ros1') != (path.suffix == '.bag'):
        raise SourceError(
            f'{str(path)!r}: a ROS 1 bag path ends with .bag and only ROS 1 bags do '
            f'(storage {storage!r})')
    if path.exists() and not overwrite:
        raise SourceError(f'{str(path)!r} exists already; remove it or pass overwrite=True')
    if topic is None:
        topic = '/camera/image_raw/compressed' if compressed else '/camera/image_raw'
    pose_list = sorted(poses or [], key=lambda p: p[0])
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp_dir = Path(tempfile.mkdtemp(prefix=f'.{path.name}.', dir=path.parent))
    try:
        count = _write(tmp_dir / path.name, frames, topic, compressed, storage, encoding,
                       frame_id, pose_list, pose_topic, fmt, short_type_names, zstd_messages)
        if path.is_dir():
            shutil.rmtree(path)
        elif path.exists():
            path.unlink()
        os.replace(tmp_dir / path.name, path)
    finally:
        shutil.rmtree(tmp_dir, ignore_errors=True)
    return count

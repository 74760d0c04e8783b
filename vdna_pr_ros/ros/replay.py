"""
Replay a bag's images into a running node over DDS and collect its candidates.

Used by the demo (``vdna-pr-demo``), the benchmark and the cross-process tests: messages are
read from the bag as stored (the CDR bytes rosbag2 recorded) and published by a real rclpy
publisher at a controlled rate, while subscribers gather ``~/candidates``
(``vdna_pr_msgs/PlaceCandidates``, turned back into candidates documents),
``~/loop_closures`` and ``/diagnostics`` in a background executor. This module only talks
DDS: the node is started by :mod:`vdna_pr_ros.ros.launcher` and what comes back is scored by
:mod:`vdna_pr_ros.evaluation.live`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
import subprocess
import threading
import time
from typing import Any, Callable, Sequence

import numpy as np
import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import QoSHistoryPolicy, QoSProfile, QoSReliabilityPolicy
from rclpy.signals import SignalHandlerOptions

from vdna_pr_ros.errors import SourceError
from vdna_pr_ros.io import bagio
from vdna_pr_ros.io.sources import IMAGE_TYPES
from vdna_pr_ros.ros import candidates as cand
from vdna_pr_ros.ros import messages, typed_messages
from vdna_pr_ros.ros.interfaces import LoopClosure, PlaceCandidates


@dataclass
class BagImages:
    """The image messages of one bag topic, deserialized into rclpy messages, in bag order."""

    topic: str
    msgtype: str
    messages: list[Any]
    stamps_ns: list[int]
    #: The bag's receive time of each message (the order odometry is interleaved in).
    receive_ns: list[int] = field(default_factory=list)

    @property
    def transport(self) -> str:
        """``raw`` or ``compressed`` (the node's ``node.image_transport``)."""
        return 'compressed' if self.msgtype.endswith('CompressedImage') else 'raw'


def read_bag_images(path: str | Path, topic: str | None = None,
                    limit: int | None = None) -> BagImages:
    """Read the image messages of ``topic`` (the only image topic when None) from a bag."""
    with bagio.open_bag(path) as bag:
        topic, msgtype = bag.pick_topic(topic, IMAGE_TYPES, 'image')
        msgs, stamps, received = [], [], []
        for n, recv_ns, raw in bag.raw_messages(topic):
            if limit is not None and n >= limit:
                break
            try:
                msg = messages.from_bag(raw, msgtype)
            except Exception as err:  # rclpy raises plain exceptions for bad CDR
                raise SourceError(f'{path}: message {n} of {topic!r} is not a valid {msgtype} '
                                  f'({err})') from err
            msgs.append(msg)
            stamps.append(messages.time_to_ns(msg.header.stamp) or recv_ns)
            received.append(recv_ns)
    if not msgs:
        raise SourceError(f'{path}: topic {topic!r} holds no messages')
    return BagImages(topic, msgtype, msgs, stamps, received)


class Pacer:
    """An absolute schedule at ``rate_hz`` (no drift): message ``i`` leaves at ``i / rate``."""

    def __init__(self, rate_hz: float) -> None:
        """Start the schedule now."""
        if not rate_hz > 0:
            raise ValueError(f'replay rate must be > 0 Hz, got {rate_hz!r}')
        self.period = 1.0 / rate_hz
        self.t0 = self.start = time.monotonic()

    def wait(self, i: int) -> None:
        """Sleep until message ``i`` is due."""
        delay = self.start + i * self.period - time.monotonic()
        if delay > 0:
            time.sleep(delay)

    def restart(self, i: int) -> None:
        """Make message ``i`` due now (after a wait outside the schedule)."""
        self.start = time.monotonic() - i * self.period

    def elapsed(self) -> float:
        """Return the seconds since the schedule began."""
        return time.monotonic() - self.t0


def reliable(depth: int) -> QoSProfile:
    """Reliable, keep-last ``depth`` QoS (matches any subscriber or publisher QoS)."""
    return QoSProfile(history=QoSHistoryPolicy.KEEP_LAST, depth=depth,
                      reliability=QoSReliabilityPolicy.RELIABLE)


def await_subscriber(publisher: Any, timeout: float,
                     process: subprocess.Popen | None = None) -> bool:
    """
    Wait up to ``timeout`` s for a subscriber of ``publisher``'s topic (False: none came).

    Raises RuntimeError when ``process`` (the node) exits first.
    """
    deadline = time.monotonic() + timeout
    while publisher.get_subscription_count() == 0:
        if process is not None and process.poll() is not None:
            raise RuntimeError(f'the node exited with code {process.returncode} before '
                               'subscribing to the image topic')
        if time.monotonic() > deadline:
            return False
        time.sleep(0.05)
    time.sleep(0.3)  # let the subscriber's other endpoints (its reliable outputs) match too
    return True


class ContextNode:
    """An rclpy node on a context of its own, so several can live in one process."""

    def __init__(self, name: str, domain_id: int | None = None) -> None:
        """Create the node (``domain_id`` None: ROS_DOMAIN_ID)."""
        self.context = Context()
        kwargs = {} if domain_id is None else {'domain_id': int(domain_id)}
        rclpy.init(context=self.context, signal_handler_options=SignalHandlerOptions.NO,
                   **kwargs)
        self.node = rclpy.create_node(name, context=self.context)

    def close(self) -> None:
        """Destroy the node and shut its context down."""
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


class Inbox:
    """What the node sends back: its candidates documents, loop closures, /diagnostics."""

    def __init__(self) -> None:
        """Start empty; ``on_candidates(doc)`` (optional) is called for each document."""
        self.docs: list[dict] = []
        self.arrivals: list[float] = []
        self.invalid: list[str] = []
        #: The ``vdna_pr_msgs/LoopClosure`` messages, in arrival order.
        self.closures: list[Any] = []
        self.diagnostics: list[dict[str, str]] = []
        self.on_candidates: Callable[[dict], None] | None = None
        self._lock = threading.Lock()

    def _on_candidates(self, msg: Any) -> None:
        arrival = time.time()
        try:
            doc = cand.validate(typed_messages.document_from(msg))
        except ValueError as err:
            with self._lock:
                self.invalid.append(str(err))
            return
        with self._lock:
            self.docs.append(doc)
            self.arrivals.append(arrival)
        if self.on_candidates is not None:
            self.on_candidates(doc)

    def _on_closure(self, msg: Any) -> None:
        with self._lock:
            self.closures.append(msg)

    def _on_diagnostics(self, msg: Any) -> None:
        with self._lock:
            self.diagnostics.append(messages.diagnostic_values(msg))

    def wait_for_docs(self, count: int, timeout: float) -> bool:
        """Wait until ``count`` candidate documents arrived (True) or ``timeout`` s passed."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self._lock:
                if len(self.docs) >= count:
                    return True
            time.sleep(0.05)
        return False

    def wait_quiet(self, quiet_s: float, timeout: float) -> None:
        """Wait until no candidates arrived for ``quiet_s`` seconds (or ``timeout``)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self._lock:
                last = self.arrivals[-1] if self.arrivals else 0.0
            if time.time() - last >= quiet_s:
                return
            time.sleep(0.05)


class LiveClient(ContextNode, Inbox):
    """A publisher of images and a subscriber of the node's outputs, in this process."""

    def __init__(self, image_topic: str, transport: str, node_name: str = '/vpr_node',
                 domain_id: int | None = None, name: str = 'vpr_replay') -> None:
        """Create the client node on its own context (``domain_id`` None: ROS_DOMAIN_ID)."""
        ContextNode.__init__(self, name, domain_id)
        Inbox.__init__(self)
        self.publisher = self.node.create_publisher(messages.IMAGE_CLASSES[transport],
                                                    image_topic, reliable(10))
        self.node.create_subscription(PlaceCandidates,
                                      f'{node_name}/candidates', self._on_candidates,
                                      reliable(1000))
        self.node.create_subscription(LoopClosure, f'{node_name}/loop_closures',
                                      self._on_closure, reliable(1000))
        self.node.create_subscription(messages.DiagnosticArray, '/diagnostics',
                                      self._on_diagnostics, 10)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def collect(self, msg_class: Any, topic: str, depth: int = 100) -> list:
        """Subscribe to ``topic`` and return the list its messages are appended to."""
        got: list = []
        self.node.create_subscription(msg_class, topic, got.append, reliable(depth))
        return got

    def _spin(self) -> None:
        try:
            self.executor.spin()
        except Exception:  # the context was shut down under the executor
            pass

    def wait_for_node(self, process: subprocess.Popen | None = None,
                      timeout: float = 120.0) -> None:
        """Block until the node subscribes to the image topic (it does so once ready)."""
        if not await_subscriber(self.publisher, timeout, process):
            raise TimeoutError(f'no subscriber on {self.publisher.topic_name} after '
                               f'{timeout} s')

    def publish(self, msg: Any, stamp_ns: int | None = None) -> None:
        """Publish one image message, restamped when ``stamp_ns`` is given."""
        if stamp_ns is not None:
            msg.header.stamp = messages.ns_to_time(stamp_ns)
        self.publisher.publish(msg)

    def play(self, msgs: Sequence[Any], rate_hz: float, restamp: bool = False,
             stamp_offset_ns: int = 0, on_sent: Callable[[int, int], None] | None = None,
             lockstep_after: int | None = None, lockstep_timeout: float = 10.0) -> float:
        """
        Publish ``msgs`` at ``rate_hz`` (absolute schedule, no drift); return seconds taken.

        ``restamp`` replaces each header stamp with the wall-clock time of publication (for
        end-to-end latency); otherwise ``stamp_offset_ns`` is added to the recorded stamp.
        ``on_sent(i, stamp_ns)`` is called after each message. With ``lockstep_after`` = L - 1,
        every message from the L-th on waits (up to ``lockstep_timeout`` s) for the node's
        next candidates document, so a slow machine slows the replay instead of dropping frames.
        """
        pace = Pacer(rate_hz)
        for i, msg in enumerate(msgs):
            pace.wait(i)
            stamp = time.time_ns() if restamp else messages.time_to_ns(msg.header.stamp) \
                + stamp_offset_ns
            original = msg.header.stamp
            before = len(self.docs)
            self.publish(msg, stamp)
            msg.header.stamp = original
            if on_sent is not None:
                on_sent(i, stamp)
            if lockstep_after is not None and i >= lockstep_after:
                self.wait_for_docs(before + 1, lockstep_timeout)
                pace.restart(i + 1)
        return pace.elapsed()

    def call(self, srv_type: Any, name: str, request: Any, timeout: float = 30.0) -> Any:
        """Call a service of the node and return the response (raises TimeoutError)."""
        client = self.node.create_client(srv_type, name)
        try:
            if not client.wait_for_service(timeout_sec=timeout):
                raise TimeoutError(f'service {name} is not available')
            future = client.call_async(request)
            deadline = time.monotonic() + timeout
            while not future.done():
                if time.monotonic() > deadline:
                    raise TimeoutError(f'service {name} did not answer in {timeout} s')
                time.sleep(0.02)
            return future.result()
        finally:
            self.node.destroy_client(client)

    def close(self) -> None:
        """Stop spinning and shut the client's context down."""
        self.executor.shutdown(timeout_sec=2.0)
        ContextNode.close(self)
        self._thread.join(timeout=5.0)


# -- playing a bag onto DDS (vdna-pr-play) ---------------------------------------------------
@dataclass
class BagPlayback:
    """A bag's image messages and, in receive order between them, its odometry messages."""

    images: BagImages
    odom_topic: str
    #: (number of images sent before it, message) for each odometry message.
    odometry: list[tuple[int, Any]]


def read_playback(path: str | Path, topic: str | None = None, odom_topic: str | None = None,
                  with_odometry: bool = True) -> BagPlayback:
    """Read an image topic and (``odom_topic`` or the only Odometry topic) of a bag."""
    images = read_bag_images(path, topic)
    odometry: list[tuple[int, Any]] = []
    chosen = ''
    if with_odometry:
        with bagio.open_bag(path) as bag:
            found = {t for t, (m, _) in bag.topics.items() if m == 'nav_msgs/msg/Odometry'}
            if odom_topic is not None or len(found) == 1:
                chosen, msgtype = bag.pick_topic(odom_topic, ('nav_msgs/msg/Odometry',),
                                                 'odometry')
                recv = np.asarray(images.receive_ns, np.int64)
                for _, recv_ns, raw in bag.raw_messages(chosen):
                    before = int(np.searchsorted(recv, recv_ns, side='right'))
                    odometry.append((before, messages.from_bag(raw, msgtype)))
    return BagPlayback(images, chosen, odometry)


class BagPlayer(ContextNode):
    """Publishes a :class:`BagPlayback` with the recorded stamps, paced by image rate."""

    def __init__(self, playback: BagPlayback, domain_id: int | None = None,
                 name: str = 'vdna_pr_play') -> None:
        """Create a node with one reliable publisher per topic (matches any subscriber QoS)."""
        super().__init__(name, domain_id)
        self.playback = playback
        images = playback.images
        self.image_pub = self.node.create_publisher(messages.IMAGE_CLASSES[images.transport],
                                                    images.topic, reliable(10))
        self.odom_pub = self.node.create_publisher(messages.Odometry, playback.odom_topic,
                                                   reliable(10)) if playback.odom_topic else None

    def wait_for_subscriber(self, timeout: float) -> bool:
        """Wait up to ``timeout`` s for a subscriber of the image topic."""
        return await_subscriber(self.image_pub, timeout)

    def play(self, rate_hz: float, on_sent: Callable[[int, int], None] | None = None) -> float:
        """Publish every message once at ``rate_hz`` images per second; return seconds taken."""
        pace = Pacer(rate_hz)
        odometry = self.playback.odometry
        j = 0
        for i, msg in enumerate(self.playback.images.messages):
            pace.wait(i)
            while j < len(odometry) and odometry[j][0] <= i:
                self.odom_pub.publish(odometry[j][1])
                j += 1
            self.image_pub.publish(msg)
            if on_sent is not None:
                on_sent(i, messages.time_to_ns(msg.header.stamp))
        for _, msg in odometry[j:]:
            self.odom_pub.publish(msg)
        return pace.elapsed()

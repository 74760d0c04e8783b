"""
Replay a bag's images into a running node over DDS and collect its candidates.

Used by the demo (``vdna-pr-demo``), the benchmark and the cross-process tests: messages are
read from the bag as stored (the CDR bytes rosbag2 recorded) and published by a real rclpy
publisher at a controlled rate, while a subscriber gathers ``~/candidates`` and
``/diagnostics`` in a background executor.
"""

from __future__ import annotations

from dataclasses import dataclass, field
import json
import os
from pathlib import Path
import subprocess
import sys
import threading
import time
from typing import Any, Callable, Sequence

import numpy as np
import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import QoSHistoryPolicy, QoSProfile, QoSReliabilityPolicy
from rclpy.signals import SignalHandlerOptions

from vdna_pr_ros.errors import DatasetError, SourceError
from vdna_pr_ros.evaluation import (GroundTruth, gt_from_frame_tolerance, recall_at_n,
                                    RecallResult, window_ground_truth)
from vdna_pr_ros.io import bagio
from vdna_pr_ros.io.sources import IMAGE_TYPES
from vdna_pr_ros.ros import candidates as cand
from vdna_pr_ros.ros import messages

#: Environment that keeps DDS traffic on this machine (shared memory, localhost discovery).
LOCAL_DDS = {'FASTDDS_BUILTIN_TRANSPORTS': 'SHM', 'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST'}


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


def dds_env(domain_id: int, base: dict | None = None) -> dict:
    """Environment for a child process on ``domain_id`` with local-only DDS."""
    env = dict(os.environ if base is None else base)
    env.update(LOCAL_DDS)
    env['ROS_DOMAIN_ID'] = str(int(domain_id))
    return env


def node_command(params_file: str | Path | None = None, overrides: dict | None = None,
                 executable: str | None = None) -> list[str]:
    """Command line that starts the node (``python -m`` unless an executable is given)."""
    cmd = [executable] if executable else [sys.executable, '-m', 'vdna_pr_ros.ros.vpr_node']
    cmd.append('--ros-args')
    if params_file:
        cmd += ['--params-file', str(params_file)]
    for key, value in (overrides or {}).items():
        if isinstance(value, bool):
            value = 'true' if value else 'false'
        elif isinstance(value, str):
            value = json.dumps(value)  # a YAML string even when it looks like a number
        cmd += ['-p', f'{key}:={value}']
    return cmd


def start_node(cmd: Sequence[str], domain_id: int, log_path: str | Path,
               cwd: str | Path | None = None) -> subprocess.Popen:
    """Start the node as a child process logging to ``log_path``."""
    log = open(log_path, 'wb')
    env = dds_env(domain_id)
    env.setdefault('PYTHONUNBUFFERED', '1')
    try:
        return subprocess.Popen(list(cmd), stdout=log, stderr=subprocess.STDOUT, env=env,
                                cwd=cwd)
    finally:
        log.close()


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


class LiveClient:
    """A publisher of images and a subscriber of the node's outputs, in this process."""

    def __init__(self, image_topic: str, transport: str, node_name: str = '/vpr_node',
                 domain_id: int | None = None, name: str = 'vpr_replay') -> None:
        """Create the client node on its own context (``domain_id`` None: ROS_DOMAIN_ID)."""
        self.context = Context()
        kwargs = {} if domain_id is None else {'domain_id': int(domain_id)}
        rclpy.init(context=self.context, signal_handler_options=SignalHandlerOptions.NO,
                   **kwargs)
        self.node = rclpy.create_node(name, context=self.context)
        reliable = QoSProfile(history=QoSHistoryPolicy.KEEP_LAST, depth=10,
                              reliability=QoSReliabilityPolicy.RELIABLE)
        self.publisher = self.node.create_publisher(messages.IMAGE_CLASSES[transport],
                                                    image_topic, reliable)
        self.docs: list[dict] = []
        self.arrivals: list[float] = []
        self.invalid: list[str] = []
        self.diagnostics: list[dict[str, str]] = []
        self.on_candidates: Callable[[dict], None] | None = None
        self._lock = threading.Lock()
        deep = QoSProfile(history=QoSHistoryPolicy.KEEP_LAST, depth=1000,
                          reliability=QoSReliabilityPolicy.RELIABLE)
        self.node.create_subscription(messages.String, f'{node_name}/candidates',
                                      self._on_candidates, deep)
        self.node.create_subscription(messages.DiagnosticArray, '/diagnostics',
                                      self._on_diagnostics, 10)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def collect(self, msg_class: Any, topic: str, depth: int = 100) -> list:
        """Subscribe to ``topic`` and return the list its messages are appended to."""
        got: list = []
        qos = QoSProfile(history=QoSHistoryPolicy.KEEP_LAST, depth=depth,
                         reliability=QoSReliabilityPolicy.RELIABLE)
        self.node.create_subscription(msg_class, topic, got.append, qos)
        return got

    def _spin(self) -> None:
        try:
            self.executor.spin()
        except Exception:  # the context was shut down under the executor
            pass

    def _on_candidates(self, msg: Any) -> None:
        arrival = time.time()
        try:
            doc = cand.parse(msg.data)
        except ValueError as err:
            with self._lock:
                self.invalid.append(str(err))
            return
        with self._lock:
            self.docs.append(doc)
            self.arrivals.append(arrival)
        if self.on_candidates is not None:
            self.on_candidates(doc)

    def _on_diagnostics(self, msg: Any) -> None:
        with self._lock:
            self.diagnostics.append(messages.diagnostic_values(msg))

    def wait_for_node(self, process: subprocess.Popen | None = None,
                      timeout: float = 120.0) -> None:
        """Block until the node subscribes to the image topic (it does so once ready)."""
        deadline = time.monotonic() + timeout
        while self.publisher.get_subscription_count() == 0:
            if process is not None and process.poll() is not None:
                raise RuntimeError(f'the node exited with code {process.returncode} before '
                                   'subscribing to the image topic')
            if time.monotonic() > deadline:
                raise TimeoutError(f'no subscriber on {self.publisher.topic_name} after '
                                   f'{timeout} s')
            time.sleep(0.05)
        time.sleep(0.3)  # let the reliable candidates subscription match too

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
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)
        self._thread.join(timeout=5.0)


# -- scoring a live run ---------------------------------------------------------------------
def ranked_entries(docs: Sequence[dict], k: int) -> np.ndarray:
    """Return (queries, k) entry numbers of the documents' candidates, padded with -1."""
    out = np.full((len(docs), k), -1, np.int64)
    for row, doc in enumerate(docs):
        entries = [c['entry'] for c in doc['candidates'][:k]]
        out[row, :len(entries)] = entries
    return out


def _query_windows(docs: Sequence[dict], frame_of: dict[int, int], full: bool) -> np.ndarray:
    """(docs, L) replayed frame numbers of each document's window (-1: not replayed)."""
    if not full:
        return np.array([[frame_of.get(d['header']['stamp_ns'], -1)] for d in docs], np.int64)
    rows = [[frame_of.get(s, -1) for s in d['window']['stamps_ns']] for d in docs]
    out = np.full((len(rows), max(len(r) for r in rows)), -1, np.int64)
    for i, row in enumerate(rows):
        out[i, :len(row)] = row
    return out


def live_ground_truth(docs: Sequence[dict], frame_of: dict[int, int], map_frames: np.ndarray,
                      tolerance: int | None,
                      frame_gt: GroundTruth | None = None) -> tuple[list[dict], GroundTruth]:
    """
    Window ground truth of the live documents whose stamp was replayed, and those documents.

    ``map_frames`` (entries, L), a map's ``frame_indices``: a map entry is a positive when any
    of its frames is within ``tolerance`` frames (or, given ``frame_gt`` over replayed query
    frames x map frames, is a positive) of any frame of the query window, the rule of
    ``vdna-pr-eval``. A 1-D array of newest frames compares newest frames only.
    """
    docs = [d for d in docs if d['header']['stamp_ns'] in frame_of]
    if not docs:
        raise DatasetError('no candidates document matches a replayed stamp')
    map_windows = np.asarray(map_frames, np.int64)
    full = map_windows.ndim == 2
    map_windows = map_windows if full else map_windows[:, None]
    query_windows = _query_windows(docs, frame_of, full)
    if frame_gt is None:
        n_query, n_map = max(frame_of.values()) + 1, int(map_windows.max()) + 1
        frame_gt = gt_from_frame_tolerance(np.arange(n_query), np.arange(n_map), tolerance,
                                           report=False)
    return docs, window_ground_truth(frame_gt, query_windows, map_windows)


def live_recall(docs: Sequence[dict], frame_of: dict[int, int], map_frames: np.ndarray,
                tolerance: int | None, ns: Sequence[int] = (1, 5, 10),
                frame_gt: GroundTruth | None = None) -> RecallResult:
    """Recall@N of the live documents (ground truth: :func:`live_ground_truth`)."""
    docs, gt = live_ground_truth(docs, frame_of, map_frames, tolerance, frame_gt)
    return recall_at_n(ranked_entries(docs, max(ns)), gt, ns=ns)


def describe_doc(doc: dict, frame_of: dict[int, int], map_frames: np.ndarray,
                 tolerance: int | None, frame_gt: GroundTruth | None = None) -> str:
    """One line per candidates document, for printing live (correct: as live_ground_truth)."""
    q = frame_of.get(doc['header']['stamp_ns'], -1)
    if not doc['candidates']:
        return f'query frame {q:4d}: no searchable entry yet'
    best = doc['candidates'][0]
    entry_frames = np.atleast_1d(np.asarray(map_frames)[best['entry']])
    query = _query_windows([doc], frame_of, np.ndim(map_frames) == 2)[0]
    query = query[query >= 0]
    if frame_gt is not None:
        q_all, m_all = np.meshgrid(query, entry_frames, indexing='ij')
        ok = 'correct' if frame_gt.contains(q_all, m_all).any() else 'WRONG'
    elif tolerance is not None:
        near = np.abs(query[:, None] - entry_frames[None, :]) <= tolerance
        ok = 'correct' if near.any() else 'WRONG'
    else:
        ok = ''
    flag = 'accepted' if best['accepted'] else 'rejected'
    dist = best['distance'] if best['distance'] is not None else float('nan')
    return (f'query frame {q:4d} -> map frame {int(entry_frames[-1]):4d} (entry '
            f'{best["entry"]:4d}) d={dist:.4f} seq={best["sequence_score"]:.3f} '
            f'ratio={doc["acceptance"]["ratio"]:.3f} {flag:8s} {ok:7s} '
            f'{doc["latency_ms"]["total"]:7.1f} ms')


def summarise(client: LiveClient, frame_of: dict[int, int], map_frames: np.ndarray,
              tolerance: int | None, took_s: float, sent: int, rate_hz: float,
              frame_gt: GroundTruth | None = None, ground_truth: str = '') -> dict:
    """Recall@N, acceptance, latency and the node's own counters of a live run."""
    docs = list(client.docs)
    out = {'sent': sent, 'rate_hz': rate_hz, 'replay_s': round(took_s, 2),
           'windows': len(docs), 'invalid_documents': len(client.invalid),
           'tolerance_frames': tolerance,
           'ground_truth': ground_truth or (f'+-{tolerance} frames' if tolerance is not None
                                            else '')}
    if docs:
        total = np.array([d['latency_ms']['total'] for d in docs])
        out['latency_ms'] = {'p50': float(np.percentile(total, 50)),
                             'p95': float(np.percentile(total, 95))}
    if client.diagnostics:
        diag = client.diagnostics[-1]
        out['node'] = {key: diag.get(key) for key in (
            'received', 'processed', 'dropped_frames', 'rejected_messages', 'map_size',
            'window_resets_gap', 'window_resets_backwards')}
    if not docs or (tolerance is None and frame_gt is None):
        return out
    scored, gt = live_ground_truth(docs, frame_of, map_frames, tolerance, frame_gt)
    ns = (1, 5, 10)
    out['recall'] = recall_at_n(ranked_entries(scored, max(ns)), gt, ns=ns).to_dict()
    rows = [i for i, d in enumerate(scored) if d['candidates']]
    best = [scored[i]['candidates'][0] for i in rows]
    correct = gt.contains(np.array(rows, np.int64), np.array([b['entry'] for b in best],
                                                             np.int64)) if rows else []
    accepted = [bool(c) for b, c in zip(best, correct) if b['accepted']]
    out['accepted'] = len(accepted)
    out['accepted_precision'] = float(np.mean(accepted)) if accepted else None
    if any(scored[i]['verification']['enabled'] for i in rows):
        # what a SLAM back-end adds: accepted and geometrically verified (the document's rule)
        trusted = [bool(c) for i, b, c in zip(rows, best, correct)
                   if b['accepted'] and scored[i]['verification']['verified']]
        out['verified_accepted'] = len(trusted)
        out['verified_precision'] = float(np.mean(trusted)) if trusted else None
    ok = np.zeros(len(scored), bool)
    ok[rows] = np.asarray(correct, bool)
    out.update(_precision(scored, ok & gt.has_positive, gt.has_positive))
    return out


def _precision(docs: list[dict], correct: np.ndarray, has_positive: np.ndarray) -> dict:
    """Recall at the operating point and at 100 % precision over the acceptance ratio."""
    from vdna_pr_ros.evaluation.precision import recall_at_precision
    if not has_positive.any():
        return {}
    ratio = np.array([d['acceptance']['ratio'] for d in docs])
    accepted = np.array([d['accepted'] for d in docs])
    recall100, _ = recall_at_precision(ratio, correct, has_positive, 1.0)
    return {'accepted_recall': float((accepted & correct).sum() / has_positive.sum()),
            'accepted_fraction': float(accepted.mean()),
            'recall_at_100_precision': recall100}


def format_summary(summary: dict) -> str:
    """Format the readable end-of-run report."""
    lines = [f'== live run: {summary.get("label", "")}',
             f'sent {summary["sent"]} frames at {summary["rate_hz"]:g} Hz in '
             f'{summary["replay_s"]} s; {summary["windows"]} candidate documents received']
    if 'recall' in summary:
        rec = summary['recall']['all_queries']
        pct = {n: 100 * rec[n] for n in ('1', '5', '10')}
        lines.append(f'live Recall@1 {pct["1"]:.1f}  Recall@5 {pct["5"]:.1f}  Recall@10 '
                     f'{pct["10"]:.1f}  (% of {summary["recall"]["num_queries"]} query windows, '
                     f'{summary["ground_truth"]})')
        prec = summary['accepted_precision']
        lines.append(f'accepted {summary["accepted"]} best matches'
                     + (f', {100 * prec:.1f} % of them correct' if prec is not None else ''))
        if 'verified_accepted' in summary:
            vprec = summary['verified_precision']
            lines.append(f'accepted and verified (loop closures to use) '
                         f'{summary["verified_accepted"]}'
                         + (f', {100 * vprec:.1f} % of them correct' if vprec is not None
                            else ''))
        if 'recall_at_100_precision' in summary:
            lines.append(f'accepted {100 * summary["accepted_fraction"]:.1f} % of the windows '
                         f'(recall {100 * summary["accepted_recall"]:.1f}); recall at 100 % '
                         f'precision {100 * summary["recall_at_100_precision"]:.1f} (sweeping '
                         'the acceptance ratio)')
    elif summary['windows']:
        lines.append('no ground truth given: no recall (see --tolerance-frames, --radius-m, '
                     '--gt-npy, --gt-csv)')
    if 'latency_ms' in summary:
        lat = summary['latency_ms']
        lines.append(f'latency (message in -> candidates out) p50 {lat["p50"]:.1f} ms, '
                     f'p95 {lat["p95"]:.1f} ms')
    if 'node' in summary:
        lines.append('node: ' + ', '.join(f'{k} {v}' for k, v in summary['node'].items()))
    return '\n'.join(lines)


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


class BagPlayer:
    """Publishes a :class:`BagPlayback` with the recorded stamps, paced by image rate."""

    def __init__(self, playback: BagPlayback, domain_id: int | None = None,
                 name: str = 'vdna_pr_play') -> None:
        """Create a node with one reliable publisher per topic (matches any subscriber QoS)."""
        self.playback = playback
        self.context = Context()
        kwargs = {} if domain_id is None else {'domain_id': int(domain_id)}
        rclpy.init(context=self.context, signal_handler_options=SignalHandlerOptions.NO,
                   **kwargs)
        self.node = rclpy.create_node(name, context=self.context)
        qos = QoSProfile(history=QoSHistoryPolicy.KEEP_LAST, depth=10,
                         reliability=QoSReliabilityPolicy.RELIABLE)
        images = playback.images
        self.image_pub = self.node.create_publisher(messages.IMAGE_CLASSES[images.transport],
                                                    images.topic, qos)
        self.odom_pub = self.node.create_publisher(messages.Odometry, playback.odom_topic,
                                                   qos) if playback.odom_topic else None

    def wait_for_subscriber(self, timeout: float) -> bool:
        """Wait up to ``timeout`` s for a subscriber of the image topic."""
        deadline = time.monotonic() + timeout
        while self.image_pub.get_subscription_count() == 0:
            if time.monotonic() > deadline:
                return False
            time.sleep(0.05)
        time.sleep(0.3)  # discovery of the subscriber's other endpoints
        return True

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

    def close(self) -> None:
        """Destroy the node and shut its context down."""
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)

"""
``ros2 run vdna_pr_ros vpr_node``: live loop-closure candidates from a camera topic.

Topics
    subscribes ``node.image_topic`` (``sensor_msgs/Image`` or ``CompressedImage``, see
    ``node.image_transport``) and optionally ``node.odom_topic`` (``nav_msgs/Odometry``);
    publishes ``~/candidates`` (``std_msgs/String``, JSON, see
    :mod:`vdna_pr_ros.ros.candidates`), ``~/candidate_poses`` (``geometry_msgs/PoseArray``),
    ``~/match_image`` (``sensor_msgs/Image``, when ``node.publish_match_image``) and
    ``/diagnostics`` (``diagnostic_msgs/DiagnosticArray``).
Services
    ``~/save_map`` and ``~/reset_window`` (``std_srvs/Trigger``), ``~/enable_adding``
    (``std_srvs/SetBool``).

The image callback decodes the message and leaves it in a newest-only slot; a backbone thread
runs the backbone (and binning) on the newest frame and hands it to the worker thread, which
runs the window, descriptor, search and publishing in stamp order while the backbone thread
goes on with the next frame (``node.pipeline_threads`` 2; with 1 the worker does both). The
hand-off holds one frame, so a slow pipeline drops stale frames in the inbound slot (counted)
instead of building a queue. Geometric verification (``verify.*``) runs on a third thread
with its own newest-only slot: the worker hands it each window's candidates and goes on with
the next frame; a window the verifier had no time for is published by the worker with its
candidates ``skipped``. Intrinsics for relative poses come from ``verify.camera_info_topic``
(``sensor_msgs/CameraInfo``) or ``verify.fx/fy/cx/cy``.
"""

from __future__ import annotations

from collections import deque
import dataclasses
from dataclasses import dataclass
import logging
import queue
import sys
import threading
import time
from typing import Any

import cv2
import numpy as np
from rcl_interfaces.msg import SetParametersResult
import rclpy
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import (
    qos_profile_sensor_data, QoSHistoryPolicy, QoSProfile, QoSReliabilityPolicy)
from rclpy.signals import SignalHandlerOptions
from std_srvs.srv import SetBool, Trigger

from vdna_pr_ros import signals
from vdna_pr_ros.artefacts import check_output_path
from vdna_pr_ros.errors import ActivationError, DecodeError, VdnaPrError
from vdna_pr_ros.pipeline.arrivals import ArrivalMonitor
from vdna_pr_ros.pipeline.live import LivePipeline, Result
from vdna_pr_ros.pipeline.live_map import backup_path, MapOverwriteError, rescue_path
from vdna_pr_ros.pipeline.streaming import LatestSlot, StageTimer
from vdna_pr_ros.ros import candidates as cand
from vdna_pr_ros.ros import messages, params
from vdna_pr_ros.verification import (
    FeatureCache, Intrinsics, PairResult, QueryFrames, SKIPPED)

#: Frames whose stage timings feed the latency percentiles in /diagnostics.
LATENCY_WINDOW = 200
#: Seconds between two log lines about the same kind of problem.
LOG_PERIOD_S = 10.0
#: Odometry messages kept to look up the pose of a frame by stamp.
ODOM_KEEP = 500
#: An odometry pose further than this from a frame's stamp is not used (ns).
ODOM_MAX_GAP_NS = 1_000_000_000
#: Seconds after creation during which discovery may still reveal a namesake node (model
#: loading usually covers it; discovery on a loaded machine took over 1.5 s).
NAMESAKE_WAIT_S = 3.0


class DuplicateNodeError(VdnaPrError):
    """Another node with this node's fully qualified name is on the graph."""


@dataclass
class Inbound:
    """A decoded frame waiting for the worker."""

    rgb: np.ndarray
    stamp_ns: int
    frame_id: str
    received: float  # time.monotonic() at the start of the callback
    decoded: float   # time.monotonic() once decoded
    decode_s: float


@dataclass
class Encoded:
    """A frame through the backbone, waiting for the worker."""

    item: Inbound
    frame: Any
    timer: StageTimer


@dataclass
class VerifyJob:
    """A processed window waiting for geometric verification."""

    item: Inbound
    result: Result
    map_info: dict
    thumb: np.ndarray | None
    timer: StageTimer
    #: The claimed query frames newest first, ``(stamp_ns, RGB or None when no longer held)``,
    #: and each candidate's claimed map frames.
    frames: list
    pairs: list
    #: The node's frame-key generation when the job was made (see VprNode._forget_frames).
    generation: int = 0


class RateLimitedLog:
    """Log the first problem of each kind at once, then at most one summary per period."""

    def __init__(self, logger: Any, period_s: float = LOG_PERIOD_S) -> None:
        """Wrap an rclpy logger."""
        self._logger = logger
        self._period = period_s
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}
        self._lock = threading.Lock()

    def warn(self, kind: str, text: str) -> None:
        """Log ``text`` unless ``kind`` was logged less than a period ago (then count it)."""
        now = time.monotonic()
        with self._lock:
            if now - self._last.get(kind, -1e18) < self._period:
                self._suppressed[kind] = self._suppressed.get(kind, 0) + 1
                return
            self._last[kind] = now
            hidden = self._suppressed.pop(kind, 0)
        extra = f' ({hidden} more like this since the last report)' if hidden else ''
        self._logger.warning(f'{text}{extra}')


class Stats:
    """Counters and recent stage timings for /diagnostics (updated from several threads)."""

    def __init__(self) -> None:
        """Start every counter at zero."""
        self.lock = threading.Lock()
        self.received = 0
        self.processed = 0
        self.windows = 0
        self.throttled = 0
        self.rejected: dict[str, int] = {}
        self.added = 0
        self.verified = 0
        self.verify_skipped = 0
        self.latency: deque[dict] = deque(maxlen=LATENCY_WINDOW)
        self._last = (time.monotonic(), 0, 0)

    def reject(self, reason: str) -> None:
        """Count one rejected message."""
        with self.lock:
            self.rejected[reason] = self.rejected.get(reason, 0) + 1

    def rates(self) -> tuple[float, float]:
        """Input and processed frames per second since the previous call."""
        now = time.monotonic()
        with self.lock:
            then, received, processed = self._last
            self._last = (now, self.received, self.processed)
        dt = max(now - then, 1e-9)
        return (self.received - received) / dt, (self.processed - processed) / dt

    def percentiles(self) -> dict[str, float]:
        """p50/p95 in ms of every stage over the recent frames."""
        with self.lock:
            rows = list(self.latency)
        out = {}
        for stage in sorted({k for row in rows for k in row}):
            values = np.array([row[stage] for row in rows if stage in row]) * 1e3
            out[f'latency_{stage}_p50_ms'] = float(np.percentile(values, 50))
            out[f'latency_{stage}_p95_ms'] = float(np.percentile(values, 95))
        return out


class VprNode(Node):
    """The place-recognition node (see the module docstring for its interface)."""

    def __init__(self, **kwargs: Any) -> None:
        """Declare parameters, load map and model (raising VdnaPrError), then start."""
        # Undeclared names reach the validation callback, which names them in its reason.
        super().__init__('vpr_node', allow_undeclared_parameters=True, **kwargs)
        created = time.monotonic()
        self.cfg = params.declare(self)
        unknown = params.unknown_overrides(self)
        if unknown:
            self.get_logger().warning(f'ignoring unknown parameter(s): {unknown}')
        if not self.cfg.node.robot_id:  # map store entries: this node's namespace and name
            self.cfg = dataclasses.replace(self.cfg, node=dataclasses.replace(
                self.cfg.node, robot_id=self.get_fully_qualified_name()))
        node = self.cfg.node
        if node.save_map_on_shutdown:  # before loading anything: a session must be savable
            check_output_path(node.save_map_on_shutdown, 'node.save_map_on_shutdown')
        self.log = RateLimitedLog(self.get_logger())
        self.stats = Stats()
        self.pipeline = LivePipeline(self.cfg)
        self.pipeline.warm_up()
        self._check_namesake(created)
        self._warn_foreign_save_path()
        self._lock = threading.RLock()  # the pipeline and the map
        self._slot = LatestSlot()
        self._last_stamp: int | None = None
        self._odom: deque[tuple[int, np.ndarray]] = deque(maxlen=ODOM_KEEP)
        self._odom_lock = threading.Lock()
        self._create_interfaces()
        self.add_on_set_parameters_callback(self._validate_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)
        self._stop = threading.Event()
        self._worker = threading.Thread(target=self._work, name='vpr_worker', daemon=True)
        self._handoff: queue.Queue[Encoded] = queue.Queue(maxsize=1)
        self._encoder_thread = None
        if node.pipeline_threads > 1:
            self._encoder_thread = threading.Thread(target=self._encode_work,
                                                    name='vpr_backbone', daemon=True)
        self._verify_slot = LatestSlot()
        # The window's images (RGB kept by reference) and, on the verifier's thread, the local
        # features of the claimed frames: a candidate also claims its sequence's earlier
        # windows (up to D + L - 1 frames), whose images are gone but whose features stay
        # cached (each window's newest frame is described when that window is verified).
        seq_len = self.pipeline.cfg.vdna.seq_len
        self._recent: deque[tuple[int, np.ndarray]] = deque(maxlen=seq_len)
        self._query_features = FeatureCache(self.pipeline.cfg.matching.sequence_length
                                            + 2 * seq_len)
        self._intrinsics: Intrinsics | None = None
        self._generation = 0  # bumped when stamps go backwards (frame keys are reused)
        self._verifier_thread = None
        if self.pipeline.verifier is not None:
            self._verifier_thread = threading.Thread(target=self._verify_work,
                                                     name='vpr_verify', daemon=True)
            self._verifier_thread.start()
        self._worker.start()
        if self._encoder_thread is not None:
            self._encoder_thread.start()
        self.arrivals = ArrivalMonitor()
        self._image_group = MutuallyExclusiveCallbackGroup()
        self._fallback = threading.Event()
        self._fallback_done = False
        # Subscribing last: a publisher that sees the subscription knows the node is ready.
        self._image_sub = self._subscribe_images(node.qos)
        info = self.pipeline.map
        self.get_logger().info(
            f'ready: {node.image_transport} images on {self._image_sub.topic_name!r}, map '
            f'{node.map_path or "(empty)"} with {len(info)} entries, method '
            f'{self.pipeline.method.name}, L={self.pipeline.cfg.vdna.seq_len}, online adding '
            f'{"on" if self.pipeline.adding else "off"}')

    def _subscribe_images(self, qos: str) -> Any:
        """
        Subscribe to the camera with ``node.qos``.

        ``best_available`` is reliable with reliable publishers (large raw frames then all
        arrive, also over shared memory) and falls back to best effort as soon as a
        best-effort camera shows up (requested-incompatible-QoS event), so it matches both.
        """
        node = self.cfg.node
        if qos == 'sensor_data':
            profile = qos_profile_sensor_data
        else:
            profile = QoSProfile(history=QoSHistoryPolicy.KEEP_LAST, depth=10,
                                 reliability=QoSReliabilityPolicy.RELIABLE)
        events = SubscriptionEventCallbacks(incompatible_qos=self._on_incompatible_qos) \
            if qos == 'best_available' else None
        return self.create_subscription(
            messages.IMAGE_CLASSES[node.image_transport], node.image_topic, self._on_image,
            profile, callback_group=self._image_group, event_callbacks=events)

    def _on_incompatible_qos(self, info: Any) -> None:
        self._fallback.set()  # swapped from the timer: not from inside the subscription's event

    def _fall_back_to_best_effort(self) -> None:
        if not self._fallback.is_set() or self._fallback_done:
            return
        self._fallback_done = True
        self.get_logger().warning(
            f'a best-effort publisher on {self._image_sub.topic_name!r} cannot reach the '
            'reliable subscription: subscribing best effort from now on (large raw frames may '
            'then be lost: see lost_frames in /diagnostics; publish them reliably)')
        old, self._image_sub = self._image_sub, self._subscribe_images('sensor_data')
        self.destroy_subscription(old)

    def _check_namesake(self, created: float) -> None:
        """Refuse to run beside another node of the same fully qualified name."""
        me = (self.get_name(), self.get_namespace())
        while True:
            if self.get_node_names_and_namespaces().count(me) > 1:
                raise DuplicateNodeError(
                    f'another node named {self.get_fully_qualified_name()} is already running: '
                    'both would publish on the same topics; stop it or start this one with '
                    '--ros-args -r __node:=<other name>')
            if time.monotonic() - created >= NAMESAKE_WAIT_S:
                return
            time.sleep(0.1)

    def _warn_foreign_save_path(self) -> None:
        path = self.cfg.node.save_map_on_shutdown
        foreign = self.pipeline.map.foreign_map(path) if path else None
        if foreign and not self.cfg.node.overwrite_map:
            self.get_logger().warning(
                f'node.save_map_on_shutdown {path!r} holds {foreign}: it will not be '
                'overwritten (node.overwrite_map is false); saves go to a timestamped file '
                'beside it at shutdown, and ~/save_map refuses')

    def _create_interfaces(self) -> None:
        self.pub_candidates = self.create_publisher(messages.String, '~/candidates', 10)
        self.pub_poses = self.create_publisher(messages.PoseArray, '~/candidate_poses', 10)
        self.pub_match = self.create_publisher(messages.Image, '~/match_image', 2)
        self.pub_diag = self.create_publisher(messages.DiagnosticArray, '/diagnostics', 10)
        services = MutuallyExclusiveCallbackGroup()
        self.create_service(Trigger, '~/save_map', self._srv_save_map, callback_group=services)
        self.create_service(Trigger, '~/reset_window', self._srv_reset_window,
                            callback_group=services)
        self.create_service(SetBool, '~/enable_adding', self._srv_enable_adding,
                            callback_group=services)
        if self.cfg.verify.camera_info_topic:
            self.create_subscription(messages.CameraInfo, self.cfg.verify.camera_info_topic,
                                     self._on_camera_info, qos_profile_sensor_data,
                                     callback_group=MutuallyExclusiveCallbackGroup())
        if self.cfg.node.odom_topic:
            self.create_subscription(messages.Odometry, self.cfg.node.odom_topic, self._on_odom,
                                     50, callback_group=MutuallyExclusiveCallbackGroup())
        self._timer_group = MutuallyExclusiveCallbackGroup()
        self._diag_timer = self.create_timer(self.cfg.node.diagnostics_period,
                                             self._publish_diagnostics,
                                             callback_group=self._timer_group)

    # -- input ------------------------------------------------------------------------------
    def _on_image(self, msg: Any) -> None:
        received = time.monotonic()
        with self.stats.lock:
            self.stats.received += 1
        try:
            self._accept(msg, received)
        except DecodeError as err:
            reason = getattr(err, 'reason', 'decode')
            self.stats.reject(reason)
            self.log.warn(f'reject:{reason}', f'rejected image ({reason}): {err}')
        except Exception as err:  # a bad message must never take the node down
            self.stats.reject('error')
            self.log.warn('reject:error', f'rejected image: {type(err).__name__}: {err}')

    def _accept(self, msg: Any, received: float) -> None:
        stamp = messages.time_to_ns(msg.header.stamp)
        if self.arrivals.observe(stamp):
            self.log.warn('lost', 'frames are missing between arrivals (stamp gaps of several '
                          'camera periods): see lost_frames in /diagnostics')
        gap = self.cfg.node.min_stamp_gap
        last = self._last_stamp
        if gap > 0 and last is not None and 0 <= stamp - last < gap * 1e9:
            with self.stats.lock:
                self.stats.throttled += 1
            return
        t0 = time.monotonic()
        rgb = messages.image_to_rgb(msg, f'{self._image_sub.topic_name} stamp {stamp}',
                                    self.cfg.node.max_image_pixels)
        decoded = time.monotonic()
        self._last_stamp = stamp
        if self._slot.put(Inbound(rgb, stamp, msg.header.frame_id, received, decoded,
                                  decoded - t0)):
            self.log.warn('dropped', 'dropping frames: the pipeline is slower than the input; '
                          'it processes the newest frame (see dropped_frames in /diagnostics)')

    def _on_camera_info(self, msg: Any) -> None:
        values = messages.camera_intrinsics(msg)
        if values is None:
            self.stats.reject('camera_info')
            self.log.warn('camera_info', 'camera_info without a focal length (K[0], K[4] <= 0) '
                          'ignored: no relative poses until a calibrated one arrives')
            return
        intrinsics = Intrinsics(*values)
        if intrinsics != self._intrinsics and self.pipeline.verifier is not None:
            self.pipeline.verifier.memo.clear()  # outcomes kept so far used other intrinsics
        self._intrinsics = intrinsics

    def _on_odom(self, msg: Any) -> None:
        with self._odom_lock:
            self._odom.append(messages.odometry_pose(msg))

    def _pose_at(self, stamp_ns: int) -> np.ndarray | None:
        with self._odom_lock:
            if not self._odom:
                return None
            stamps = np.fromiter((s for s, _ in self._odom), np.int64, len(self._odom))
            i = int(np.abs(stamps - stamp_ns).argmin())
            return self._odom[i][1] if abs(stamps[i] - stamp_ns) <= ODOM_MAX_GAP_NS else None

    # -- worker -----------------------------------------------------------------------------
    def _encode_work(self) -> None:
        """Backbone thread: newest inbound frame -> backbone + binning -> the worker."""
        while not self._stop.is_set():
            item = self._slot.get(timeout=0.2)
            if item is None:
                continue
            timer = self._start_timer(item)
            encoded = self._guarded(lambda: Encoded(
                item, self.pipeline.encode(item.rgb, timer), timer))
            while encoded is not None and not self._stop.is_set():
                try:  # blocks while the worker is busy: the inbound slot then drops frames
                    self._handoff.put(encoded, timeout=0.2)
                    break
                except queue.Full:
                    continue

    def _work(self) -> None:
        """Worker thread: window, descriptor, search, publish (and the backbone with 1 thread)."""
        while not self._stop.is_set():
            if self._encoder_thread is None:
                item = self._slot.get(timeout=0.2)
                if item is not None:
                    timer = self._start_timer(item)
                    self._guarded(lambda: self._process(
                        item, self.pipeline.encode(item.rgb, timer), timer))
                continue
            try:
                encoded = self._handoff.get(timeout=0.2)
            except queue.Empty:
                continue
            encoded.timer.lap('handoff')
            self._guarded(lambda: self._process(encoded.item, encoded.frame, encoded.timer))

    def _start_timer(self, item: Inbound) -> StageTimer:
        timer = StageTimer()
        timer.stages['decode'] = item.decode_s
        timer.stages['queue'] = time.monotonic() - item.decoded
        return timer

    def _guarded(self, step: Any) -> Any:
        """Run ``step()``; a failure skips the frame (counted, logged) and returns None."""
        try:
            return step()
        except ActivationError as err:
            self.stats.reject('nan')
            self.log.warn('reject:nan', f'frame skipped: {err}')
        except VdnaPrError as err:
            self.stats.reject('pipeline')
            self.log.warn('reject:pipeline', f'frame skipped: {err}')
        except Exception as err:  # keep the node alive; report what broke
            self.stats.reject('error')
            self.log.warn('worker', f'frame skipped: {type(err).__name__}: {err}')
        return None

    def _process(self, item: Inbound, frame: Any, timer: StageTimer) -> None:
        self._recent.append((item.stamp_ns, item.rgb))
        with self._lock:
            reset_before = dict(self.pipeline.describer.window.resets)
            result = self.pipeline.process_encoded(frame, item.rgb, item.stamp_ns,
                                                   self._pose_at(item.stamp_ns), timer)
            resets = self.pipeline.describer.window.resets
            map_info = self.pipeline.map_info(result.searched if result else 0,
                                              self.cfg.node.map_frame)
            thumb = None
            if result is not None and result.candidates and self.cfg.node.publish_match_image:
                thumb = self.pipeline.thumbnail(result.candidates[0]['entry'])
        for reason, count in resets.items():
            if count != reset_before[reason]:
                if reason == 'backwards':
                    self._forget_frames()  # stamps may now name other images
                self.log.warn(f'reset:{reason}', f'window restarted: stamp {item.stamp_ns} '
                              + ('went backwards' if reason == 'backwards' else
                                 f'is more than node.max_frame_gap={self.cfg.node.max_frame_gap}'
                                 ' s after the previous frame'))
        with self.stats.lock:
            self.stats.processed += 1
        if result is None:
            return
        if self.pipeline.verifier is None:
            self._publish(item, result, map_info, thumb, timer)
            return
        images = dict(self._recent)
        frames = [(s, images.get(s)) for s in result.claimed_stamps]
        with self._lock:
            pairs = self.pipeline.candidate_pairs(result)
        old = self._verify_slot.swap(VerifyJob(item, result, map_info, thumb, timer, frames,
                                               pairs, self._generation))
        if old is not None:
            self._publish_unverified(old)

    def _forget_frames(self) -> None:
        """Drop the query frames' features and pair outcomes, which are keyed by stamp."""
        self._generation += 1
        self._query_features.clear()
        if self.pipeline.verifier is not None:
            self.pipeline.verifier.memo.clear()

    def _publish_unverified(self, job: VerifyJob) -> None:
        """Publish a window the verifier had no time for, its candidates ``skipped``."""
        skipped = PairResult(SKIPPED).to_dict()
        for candidate in job.result.candidates[:self.cfg.verify.top_k]:
            candidate['verification'] = dict(skipped)
        if job.result.added_entry is not None:
            query = self.pipeline.verifier.extractor.extract(job.item.rgb)
            self._query_features.put(job.item.stamp_ns, query)
            with self._lock:
                self.pipeline.attach_features(job.result.added_entry, query)
        with self.stats.lock:
            self.stats.verify_skipped += 1
        self._publish(job.item, job.result, job.map_info, job.thumb, job.timer)

    def _verify_work(self) -> None:
        while not self._stop.is_set():
            job = self._verify_slot.get(timeout=0.2)
            if job is None:
                continue
            try:
                self._verify(job)
            except Exception as err:  # keep the node alive; the window goes out unverified
                self.log.warn('verify', f'verification failed: {type(err).__name__}: {err}')
                self._publish(job.item, job.result, job.map_info, job.thumb, job.timer)

    def _verify(self, job: VerifyJob) -> None:
        start = time.monotonic()
        job.timer.lap('verify_wait')
        pipeline = self.pipeline
        query = QueryFrames(pipeline.verifier.extractor, job.frames, self._query_features)
        if job.result.added_entry is not None and len(query):
            with self._lock:
                pipeline.attach_features(job.result.added_entry, query.features(0))
        budget = self.cfg.verify.budget_ms
        left = max(1e-3, budget - (time.monotonic() - start) * 1e3) if budget > 0 else 0.0
        pipeline.verify(job.result, query, job.pairs, self._intrinsics, left)
        job.timer.lap('verify')
        verified = bool(job.result.candidates) and \
            job.result.candidates[0]['verification']['verified']
        with self.stats.lock:
            self.stats.verified += int(verified)
        self._publish(job.item, job.result, job.map_info, job.thumb, job.timer)
        if job.generation != self._generation:
            self._forget_frames()  # the stamps went backwards while this window was verified
            return
        # Describe the window's frames while their images are held (after publishing: no
        # latency for this window). Later windows claim them too, when the images are gone;
        # frames of windows the verifier skipped would otherwise stay undescribed.
        try:
            for k in range(min(len(query), self.cfg.vdna.seq_len)):
                query.features(k)
        except Exception as err:  # the window is out; later windows report not_available
            self.log.warn('verify', f'describing frames failed: {type(err).__name__}: {err}')

    def _publish(self, item: Inbound, result: Result, map_info: dict,
                 thumb: np.ndarray | None, timer: StageTimer) -> None:
        node = self.cfg.node
        latency = dict(timer.stages)
        latency['total'] = time.monotonic() - item.received
        with self._lock:
            matching, acceptance = self.pipeline.describe_matching(result)
        doc = cand.make_document(
            stamp_ns=result.stamp_ns, frame_id=item.frame_id, window_stamps=result.window_stamps,
            map_info=map_info, method=self.pipeline.method.name, matching=matching,
            acceptance=acceptance, accepted=result.accepted, candidates=result.candidates,
            latency_ms={k: v * 1e3 for k, v in latency.items()},
            verification=self._verification_info(result))
        self.pub_candidates.publish(messages.string(cand.dumps(doc)))
        poses = [c['pose'] for c in result.candidates if c.get('pose') is not None]
        if poses:
            self.pub_poses.publish(messages.pose_array(poses, result.stamp_ns, node.map_frame))
        if node.publish_match_image and result.candidates:
            image = match_image(item.rgb, thumb, doc['candidates'][0])
            self.pub_match.publish(messages.rgb_to_image(image, result.stamp_ns, item.frame_id))
        timer.lap('publish')
        latency['publish'] = timer.stages['publish']
        latency['total'] = time.monotonic() - item.received
        with self.stats.lock:
            self.stats.windows += 1
            self.stats.added += int(result.added)
            self.stats.latency.append(latency)

    def _verification_info(self, result: Result) -> dict:
        verify = self.pipeline.cfg.verify
        on = self.pipeline.verifier is not None
        return cand.verification_info(
            on, verify.features if on else 'none', verify.min_inliers, result.reranked,
            on and (self._intrinsics is not None or self.pipeline.verifier.intrinsics
                    is not None))

    # -- diagnostics ------------------------------------------------------------------------
    def _publish_diagnostics(self) -> None:
        self._fall_back_to_best_effort()
        input_hz, processed_hz = self.stats.rates()
        with self.stats.lock:
            rejected = dict(self.stats.rejected)
            values = {'input_rate_hz': input_hz, 'processed_rate_hz': processed_hz,
                      'received': self.stats.received, 'processed': self.stats.processed,
                      'windows': self.stats.windows, 'dropped_frames': self._slot.dropped,
                      'throttled_frames': self.stats.throttled,
                      'lost_frames': self.arrivals.lost,
                      'rejected_messages': sum(rejected.values()),
                      'added_online': self.stats.added,
                      'verified_windows': self.stats.verified,
                      'verify_skipped_windows': self.stats.verify_skipped}
        values.update({f'rejected_{k}': v for k, v in sorted(rejected.items())})
        with self._lock:
            values['map_size'] = len(self.pipeline.map)
            values['adding_enabled'] = self.pipeline.adding
            resets = dict(self.pipeline.describer.window.resets)
        values.update({f'window_resets_{k}': v for k, v in resets.items()})
        period = self.arrivals.period_ns
        if period:
            values['camera_period_ms'] = period / 1e6
        values.update(self.stats.percentiles())
        problems = values['dropped_frames'] + values['rejected_messages'] + values['lost_frames']
        level = 'warn' if problems else 'ok'
        message = (f'{processed_hz:.1f} Hz processed of {input_hz:.1f} Hz in; '
                   f'{values["dropped_frames"]} dropped, {values["rejected_messages"]} rejected, '
                   f'{values["lost_frames"]} lost before arrival')
        self.pub_diag.publish(messages.diagnostics(
            self.get_clock().now().nanoseconds, f'{self.get_name()}: place recognition',
            self.get_fully_qualified_name(), level, message, values))

    # -- services ---------------------------------------------------------------------------
    def _save_path(self) -> str:
        return self.cfg.node.save_map_on_shutdown or self.cfg.node.map_path

    def _srv_save_map(self, request: Any, response: Any) -> Any:
        path = self._save_path()
        if not path:
            response.success = False
            response.message = ('no path to save to: set node.save_map_on_shutdown (or start '
                                'with node.map_path)')
            return response
        try:
            with self._lock:
                size = self.pipeline.save_map(path, self.cfg.node.overwrite_map)
        except Exception as err:  # any writer failure: report it, keep the map and the node
            response.success = False
            response.message = f'cannot save the map to {path}: {_one_line(err)}'
            self.get_logger().error(response.message)
            return response
        response.success, response.message = True, f'saved {size} entries to {path}'
        self.get_logger().info(response.message)
        return response

    def _srv_reset_window(self, request: Any, response: Any) -> Any:
        with self._lock:
            self.pipeline.reset_window()
        response.success, response.message = True, 'window emptied'
        return response

    def _srv_enable_adding(self, request: Any, response: Any) -> Any:
        result = self.set_parameters([Parameter('node.online', value=bool(request.data))])[0]
        response.success = result.successful
        response.message = (f'adding to the map {"enabled" if request.data else "disabled"}'
                            if result.successful else result.reason)
        return response

    # -- parameters -------------------------------------------------------------------------
    def _validate_parameters(self, changed: list[Parameter]) -> SetParametersResult:
        # rclpy's own parameters (use_sim_time, ...) are declared but not in the schema
        ours = [p for p in changed if not (self.has_parameter(p.name)
                                           and p.name not in params.names())]
        reason = params.check_changes(params.changes_from(ours), self.cfg)
        return SetParametersResult(successful=reason is None, reason=reason or '')

    def _apply_parameters(self, changed: list[Parameter]) -> None:
        changes = params.changes_from(p for p in changed if p.name in params.names())
        self.cfg = params.config_from_values(changes, self.cfg)
        with self._lock:
            self.pipeline.update(self.cfg)
            if 'node.online' in changes:
                self.pipeline.adding = self.cfg.node.online
        if 'node.diagnostics_period' in changes:
            self._diag_timer.cancel()
            self.destroy_timer(self._diag_timer)
            self._diag_timer = self.create_timer(self.cfg.node.diagnostics_period,
                                                 self._publish_diagnostics,
                                                 callback_group=self._timer_group)

    # -- shutdown ---------------------------------------------------------------------------
    def close(self) -> int:
        """
        Stop the worker and save the map when ``node.save_map_on_shutdown`` is set.

        Return the exit code: 0, or 1 when the save failed (logged in one line; the previous
        file is unchanged). A path holding another map gets a timestamped file beside it.
        """
        self._stop.set()
        self._slot.close()
        self._verify_slot.close()
        if self._encoder_thread is not None:
            self._encoder_thread.join(timeout=30.0)
        self._worker.join(timeout=30.0)
        if self._verifier_thread is not None:
            self._verifier_thread.join(timeout=30.0)
        code = self._shutdown_save()
        try:
            with self._lock:
                self.pipeline.close()  # a file map store is written, a server flushed
        except Exception as err:
            self.get_logger().error(f'cannot close the map store: {_one_line(err)}')
            code = 1
        return code

    def _shutdown_save(self) -> int:
        path = self.cfg.node.save_map_on_shutdown
        if path and not len(self.pipeline.map):
            self.get_logger().warning(f'the map is empty: nothing saved to {path}')
            return 0
        if not path:
            return 0
        try:
            with self._lock:
                try:
                    size = self.pipeline.save_map(path, self.cfg.node.overwrite_map)
                except MapOverwriteError as err:
                    self.get_logger().warning(str(err))
                    path = str(backup_path(path))
                    size = self.pipeline.save_map(path)
        except Exception as err:  # report any writer failure in one line
            self.get_logger().error(f'cannot save the map to {path} at shutdown: '
                                    f'{_one_line(err)}')
            self._save_rescue_copy()
            return 1
        self.get_logger().info(f'saved the map ({size} entries) to {path}')
        return 0

    def _save_rescue_copy(self) -> None:
        """Last resort before the map in memory is gone: a copy in the temporary folder."""
        rescue = rescue_path(self.pipeline.map.map_id)
        try:
            with self._lock:
                size = self.pipeline.save_map(rescue, overwrite=True)
        except Exception as err:
            self.get_logger().error(f'no rescue copy either ({rescue}): {_one_line(err)}')
            return
        self.get_logger().warning(f'saved a rescue copy of the map ({size} entries) to '
                                  f'{rescue}')


def _one_line(err: BaseException) -> str:
    text = ' '.join(str(err).split())
    return text if isinstance(err, VdnaPrError) else f'{type(err).__name__}: {text}'


def match_image(query: np.ndarray, match: np.ndarray | None, best: dict,
                height: int = 240) -> np.ndarray:
    """Query and best match side by side, labelled with the entry and its distance."""
    def fit(img: np.ndarray) -> np.ndarray:
        width = max(1, round(img.shape[1] * height / img.shape[0]))
        return cv2.resize(img, (width, height), interpolation=cv2.INTER_AREA)
    left = fit(query)
    right = fit(match) if match is not None else np.full((height, left.shape[1], 3), 64, np.uint8)
    canvas = np.ascontiguousarray(np.hstack([left, right]))
    colour = (0, 220, 0) if best['accepted'] else (230, 60, 60)
    shown = best['distance'] if best['distance'] is not None else float('nan')
    text = f'entry {best["entry"]}  d={shown:.3f}  seq={best["sequence_score"]:.3f}'
    if match is None:
        text += ' (no image stored)'
    cv2.putText(canvas, 'query', (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 0), 2)
    cv2.putText(canvas, text, (left.shape[1] + 8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, colour, 2)
    return canvas


def main(args: list[str] | None = None) -> int:
    """
    Run the node until Ctrl-C / SIGTERM; exit 0, 2 when start-up fails, 1 when the save fails.

    Signals during start-up end it cleanly (exit 0); while running they stop the spin loop;
    during the shutdown save they are held back until the save is done.
    """
    logging.basicConfig(level=logging.INFO, format='[%(levelname)s] [%(name)s]: %(message)s')
    guard = signals.guard()
    guard.starting(0, '[vpr_node] interrupted during start-up: exiting')
    try:
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
        node = VprNode()
    except VdnaPrError as err:
        print(f'[vpr_node] error: {err}', file=sys.stderr)
        rclpy.try_shutdown()
        return 2
    # One executor thread is enough: callbacks only decode and store, the worker thread runs
    # the model, and rclpy's single-threaded executor takes messages several times faster.
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    guard.phase = signals.FLAG
    try:
        # Short waits so that the guard's stop flag is seen within 0.1 s.
        while not guard.stop.is_set() and rclpy.ok():
            executor.spin_once(timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    with guard.deferred():
        code = node.close()
    executor.shutdown(timeout_sec=5.0)
    node.destroy_node()
    rclpy.try_shutdown()
    return code


if __name__ == '__main__':
    sys.exit(main())

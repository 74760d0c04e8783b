"""
``ros2 run vdna_pr_ros vpr_node``: live loop-closure candidates from a camera topic.

Topics
    subscribes ``node.image_topic`` (``sensor_msgs/Image`` or ``CompressedImage``, see
    ``node.image_transport``) and optionally ``node.odom_topic`` (``nav_msgs/Odometry``) and
    ``verify.camera_info_topic`` (``sensor_msgs/CameraInfo``, intrinsics for relative poses);
    publishes ``~/candidates`` (``vdna_pr_msgs/PlaceCandidates``, every full window),
    ``~/loop_closures`` (``vdna_pr_msgs/LoopClosure``, decided closures only), ``~/markers``
    (``visualization_msgs/MarkerArray``, see :mod:`vdna_pr_ros.ros.markers`),
    ``~/candidate_poses`` (``geometry_msgs/PoseArray``), ``~/match_image``
    (``sensor_msgs/Image``, when ``node.publish_match_image``), ``/diagnostics``
    (``diagnostic_msgs/DiagnosticArray``) and, deprecated, ``~/candidates_json``
    (``std_msgs/String``, :mod:`vdna_pr_ros.ros.candidates`, when ``node.publish_json``).
Services
    ``~/save_map`` and ``~/reset_window`` (``std_srvs/Trigger``), ``~/enable_adding``
    (``std_srvs/SetBool``).

The node converts messages and owns parameters, QoS, timers and services; the work (threads,
slots, verification, the map) is the ROS-free :class:`~vdna_pr_ros.pipeline.runner.LiveRunner`.
The image callback only decodes the message and submits the frame; the runner calls
:meth:`VprNode._publish` from its threads with each full window.
"""

from __future__ import annotations

import dataclasses
import logging
import sys
import threading
import time
from typing import Any

from rcl_interfaces.msg import SetParametersResult
import rclpy
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import (
    qos_profile_sensor_data, QoSHistoryPolicy, QoSProfile, QoSReliabilityPolicy)
from rclpy.signals import SignalHandlerOptions
from std_srvs.srv import SetBool, Trigger

from vdna_pr_ros import signals
from vdna_pr_ros.artefacts import check_output_path
from vdna_pr_ros.errors import DecodeError, VdnaPrError
from vdna_pr_ros.pipeline.live import LivePipeline
from vdna_pr_ros.pipeline.run_records import Frame, WindowOutput
from vdna_pr_ros.pipeline.runner import LiveRunner, one_line
from vdna_pr_ros.ros import messages, params
from vdna_pr_ros.ros.camera_subscription import subscribe_camera
from vdna_pr_ros.ros.match_image import match_image
from vdna_pr_ros.ros.outputs import WindowPublishers
from vdna_pr_ros.verification import Intrinsics

#: Seconds after creation during which discovery may still reveal a namesake node (model
#: loading usually covers it; discovery on a loaded machine took over 1.5 s, and over 3 s
#: while the test suite ran beside the demo).
NAMESAKE_WAIT_S = 6.0


class DuplicateNodeError(VdnaPrError):
    """Another node with this node's fully qualified name is on the graph."""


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
        pipeline = LivePipeline(self.cfg)
        pipeline.warm_up()
        self.runner = LiveRunner(pipeline, self._publish, self.get_logger())
        self._check_namesake(created)
        self._warn_foreign_save_path()
        self._create_interfaces()
        self.add_on_set_parameters_callback(self._validate_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)
        self.runner.start()
        self._image_group = MutuallyExclusiveCallbackGroup()
        self._fallback = threading.Event()
        self._fallback_done = False
        # Subscribing last: a publisher that sees the subscription knows the node is ready.
        self._image_sub = self._subscribe_images(node.qos)
        self.get_logger().info(
            f'ready: {node.image_transport} images on {self._image_sub.topic_name!r}, map '
            f'{node.map_path or "(empty)"} with {len(pipeline.map)} entries, method '
            f'{pipeline.method.name}, L={pipeline.cfg.vdna.seq_len}, online adding '
            f'{"on" if pipeline.adding else "off"}')

    @property
    def pipeline(self) -> LivePipeline:
        """Window pipeline of the runner (read it only: the runner serialises its use)."""
        return self.runner.pipeline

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
        incompatible = self._on_incompatible_qos if qos == 'best_available' else None
        sub, reports_lost = subscribe_camera(
            self, messages.IMAGE_CLASSES[node.image_transport], node.image_topic,
            self._on_image, profile, self._image_group, incompatible,
            self.runner.middleware_lost)
        if reports_lost:
            self.runner.middleware_lost(0)  # lost_by_middleware 0, not unknown
        return sub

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
        self.outputs = WindowPublishers(self, self.runner)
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
        try:
            stamp = messages.time_to_ns(msg.header.stamp)
            if not self.runner.admit(stamp):
                return
            start = time.monotonic()
            rgb = messages.image_to_rgb(msg, f'{self._image_sub.topic_name} stamp {stamp}',
                                        self.cfg.node.max_image_pixels)
            decoded = time.monotonic()
            self.runner.submit(Frame(rgb, stamp, msg.header.frame_id, received, decoded,
                                     decoded - start))
        except DecodeError as err:
            reason = getattr(err, 'reason', 'decode')
            self.runner.reject(reason, f'rejected image ({reason}): {err}')
        except Exception as err:  # a bad message must never take the node down
            self.runner.reject('error', f'rejected image: {type(err).__name__}: {err}')

    def _on_camera_info(self, msg: Any) -> None:
        values = messages.camera_intrinsics(msg)
        if values is None:
            self.runner.reject('camera_info', 'camera_info without a focal length (K[0], K[4] '
                               '<= 0) ignored: no relative poses until a calibrated one arrives')
            return
        self.runner.set_intrinsics(Intrinsics(*values))

    def _on_odom(self, msg: Any) -> None:
        self.runner.poses.add(*messages.odometry_pose(msg))

    # -- output -----------------------------------------------------------------------------
    def _publish(self, out: WindowOutput) -> None:
        """Publish one window (called from the runner's threads)."""
        result, node = out.result, self.cfg.node
        doc = self.outputs.publish(out, node.publish_json)
        poses = [c['pose'] for c in result.candidates if c.get('pose') is not None]
        if poses:
            self.pub_poses.publish(messages.pose_array(poses, result.stamp_ns, node.map_frame))
        if node.publish_match_image and result.candidates:
            image = match_image(out.frame.rgb, out.thumb, doc['candidates'][0])
            self.pub_match.publish(messages.rgb_to_image(image, result.stamp_ns,
                                                         out.frame.frame_id))

    def _publish_diagnostics(self) -> None:
        self._fall_back_to_best_effort()
        status = self.runner.status()
        self.pub_diag.publish(messages.diagnostics(
            self.get_clock().now().nanoseconds, f'{self.get_name()}: place recognition',
            self.get_fully_qualified_name(), status.level, status.message, status.values()))

    # -- services ---------------------------------------------------------------------------
    def _srv_save_map(self, request: Any, response: Any) -> Any:
        path = self.cfg.node.save_map_on_shutdown or self.cfg.node.map_path
        if not path:
            response.success = False
            response.message = ('no path to save to: set node.save_map_on_shutdown (or start '
                                'with node.map_path)')
            return response
        try:
            size = self.runner.save_map(path)
        except Exception as err:  # any writer failure: report it, keep the map and the node
            response.success = False
            response.message = f'cannot save the map to {path}: {one_line(err)}'
            self.get_logger().error(response.message)
            return response
        response.success, response.message = True, f'saved {size} entries to {path}'
        self.get_logger().info(response.message)
        return response

    def _srv_reset_window(self, request: Any, response: Any) -> Any:
        self.runner.reset_window()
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
        self.runner.update(self.cfg, self.cfg.node.online if 'node.online' in changes else None)
        if 'node.diagnostics_period' in changes:
            self._diag_timer.cancel()
            self.destroy_timer(self._diag_timer)
            self._diag_timer = self.create_timer(self.cfg.node.diagnostics_period,
                                                 self._publish_diagnostics,
                                                 callback_group=self._timer_group)

    def close(self) -> int:
        """Stop the runner (saving the map when set); return the exit code (0, or 1)."""
        return self.runner.close()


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
        params.init_rclpy(args, signal_handler_options=SignalHandlerOptions.NO)
        node = VprNode()
    except VdnaPrError as err:
        print(f'[vpr_node] error: {err}', file=sys.stderr)
        rclpy.try_shutdown()
        return 2
    # One executor thread is enough: callbacks only decode and submit, the runner's threads
    # run the model, and rclpy's single-threaded executor takes messages several times faster.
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

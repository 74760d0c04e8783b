"""Frames a best-effort camera loses show in lost_frames and turn /diagnostics to WARN."""

from __future__ import annotations

import time

from node_support import image_msgs, PERIOD, route, RunningNode, T0, tiny_calibration, \
    tiny_params
import numpy as np
from rcl_interfaces.msg import Parameter as ParameterMsg
from rcl_interfaces.msg import ParameterType, ParameterValue
from rcl_interfaces.srv import SetParameters
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import Image

from vdna_pr_ros.pipeline.arrivals import ArrivalMonitor, estimate_period
from vdna_pr_ros.ros import messages

#: Of 40 frames at 4 Hz, the 13 that "arrive" (pairs here and there, gaps up to 7 periods).
ARRIVING = (0, 1, 5, 6, 12, 13, 20, 21, 27, 28, 35, 36, 39)


def _wait(node: RunningNode, done, timeout: float = 60.0) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if node.client.diagnostics and done(node.client.diagnostics[-1]):
            break
        time.sleep(0.2)
    return node.client.diagnostics[-1] if node.client.diagnostics else {}


def _set_rate(node: RunningNode, rate_hz: float) -> bool:
    request = SetParameters.Request(parameters=[ParameterMsg(
        name='node.expected_rate_hz', value=ParameterValue(
            type=ParameterType.PARAMETER_DOUBLE, double_value=rate_hz))])
    return node.client.call(SetParameters, '/vpr_node/set_parameters',
                            request).results[0].successful


def _best_effort_camera(node: RunningNode):
    camera = node.client.node.create_publisher(Image, '/camera/image_raw',
                                               qos_profile_sensor_data)
    deadline = time.monotonic() + 30
    while camera.get_subscription_count() == 0 and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(0.5)  # the node's reader matched as well
    return camera


def test_a_lossy_best_effort_camera_shows_its_losses(tmp_path, monkeypatch):
    calib = tiny_calibration(tmp_path / 'calib.pt', route(6, seed=1))
    params = tiny_params(calib, qos='sensor_data', online=True, diagnostics_period=0.5)
    msgs = image_msgs(route(40, seed=3))
    with RunningNode(tmp_path, monkeypatch, params) as node:
        diags = node.client.collect(messages.DiagnosticArray, '/diagnostics')
        camera = _best_effort_camera(node)
        start = time.monotonic()
        for i in ARRIVING:  # the link loses the others: their stamps never come
            time.sleep(max(0.0, start + i * PERIOD / 1e9 - time.monotonic()))
            camera.publish(msgs[i])
        diag = _wait(node, lambda d: int(d['received']) >= len(ARRIVING))
        received = int(diag['received'])
        # rate unknown: the period comes from the stamps, the losses from their gaps
        assert received == len(ARRIVING), diag
        assert int(diag['lost_by_stamps']) == 40 - len(ARRIVING), diag
        assert int(diag['lost_frames']) >= 40 - len(ARRIVING), diag
        assert float(diag['camera_period_ms']) == 250.0, diag
        assert 'received_rate_hz' in diag and 'expected_rate_hz' not in diag, diag
        assert _set_rate(node, 4.0)
        diag = _wait(node, lambda d: 'expected_rate_hz' in d)
        time.sleep(1.0)
        status = diags[-1].status[0]
        log = node.log()
    assert float(diag['expected_rate_hz']) == 4.0 and float(diag['received_rate_hz']) < 1.5
    assert status.level == status.WARN, status
    assert f'{40 - len(ARRIVING)} lost before arrival' in status.message, status.message
    assert 'below the expected 4 Hz' in status.message, status.message
    assert 'frames are missing between arrivals' in log and '[WARN]' in log, log


def test_dds_sample_lost_status_is_counted(tmp_path, monkeypatch):
    """A burst of 1.5 MB best-effort frames: the middleware's lost count reaches lost_frames."""
    calib = tiny_calibration(tmp_path / 'calib.pt', route(6, seed=1))
    params = tiny_params(calib, qos='sensor_data', online=True, expected_rate_hz=4.0)
    frame = route(1, seed=3, width=960, height=540)[0]
    with RunningNode(tmp_path, monkeypatch, params) as node:
        first = _wait(node, lambda d: True, timeout=30)
        assert first.get('lost_by_middleware') == '0', first  # rmw_fastrtps reports it
        camera = _best_effort_camera(node)
        for i in range(200):
            camera.publish(messages.rgb_to_image(frame, T0 + i * PERIOD, 'camera'))
        diag = _wait(node, lambda d: int(d['lost_by_middleware']) > 0, timeout=20)
        time.sleep(2.0)
        diag = node.client.diagnostics[-1]
    received, lost = int(diag['received']), int(diag['lost_frames'])
    print(f'burst of 200: received {received}, lost_frames {lost}, by stamps '
          f'{diag["lost_by_stamps"]}, by middleware {diag["lost_by_middleware"]}')
    assert int(diag['lost_by_middleware']) > 0 and received < 200, diag
    assert lost == max(int(diag['lost_by_stamps']), int(diag['lost_by_middleware'])), diag


def test_period_estimate_ignores_losses_and_odd_steps():
    """Steps that are multiples of the period (lost frames) or one odd short step."""
    p = PERIOD
    assert estimate_period(np.array([16, 1, 10, 9, 7, 2]) * p) == p
    assert estimate_period(np.array([p] * 30 + [p // 3] + [2 * p] * 10)) == p
    assert estimate_period(np.array([p, 2 * p, 3 * p])) is None  # too few steps yet
    monitor = ArrivalMonitor()
    for i in ARRIVING:
        monitor.observe(T0 + i * p)
    assert monitor.lost == 40 - len(ARRIVING) and monitor.period_ns == p
    assert not monitor.rate_shortfall()
    monitor.observe(T0 + 40 * p, expected_rate_hz=4.0)
    assert monitor.rate_shortfall() and monitor.received_rate_hz < 1.5

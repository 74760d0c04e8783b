"""
Child process of test_typed_messages: republish every vdna_pr_msgs message it receives.

``python test/typed_echo.py Type ...`` subscribes ``/echo_in/<Type>`` and publishes what
arrives unchanged on ``/echo_out/<Type>``, until it is interrupted.
"""

from __future__ import annotations

import sys

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.qos import QoSProfile, QoSReliabilityPolicy
import vdna_pr_msgs.msg


def main(names: list[str]) -> None:
    """Echo the named message types."""
    rclpy.init()
    node = rclpy.create_node('typed_echo')
    qos = QoSProfile(depth=10, reliability=QoSReliabilityPolicy.RELIABLE)
    for name in names:
        cls = getattr(vdna_pr_msgs.msg, name)
        out = node.create_publisher(cls, f'/echo_out/{name}', qos)
        node.create_subscription(cls, f'/echo_in/{name}', out.publish, qos)
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass


if __name__ == '__main__':
    main(sys.argv[1:])

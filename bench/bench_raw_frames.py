"""
How many large raw frames arrive over the project's DDS transport, per QoS pairing.

A publisher process sends N ``sensor_msgs/Image`` rgb8 frames of WxH at R Hz; a subscriber
process counts what arrives. Both use the scripts' transport (``FASTDDS_BUILTIN_TRANSPORTS=SHM``,
localhost discovery). Run: ``.venv/bin/python bench/bench_raw_frames.py --frames 40 --rate 4``.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path
import subprocess
import sys
import tempfile
import time

import _common  # noqa: F401 (this checkout on sys.path)
import numpy as np

from vdna_pr_ros.ros.launcher import dds_env  # noqa: E402

PAIRS = (('reliable', 'best_effort'), ('reliable', 'reliable'), ('best_effort', 'best_effort'))


def _qos(kind: str):
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    return QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE if kind == 'reliable'
                      else ReliabilityPolicy.BEST_EFFORT)


def subscriber(qos: str, done: Path) -> None:
    """Count frames until ``done`` exists plus two quiet seconds; print the count."""
    import rclpy
    from sensor_msgs.msg import Image
    rclpy.init()
    node = rclpy.create_node('raw_frames_sub')
    got = []
    node.create_subscription(Image, '/raw_frames', lambda m: got.append(1), _qos(qos))
    finished = None
    while finished is None or time.monotonic() - finished < 2.0:
        rclpy.spin_once(node, timeout_sec=0.1)
        if finished is None and done.exists():
            finished = time.monotonic()
    print(len(got), flush=True)


def publisher(qos: str, frames: int, rate: float, width: int, height: int, done: Path) -> None:
    """Wait for the subscriber, publish the frames on an absolute schedule, mark done."""
    import rclpy
    from sensor_msgs.msg import Image
    rclpy.init()
    node = rclpy.create_node('raw_frames_pub')
    pub = node.create_publisher(Image, '/raw_frames', _qos(qos))
    while pub.get_subscription_count() == 0:
        rclpy.spin_once(node, timeout_sec=0.1)
    time.sleep(1.0)
    data = np.random.default_rng(0).integers(0, 256, width * height * 3, np.uint8).tobytes()
    start = time.monotonic()
    for i in range(frames):
        time.sleep(max(0.0, start + i / rate - time.monotonic()))
        msg = Image(height=height, width=width, encoding='rgb8', step=width * 3)
        msg.header.stamp.sec = i
        msg.data = data
        pub.publish(msg)
    time.sleep(1.0)
    done.touch()


def measure(pub_qos: str, sub_qos: str, args: argparse.Namespace, domain: int) -> int:
    """Frames received of ``args.frames`` for one pairing."""
    with tempfile.TemporaryDirectory() as tmp:
        done = Path(tmp) / 'done'
        env = dds_env(domain)
        env['FASTDDS_BUILTIN_TRANSPORTS'] = args.transports
        sub = subprocess.Popen([sys.executable, __file__, '--role', 'sub', '--qos', sub_qos,
                                '--done', str(done)], env=env, stdout=subprocess.PIPE,
                               text=True)
        subprocess.run([sys.executable, __file__, '--role', 'pub', '--qos', pub_qos,
                        '--done', str(done), '--frames', str(args.frames), '--rate',
                        str(args.rate), '--width', str(args.width), '--height',
                        str(args.height)], env=env, check=True, timeout=600)
        out, _ = sub.communicate(timeout=120)
    return int(out.split()[-1])


def main() -> int:
    """Run every pairing and print a Markdown table."""
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument('--frames', type=int, default=40)
    p.add_argument('--rate', type=float, default=4.0)
    p.add_argument('--width', type=int, default=960)
    p.add_argument('--height', type=int, default=540)
    p.add_argument('--transports', default='SHM',
                   help='FASTDDS_BUILTIN_TRANSPORTS value, e.g. SHM?sockets_size=33554432')
    p.add_argument('--role', choices=('run', 'pub', 'sub'), default='run')
    p.add_argument('--qos', default='reliable')
    p.add_argument('--done', default='')
    args = p.parse_args()
    if args.role == 'sub':
        subscriber(args.qos, Path(args.done))
        return 0
    if args.role == 'pub':
        publisher(args.qos, args.frames, args.rate, args.width, args.height, Path(args.done))
        return 0
    mb = args.width * args.height * 3 / 1e6
    print(f'{args.frames} frames {args.width}x{args.height} rgb8 ({mb:.2f} MB) at '
          f'{args.rate:g} Hz, FASTDDS_BUILTIN_TRANSPORTS={args.transports}; load '
          f'{os.getloadavg()[0]:.1f}')
    print('| publisher | subscriber | received |\n|---|---|---:|')
    for i, (pub_qos, sub_qos) in enumerate(PAIRS):
        got = measure(pub_qos, sub_qos, args, 90 + i)
        print(f'| {pub_qos} | {sub_qos} | {got} / {args.frames} |', flush=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())

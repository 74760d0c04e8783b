"""
``vdna-pr-play``: publish a bag's image (and odometry) topics over DDS for a running node.

A small stand-in for ``ros2 bag play``, which a ROS installed from PyPI does not have: images
go out with their recorded header stamps at ``--rate`` images per second, odometry messages in
recorded order between them. Publishers are reliable, so they match the node's best-effort
(``sensor_data``) and reliable subscriptions alike. ROS 2 (.db3/.mcap) and ROS 1 bags.
"""

from __future__ import annotations

import argparse
import os
import sys

from vdna_pr_ros.cli.common import run_main
from vdna_pr_ros.errors import ConfigError


def parser() -> argparse.ArgumentParser:
    """Command-line options."""
    p = argparse.ArgumentParser(prog='vdna-pr-play', description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('bag', help='bag: ROS 2 folder, .db3, .mcap, or ROS 1 .bag')
    p.add_argument('--topic', help='image topic (default: the only image topic of the bag)')
    p.add_argument('--odom-topic', help='odometry topic (default: the only nav_msgs/Odometry '
                   'topic, if any)')
    p.add_argument('--no-odom', action='store_true', help='publish the images only')
    p.add_argument('--rate', type=float, default=4.0, help='images per second (default 4)')
    p.add_argument('--wait', type=float, default=30.0, help='seconds to wait for a subscriber '
                   'of the image topic before playing anyway (default 30; 0: do not wait)')
    p.add_argument('--domain-id', type=int, help='ROS_DOMAIN_ID (default: $ROS_DOMAIN_ID)')
    p.add_argument('--quiet', action='store_true', help='no progress line per 10 images')
    return p


def command(args: argparse.Namespace) -> int:
    """Read the bag, wait for a subscriber, play."""
    if not args.rate > 0:
        raise ConfigError(f'--rate must be > 0 images per second, got {args.rate!r}')
    from vdna_pr_ros.ros import launcher, replay
    playback = replay.read_playback(args.bag, args.topic, args.odom_topic,
                                    with_odometry=not args.no_odom)
    images = playback.images
    for key, value in launcher.LOCAL_DDS.items():
        os.environ.setdefault(key, value)
    player = replay.BagPlayer(playback, args.domain_id)
    try:
        if args.wait > 0 and not player.wait_for_subscriber(args.wait):
            print(f'no subscriber on {images.topic} after {args.wait:g} s; playing anyway',
                  file=sys.stderr, flush=True)
        odom = f' and {len(playback.odometry)} odometry messages on {playback.odom_topic}' \
            if playback.odom_topic else ''
        print(f'playing {len(images.messages)} {images.msgtype} messages on {images.topic}'
              f'{odom} at {args.rate:g} Hz', flush=True)
        progress = None if args.quiet else (lambda i, stamp: print(
            f'sent {i + 1}/{len(images.messages)} (stamp {stamp})', flush=True)
            if (i + 1) % 10 == 0 else None)
        took = player.play(args.rate, progress)
    finally:
        player.close()
    print(f'done: {len(images.messages)} images in {took:.1f} s', flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point."""
    return run_main(parser, command, argv)


if __name__ == '__main__':
    sys.exit(main())

"""Services (save map, reset window, enable adding), match image, poses, and Ctrl-C shutdown."""

from __future__ import annotations

import time

from geometry_msgs.msg import PoseArray
from nav_msgs.msg import Odometry
from node_support import image_msgs, PERIOD, route, RunningNode, T0, tiny_calibration, tiny_params
from rcl_interfaces.msg import Parameter as ParameterMsg
from rcl_interfaces.msg import ParameterType, ParameterValue
from rcl_interfaces.srv import GetParameters, SetParameters
from sensor_msgs.msg import Image
from std_srvs.srv import SetBool, Trigger

from vdna_pr_ros.maps.map_db import MapDatabase
from vdna_pr_ros.ros import messages


def _set_string(cli, name, value):
    request = SetParameters.Request(parameters=[ParameterMsg(name=name, value=ParameterValue(
        type=ParameterType.PARAMETER_STRING, string_value=value))])
    return cli.call(SetParameters, '/vpr_node/set_parameters', request).results[0]


def _set_bool(cli, name, value):
    request = SetParameters.Request(parameters=[ParameterMsg(name=name, value=ParameterValue(
        type=ParameterType.PARAMETER_BOOL, bool_value=value))])
    return cli.call(SetParameters, '/vpr_node/set_parameters', request).results[0]


def test_services_and_sigint_shutdown(tmp_path, monkeypatch):
    frames = route(20, seed=7)
    calib = tiny_calibration(tmp_path / 'calib.pt', frames[:6])
    msgs = image_msgs(frames)
    with RunningNode(tmp_path, monkeypatch,
                     tiny_params(calib, online=True, exclude_recent_s=0.0)) as node:
        cli = node.client
        failed = cli.call(Trigger, '/vpr_node/save_map', Trigger.Request())
        assert not failed.success and 'node.save_map_on_shutdown' in failed.message
        cli.play(msgs[:6], rate_hz=10, lockstep_after=2)
        assert cli.wait_for_docs(4, timeout=20)
        assert cli.docs[-1]['map']['size'] == 4

        off = cli.call(SetBool, '/vpr_node/enable_adding', SetBool.Request(data=False))
        assert off.success and 'disabled' in off.message
        got = cli.call(GetParameters, '/vpr_node/get_parameters',
                       GetParameters.Request(names=['node.online']))
        assert got.values[0].bool_value is False
        cli.play(msgs[6:9], rate_hz=10, lockstep_after=0)
        assert cli.wait_for_docs(7, timeout=20)
        assert cli.docs[-1]['map']['size'] == 4, 'adding is disabled'
        on = cli.call(SetBool, '/vpr_node/enable_adding', SetBool.Request(data=True))
        assert on.success

        reset = cli.call(Trigger, '/vpr_node/reset_window', Trigger.Request())
        assert reset.success
        n = len(cli.docs)
        cli.play(msgs[9:11], rate_hz=3)
        time.sleep(1.0)
        assert len(cli.docs) == n, 'an emptied window needs L frames before the next query'
        cli.play(msgs[11:12], rate_hz=10, lockstep_after=0)
        assert cli.wait_for_docs(n + 1, timeout=20)
        doc = cli.docs[-1]
        assert doc['window']['stamps_ns'] == [T0 + i * PERIOD for i in (9, 10, 11)]
        assert doc['map']['size'] == 5

        saved = tmp_path / 'saved.pt'
        assert _set_string(cli, 'node.save_map_on_shutdown', str(saved)).successful
        ok = cli.call(Trigger, '/vpr_node/save_map', Trigger.Request())
        assert ok.success and 'saved 5 entries' in ok.message
        assert len(MapDatabase.load(saved)) == 5

        images = cli.collect(Image, '/vpr_node/match_image')
        assert _set_bool(cli, 'node.publish_match_image', True).successful
        cli.play(msgs[12:16], rate_hz=10, lockstep_after=0)
        assert cli.wait_for_docs(n + 5, timeout=20)
        deadline = time.monotonic() + 10
        while not images and time.monotonic() < deadline:
            time.sleep(0.1)
        assert images and images[-1].width > images[-1].height
        rgb = messages.image_to_rgb(images[-1])
        assert rgb.shape == (images[-1].height, images[-1].width, 3)

        rc = node.interrupt()
        log = node.log()
        assert rc == 0, log
        assert 'Traceback' not in log
        assert 'saved the map (9 entries)' in log
        back = MapDatabase.load(saved)
        assert len(back) == 9 and back.descriptor_config['seq_len'] == 3


def test_odometry_adds_by_distance_and_publishes_poses(tmp_path, monkeypatch):
    frames = route(24, seed=8)
    calib = tiny_calibration(tmp_path / 'calib.pt', frames[:6])
    overrides = tiny_params(calib, online=True, exclude_recent_s=0.0, odom_topic='/odom',
                            add_every_metres=2.0)
    with RunningNode(tmp_path, monkeypatch, overrides) as node:
        cli = node.client
        odom_pub = cli.node.create_publisher(Odometry, '/odom', 50)
        poses = cli.collect(PoseArray, '/vpr_node/candidate_poses')
        deadline = time.monotonic() + 10
        while odom_pub.get_subscription_count() == 0 and time.monotonic() < deadline:
            time.sleep(0.05)

        def send_odom(i, stamp):
            msg = Odometry()
            msg.header.stamp = messages.ns_to_time(stamp)
            msg.header.frame_id = 'odom'
            msg.pose.pose.position.x = 0.5 * i  # 0.5 m per frame: an entry every 4 frames
            msg.pose.pose.orientation.w = 1.0
            odom_pub.publish(msg)
            time.sleep(0.02)

        msgs = image_msgs(frames)
        for i, msg in enumerate(msgs):
            send_odom(i, T0 + i * PERIOD)
            cli.play([msg], rate_hz=10, lockstep_after=0 if i >= 2 else None)
        assert cli.wait_for_docs(22, timeout=30), node.log()
        sizes = [d['map']['size'] for d in cli.docs]
        assert sizes[-1] == 6, sizes  # windows ending at frames 2, 6, 10, 14, 18, 22
        with_pose = [c for d in cli.docs for c in d['candidates'] if c['pose'] is not None]
        assert with_pose and all(c['pose']['position']['y'] == 0.0 for c in with_pose)
        xs = {c['pose']['position']['x'] for c in with_pose}
        assert xs <= {1.0, 3.0, 5.0, 7.0, 9.0, 11.0}, xs
        deadline = time.monotonic() + 10
        while not poses and time.monotonic() < deadline:
            time.sleep(0.1)
        assert poses and poses[-1].header.frame_id == 'map' and poses[-1].poses

"""
~/markers and ~/loop_closures with poses: one walk twice, odometry drifting on the second pass.

Online entries take their poses from the odometry of the first pass; on the second pass the
odometry is 5 m off sideways (the drift a back-end corrects with the loop closures). The
markers are in the map frame: the entries where the first pass put them, and each loop
closure's edge from the query's (drifted) odometry pose to its map entry's pose.
"""

from __future__ import annotations

from nav_msgs.msg import Odometry
from node_support import image_msgs, PERIOD, route, RunningNode, T0, tiny_calibration, tiny_params
from visualization_msgs.msg import Marker, MarkerArray

from vdna_pr_ros.ros.messages import header, time_to_ns

N = 30
DRIFT_Y = 5.0


def odometry(i: int) -> Odometry:
    """Return the odometry of frame ``i`` (x = metres along the walk; drifted when revisiting)."""
    msg = Odometry(header=header(T0 + i * PERIOD, 'map'), child_frame_id='base_link')
    msg.pose.pose.position.x = float(i % N)
    msg.pose.pose.position.y = DRIFT_Y if i >= N else 0.0
    msg.pose.pose.orientation.w = 1.0
    return msg


def test_markers_draw_entries_and_loop_closure_edges(tmp_path, monkeypatch):
    walk = route(N, seed=21)
    calib = tiny_calibration(tmp_path / 'calib.pt', walk[:8])
    overrides = tiny_params(calib, online=True, exclude_recent_s=3.0, accept_distance=1e-4,
                            top_k=3, odom_topic='/odom')
    # a 30-frame walk: a 2-entry neighbourhood leaves the ratio test competitors early on
    overrides.update({'matching.sequence_length': 1, 'matching.agree_k': 1,
                      'matching.agree_m': 1, 'matching.neighbourhood': 2,
                      'verify.enabled': False})
    msgs = image_msgs(walk + walk)
    with RunningNode(tmp_path, monkeypatch, overrides) as node:
        cli = node.client
        markers = cli.collect(MarkerArray, '/vpr_node/markers', 1000)
        odom = cli.node.create_publisher(Odometry, '/odom', 50)
        odom.publish(odometry(0))
        cli.play(msgs, rate_hz=10, lockstep_after=2,
                 on_sent=lambda i, _: odom.publish(odometry(i + 1)))
        assert cli.wait_for_docs(2 * N - 2, timeout=60), node.log()
        cli.wait_quiet(2.0, timeout=30)
        closures = list(cli.closures)
        found = [m for array in markers for m in array.markers]
    revisits = [d for d in cli.docs if d['loop_closure']['loop_closure']]
    assert len(closures) == len(revisits) >= N - 4
    assert all(m.header.frame_id == 'map' for m in found)
    entries = [m for m in found if m.ns == 'map_entries']
    assert entries and all(m.type == Marker.SPHERE_LIST for m in entries)
    # entries where the odometry put them: the first pass's at x = frame, y = 0 (all of them
    # from the first full window on), the second pass's (added online too) at y = DRIFT_Y
    points = {(p.x, p.y) for p in entries[-1].points}
    assert {(float(i), 0.0) for i in range(2, N)} <= points
    assert points <= {(float(i), y) for i in range(N) for y in (0.0, DRIFT_Y)}
    edges = {m.id: m for m in found if m.ns == 'loop_closures'}
    spheres = {m.id: m for m in found if m.ns == 'closure_entries'}
    assert sorted(edges) == sorted(spheres) == list(range(len(closures)))
    for k, msg in enumerate(closures):
        i = (time_to_ns(msg.query_stamp) - T0) // PERIOD - N  # the revisited frame
        assert msg.has_map_pose and (msg.map_pose.position.x, msg.map_pose.position.y) == (i, 0)
        query, entry = edges[k].points
        assert (query.x, query.y) == (i, DRIFT_Y), 'the query end is its odometry pose'
        assert (entry.x, entry.y) == (msg.map_pose.position.x, msg.map_pose.position.y)
        assert spheres[k].pose.position.x == msg.map_pose.position.x

"""
The shared Corridor as one online stream through the real node: the loop closes at its start.

``ref`` then ``query`` (111 + 111 frames of one indoor corridor, 160x120) go to a node in online
mode (no prebuilt map; calibration from Gardens Point ``day_right``, domain ranges only). The
revisit begins at the trajectory's first place, where sequence paths run before the map's first
entry: the node must close most revisit windows, from the first few on, and publish each as a
``LoopClosure``. Ground truth: query frame i shows ref frames i-2 .. i+2 (``ground_truth.csv``);
a closure is judged by the two frames it joins (its verified pair, localised:
``verify.localise_radius``; to the inlier peak where the sequence tests did not accept the
window, ``verify.localise_unaccepted``). Every closure must join frames within the tolerance.
"""

from __future__ import annotations

from conftest import require_shared
from node_support import image_msgs, RunningNode, T0

from vdna_pr_ros.cli import calibrate as calibrate_cli
from vdna_pr_ros.io.images import read_image_file
from vdna_pr_ros.ros.typed_messages import closure_dict

PERIOD = 500_000_000
FRAMES = 111
L = 5


def joined_off(closure: dict) -> int:
    """Frames between the revisit frame and the map frame a LoopClosure joins."""
    query = (closure['query_stamp_ns'] - T0) // PERIOD - FRAMES
    return abs((closure['map_stamp_ns'] - T0) // PERIOD - query)


def test_corridor_online_stream_closes_its_loop_from_the_start(tmp_path, monkeypatch):
    model = require_shared('models', 'mobilenet_v2_1.0_224.onnx')
    corridor = require_shared('data', 'corridor')
    day = require_shared('data', 'gardens_point', 'day_right')
    calib = tmp_path / 'calib.pt'
    assert calibrate_cli.main(['--backbone', f'onnx:{model}', '--images-source', str(day),
                               '--out', str(calib)]) == 0
    frames = [read_image_file(corridor / part / f'{i:07d}.jpg')
              for part in ('ref', 'query') for i in range(FRAMES)]
    overrides = {'backbone.kind': 'onnx', 'backbone.weights': str(model),
                 'vdna.calibration': str(calib), 'node.online': True, 'node.qos': 'reliable'}
    with RunningNode(tmp_path, monkeypatch, overrides) as node:
        node.client.play(image_msgs(frames, T0, PERIOD), 4.0, lockstep_after=L - 1,
                         lockstep_timeout=30.0)
        node.client.wait_quiet(3.0, timeout=60)
        docs, closures = list(node.client.docs), list(node.client.closures)
    assert len(docs) >= 2 * FRAMES - L - 2, node.log()
    revisit = {}
    for doc in docs:
        i = (doc['header']['stamp_ns'] - T0) // PERIOD - FRAMES
        if i >= L - 1:  # a window of revisit frames only
            revisit[i] = doc
    closed = {i: d for i, d in revisit.items() if d['loop_closure']['loop_closure']}
    joined = [closure_dict(c) for c in closures]
    off = {(c['stamp_ns'] - T0) // PERIOD - FRAMES: joined_off(c) for c in joined
           if (c['stamp_ns'] - T0) // PERIOD - FRAMES in closed}
    print(f'{len(closed)} of {len(revisit)} revisit windows closed, first at revisit frame '
          f'{min(closed, default=None)}; frames off: {sorted(off.values())}')
    assert len(closed) >= 0.8 * len(revisit)
    assert min(closed) <= 15  # the return to the trajectory's start closes early
    assert len(off) == len(closed)
    assert max(off.values()) <= 2  # every closure joins frames of one place
    # every decided window went out as a LoopClosure, none other
    assert len(closures) == sum(d['loop_closure']['loop_closure'] for d in docs)
    assert all(c.decided_by == 'verification' and 0 <= c.confidence <= 1 for c in closures)

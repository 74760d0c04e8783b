"""
The vdna_pr_msgs messages: document round trips, real pub/sub across processes, bags.

Every message type crosses to a child process and back over DDS (shared memory, a domain of
its own); a bag written with rosbags, with the types read from the package's .msg files, is
read back by the project's bag reader, and CDR written by either library decodes in the other.
"""

from __future__ import annotations

import math
import subprocess
import sys
import time

from node_support import local_dds, new_domain, REPO
import pytest
from rclpy.executors import SingleThreadedExecutor
from rclpy.serialization import deserialize_message, serialize_message
from rosbags.rosbag2 import Writer
from test_candidates_schema import document, T
from vdna_pr_msgs import msg as vmsg

from vdna_pr_ros.io import bagio
from vdna_pr_ros.matching.decision import LoopDecision
from vdna_pr_ros.ros import candidates as cand
from vdna_pr_ros.ros import recorded, typed_messages
from vdna_pr_ros.ros.replay import ContextNode, reliable
from vdna_pr_ros.verification import PairResult, REJECTED, VERIFIED

NAMES = ('PlaceCandidates', 'PlaceCandidate', 'LoopClosure', 'Verification',
         'VerificationSettings', 'MatchingSummary', 'Acceptance')


def rich_document() -> dict:
    """Return a v5 document with a verified relative pose, a pose, a store candidate."""
    pose = PairResult(VERIFIED, 50, 40, (0.0, 0.1, 0.0, 0.995), (1.0, 0.0, 0.0), 'homography',
                      frame_offset=2, map_entry=0, query_key=T - 2)
    doc = document([pose, PairResult(REJECTED, 12)], False,
                   closure=LoopDecision(True, True, 'verification', 'orb', 0.9))
    doc['candidates'][0]['pose'] = cand.pose_dict([1.0, 2.0, 0.5, 0.0, 0.0, 0.6, 0.8])
    doc['candidates'][1].update(origin='store', robot='/r2/vpr_node', session='s1',
                                distance=None)
    return cand.parse(cand.dumps(doc))


def samples() -> dict:
    """Return one filled message of every type."""
    doc = rich_document()
    typed = typed_messages.candidates_msg(doc)
    return {'PlaceCandidates': typed, 'PlaceCandidate': typed.candidates[0],
            'LoopClosure': typed_messages.loop_closure_msg(doc),
            'Verification': typed.candidates[0].verification,
            'VerificationSettings': typed.verification, 'MatchingSummary': typed.matching,
            'Acceptance': typed.acceptance}


def test_document_round_trips_through_place_candidates():
    doc = rich_document()
    typed = typed_messages.candidates_msg(doc)
    assert typed_messages.document_from(typed) == doc
    assert math.isnan(typed.candidates[1].distance)  # not among the window's nearest
    assert typed.candidates[1].robot == '/r2/vpr_node' and not typed.candidates[1].has_pose
    assert typed.candidates[0].verification.model == vmsg.Verification.MODEL_HOMOGRAPHY
    assert typed.candidates[1].verification.map_entry == vmsg.Verification.NO_ENTRY
    assert typed.loop_closure and typed.confidence == 0.9 and typed.verifier == 'orb'


def test_loop_closure_joins_the_verifying_pair():
    closure = typed_messages.loop_closure_msg(rich_document())
    got = typed_messages.closure_dict(closure)
    assert (got['query_stamp_ns'], got['map_entry'], got['map_stamp_ns'],
            got['frame_offset']) == (T - 2, 0, T, 2)
    assert got['decided_by'] == 'verification' and got['confidence'] == 0.9
    assert closure.has_map_pose and closure.map_pose.position.y == 2.0
    assert closure.has_relative_pose and closure.relative_pose.pose.position.x == 1.0
    cov = list(closure.relative_pose.covariance)
    assert cov[0] == cov[7] == cov[14] == vmsg.LoopClosure.TRANSLATION_VARIANCE
    assert cov[21] == cov[28] == cov[35] == vmsg.LoopClosure.ROTATION_VARIANCE
    assert sum(cov) == pytest.approx(3 * (cov[0] + cov[21]))  # diagonal only
    rejected = cand.parse(cand.dumps(document([None, None], False, closure=LoopDecision(
        True, False, 'verification'))))
    assert typed_messages.loop_closure_msg(rejected) is None  # accepted, not verified


def test_every_message_crosses_processes(tmp_path, monkeypatch):
    domain = new_domain()
    local_dds(monkeypatch, domain)
    child = subprocess.Popen([sys.executable, str(REPO / 'test' / 'typed_echo.py'), *NAMES],
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    client = ContextNode('typed_client', domain)
    executor = SingleThreadedExecutor(context=client.context)
    executor.add_node(client.node)
    try:
        sent, got, pubs = samples(), {}, {}
        for name in NAMES:
            cls = getattr(vmsg, name)
            pubs[name] = client.node.create_publisher(cls, f'/echo_in/{name}', reliable(10))
            client.node.create_subscription(
                cls, f'/echo_out/{name}', lambda m, n=name: got.setdefault(n, m), reliable(10))
        deadline = time.monotonic() + 60
        while len(got) < len(NAMES) and time.monotonic() < deadline:
            assert child.poll() is None, child.stdout.read().decode(errors='replace')
            for name in NAMES:
                if name not in got and pubs[name].get_subscription_count():
                    pubs[name].publish(sent[name])
            executor.spin_once(timeout_sec=0.2)
        assert sorted(got) == sorted(NAMES)
        for name in NAMES:  # bytes: a NaN field (an unknown distance) never equals itself
            assert serialize_message(got[name]) == serialize_message(sent[name]), name
        assert typed_messages.document_from(got['PlaceCandidates']) == rich_document()
    finally:
        child.terminate()
        child.wait(10)
        executor.shutdown()
        client.close()


def test_bag_written_with_rosbags_reads_back(tmp_path):
    store = bagio.typestore()
    assert {f'vdna_pr_msgs/msg/{n}' for n in NAMES} <= set(store.types)
    doc, typed = rich_document(), samples()
    bag = tmp_path / 'node_topics'
    with Writer(bag, version=9) as writer:
        conns = {name: writer.add_connection(f'/vpr_node/{topic}', f'vdna_pr_msgs/msg/{name}',
                                             typestore=store)
                 for name, topic in (('PlaceCandidates', 'candidates'),
                                     ('LoopClosure', 'loop_closures'))}
        for i, name in enumerate(conns):
            # one message as rclpy writes it (what ros2 bag record stores) ...
            raw = serialize_message(typed[name])
            writer.write(conns[name], T + i, raw)
            # ... and the same one re-encoded by rosbags from the .msg definitions
            again = store.serialize_cdr(store.deserialize_cdr(raw, f'vdna_pr_msgs/msg/{name}'),
                                        f'vdna_pr_msgs/msg/{name}')
            back = deserialize_message(bytes(again), getattr(vmsg, name))
            assert plain(back) == plain(typed[name]), name
            writer.write(conns[name], T + 10 + i, bytes(again))
    assert recorded.read_candidates(bag) == [doc, doc]
    closures = recorded.read_loop_closures(bag)
    want = typed_messages.closure_dict(typed['LoopClosure'])
    assert closures == [want, want] and want['map_entry'] == 0


def plain(msg) -> dict:
    """Return a PlaceCandidates' document or a LoopClosure's dict (NaN-free, comparable)."""
    if isinstance(msg, vmsg.PlaceCandidates):
        return typed_messages.document_from(msg)
    return typed_messages.closure_dict(msg)


def test_msg_files_are_found_in_the_checkout():
    folder = bagio.msg_folder()
    assert folder == REPO / 'vdna_pr_msgs' / 'msg'
    assert {p.stem for p in folder.glob('*.msg')} == set(NAMES)


def test_missing_build_is_one_clear_error(tmp_path):
    """Without the install on PYTHONPATH, the interfaces say how to build them."""
    env = {'PATH': '/usr/bin:/bin', 'HOME': str(tmp_path), 'PYTHONPATH': str(REPO)}
    done = subprocess.run(
        [sys.executable, '-c', 'from vdna_pr_ros.cli.common import run\n'
         'import sys\n'
         'sys.exit(run(lambda: __import__("vdna_pr_ros.ros.replay")))'],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 1, done.stderr
    assert 'Traceback' not in done.stderr
    assert 'ERROR: cannot import the vdna_pr_msgs messages' in done.stderr
    assert 'bash scripts/setup.sh' in done.stderr

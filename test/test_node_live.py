"""
Across processes on the shared bags: live Recall@1 of the node vs ``vdna-pr-eval`` offline.

The map is built by ``vdna-pr-map`` from the day_right bag (raw Image, .db3) with the shared
MobileNetV2; a publisher in this process plays every frame of the day_left bag
(CompressedImage, .mcap) into the node over DDS at the bags' own 4 Hz; the candidates are
checked against the JSON schema and scored with the same ground truth (+-2 frames) as the
offline evaluation of the same data (verification off). The map carries ORB features
(vdna-pr-map's default): a second run plays every other frame at 2 Hz with the node's default
verify settings and checks the verified candidates against the ground truth (within 6 frames:
the GP walks overlap geometrically beyond the +-2 frames of the place ground truth); a third
plays every frame with every default (sequence matching on), where a candidate can be verified
by a frame of its sequence's earlier windows.
"""

from __future__ import annotations

import json
from pathlib import Path
import re

from conftest import require_shared
from node_support import RunningNode
import pytest

from vdna_pr_ros.cli import eval as eval_cli
from vdna_pr_ros.cli import map as map_cli
from vdna_pr_ros.config import VerifyConfig
from vdna_pr_ros.evaluation.live import live_recall, LiveRun, summarise
from vdna_pr_ros.maps.build import map_calibration
from vdna_pr_ros.maps.map_db import MapDatabase
from vdna_pr_ros.matching.decision import EVIDENCE
from vdna_pr_ros.ros import candidates as cand
from vdna_pr_ros.ros import typed_messages
from vdna_pr_ros.ros.candidates import SCHEMA_VERSION
from vdna_pr_ros.ros.messages import String, time_to_ns
from vdna_pr_ros.ros.replay import read_bag_images

RATE_HZ = 4.0
#: Live and offline R@1 (and accepted fraction) may differ by this much.
POINTS = 0.01
#: Live R@1 with the default matching stage, verification off: measured 0.995-1.0 (1.0 on
#: 2026-12-19 at load average 12); the floor leaves 0.015 (3 of 196 windows).
LIVE_R1_FLOOR = 0.98
#: Accepted windows (of 196) without verification: measured 194 (as offline); margin 4.
ACCEPTED_FLOOR = 190
#: Accepted and verified windows (of 196) with every default: measured 189 (load average
#: 8-12; a window the verifier has no time for is not verified); margin 4.
VERIFIED_FLOOR = 185


@pytest.fixture(scope='module')
def shared_map(tmp_path_factory):
    """Build the day_right map (ORB features included) and score day_left offline, once."""
    tmp_path = tmp_path_factory.mktemp('live')
    model = require_shared('models', 'mobilenet_v2_1.0_224.onnx')
    right = require_shared('data', 'bags', 'gardens_point_day_right')
    left = require_shared('data', 'bags', 'gardens_point_day_left')
    common = ['--backbone', f'onnx:{model}', '--method', 'vdna-quantile', '--seq-len', '5',
              '--cache-dir', str(tmp_path / 'cache')]
    map_path = tmp_path / 'map.pt'
    assert map_cli.main(['--map-source', str(right), '--out', str(map_path), *common]) == 0
    # The map's own (domain) calibration: eval then reuses the map traverse's cached features.
    calibration = tmp_path / 'calibration.pt'
    map_calibration(MapDatabase.load(map_path)).save(calibration)
    results = tmp_path / 'offline.json'
    assert eval_cli.main(['--map-source', str(right), '--query-source', str(left),
                          '--calibration', str(calibration), '--tolerance-frames', '2',
                          '--json', str(results), *common]) == 0
    offline = json.loads(results.read_text())
    queries = read_bag_images(left)
    assert len(queries.messages) == 200 and queries.transport == 'compressed'
    return map_path, offline, queries


def play(tmp_path, monkeypatch, map_path, queries, messages, rate, lockstep=None,
         summary=None, **extra) -> list[dict]:
    """
    Replay ``messages`` into a node on the map; return the valid documents.

    ``summary`` (a dict): filled with the run's ``vdna-pr-live`` summary, scored against the
    place ground truth (+-2 frames, any frame of the windows): recall, and the precision of
    the accepted and of the accepted-and-verified windows.
    """
    overrides = {'node.map_path': str(map_path), 'node.image_topic': queries.topic,
                 'node.image_transport': 'compressed', 'node.qos': 'reliable',
                 'node.top_k': 10, **extra}
    with RunningNode(tmp_path, monkeypatch, overrides, transport='compressed') as node:
        cli = node.client
        cli.play(messages, rate, lockstep_after=lockstep, lockstep_timeout=30.0)
        cli.wait_quiet(3.0, timeout=60)
        docs = list(cli.docs)
        assert not cli.invalid
        assert node.proc.poll() is None, node.log()
        if summary is not None:
            frame_of = {stamp: i for i, stamp in enumerate(queries.stamps_ns)}
            run = LiveRun(list(cli.docs), len(cli.invalid), None, len(messages), rate, 0.0)
            summary.update(summarise(run, frame_of, MapDatabase.load(map_path).frame_indices,
                                     2).to_dict())
    return docs


def test_live_recall_matches_offline_evaluation(tmp_path, monkeypatch, shared_map):
    map_path, offline_results, queries = shared_map
    offline = offline_results['recall']['all_queries']['1']
    offline_accepted = offline_results['precision']['operating_point']['accepted_fraction']
    # verification off: this test is about the descriptor path (see the next test); lockstep
    # from the L-th frame: a loaded machine slows the replay instead of dropping frames, so
    # the node sees the very stream the offline evaluation reads (default matching stage)
    summary = {}
    docs = play(tmp_path, monkeypatch, map_path, queries, queries.messages, RATE_HZ,
                lockstep=4, summary=summary, **{'verify.enabled': False})
    assert len(docs) >= 195, f'{len(docs)} windows for 196 possible'
    assert all(d['schema_version'] == SCHEMA_VERSION for d in docs)
    assert all(d['window']['length'] == 5 and len(d['candidates']) == 10 for d in docs)
    db = MapDatabase.load(map_path)
    frame_of = {stamp: i for i, stamp in enumerate(queries.stamps_ns)}
    live = live_recall(docs, frame_of, db.frame_indices, tolerance=2).to_dict()
    live_r1 = live['all_queries']['1']
    live_accepted = sum(d['accepted'] for d in docs) / len(docs)
    print(f'live R@1 {live_r1:.3f} vs offline R@1 {offline:.3f} ({len(docs)} windows); '
          f'accepted live {live_accepted:.3f} vs offline {offline_accepted:.3f}')
    assert all(d['matching']['normalisation'] == 'standardise' for d in docs)
    assert abs(live_r1 - offline) <= POINTS, (live_r1, offline)
    assert abs(live_accepted - offline_accepted) <= POINTS, (live_accepted, offline_accepted)
    print(f"accepted {summary['accepted']} windows, precision {summary['accepted_precision']}")
    assert live_r1 >= LIVE_R1_FLOOR  # was > 0.5
    # every accepted window's rank 1 is the right place (measured: 194 of 194)
    assert summary['accepted'] >= ACCEPTED_FLOOR and summary['accepted_precision'] == 1.0
    assert all(not d['verification']['enabled'] for d in docs)


def test_live_node_publishes_verified_candidates(tmp_path, monkeypatch, shared_map):
    """With the default verify settings the node verifies the top candidates on the bags."""
    map_path, _, queries = shared_map
    # every other frame is twice the map's speed, outside the default sequence speed range:
    # single windows here, so that the candidates verified are the descriptor's own
    docs = play(tmp_path, monkeypatch, map_path, queries, queries.messages[::2][:60], 2.0,
                **{'matching.sequence_length': 1, 'matching.agree_k': 1,
                   'matching.agree_m': 1})
    assert len(docs) >= 40, f'{len(docs)} windows for 56 possible'
    db = MapDatabase.load(map_path)
    frame_of = {stamp: i for i, stamp in enumerate(queries.stamps_ns)}
    check_verified(docs, frame_of, db.frame_indices[:, -1])


def check_verified(docs: list[dict], frame_of: dict, map_frames) -> None:
    """Check that verified candidates exist, are almost all the right place, and were timed."""
    statuses = [c['verification']['status'] for d in docs for c in d['candidates'][:5]]
    offsets = [abs(int(map_frames[c['entry']]) - frame_of[d['header']['stamp_ns']])
               for d in docs for c in d['candidates'] if c['verification']['verified']]
    near = sum(o <= 6 for o in offsets)
    first = sum(d['verification']['verified'] for d in docs)
    # verify.rerank is off by default: a verified candidate keeps its descriptor rank
    some = sum(any(c['verification']['verified'] for c in d['candidates']) for d in docs)
    timed = [d for d in docs if 'verify' in d['latency_ms']]
    print(f'verified: {len(offsets)} candidates in {len(docs)} windows, {near} within 6 '
          f'frames; first candidate verified in {first} windows, some in {some}; '
          f'{len(timed)} verified in '
          f'time; statuses { {s: statuses.count(s) for s in set(statuses)} }')
    assert all(d['verification']['enabled'] and d['verification']['features'] == 'orb'
               for d in docs)
    assert 'not_available' not in statuses
    # a window the verifier had no time for is published with its candidates skipped
    assert all(c['verification']['status'] == 'skipped' for d in docs if d not in timed
               for c in d['candidates'][:5])
    assert len(timed) >= 0.5 * len(docs)
    assert some >= 0.3 * len(timed) and near >= 0.95 * len(offsets)
    # a verified pair names its frames: the query's frame_offset back, and the map entry
    # holding the map frame as far back (one entry per frame in this map: entry - offset);
    # an off-speed path's pair may be localised to a neighbour (verify.localise_radius)
    radius = VerifyConfig().localise_radius
    for d in docs:
        for c in d['candidates']:
            check = c['verification']
            if check['verified']:
                assert check['frame_offset'] < d['window']['length']
                moved = check['map_entry'] - (c['entry'] - check['frame_offset'])
                assert abs(moved) <= (0 if c['speed'] == 1.0 else radius), check


def test_live_node_verifies_with_the_frames_of_the_sequence(tmp_path, monkeypatch, shared_map):
    """Defaults on the bags: rank 1 verified in almost every window, some by earlier windows."""
    map_path, _, queries = shared_map
    summary = {}
    docs = play(tmp_path, monkeypatch, map_path, queries, queries.messages, RATE_HZ,
                lockstep=4, summary=summary)
    assert len(docs) >= 190, f'{len(docs)} windows for 196 possible'
    print(f"accepted {summary['accepted']} windows, precision {summary['accepted_precision']};"
          f" accepted and verified {summary['verified_accepted']}, precision "
          f"{summary['verified_precision']}")
    # the loop closures a back-end would take (accepted and rank 1 verified) are all right
    # (measured: 189 of them, precision 1.0), as are the accepted ones (194, precision 1.0)
    assert summary['accepted_precision'] == 1.0 and summary['verified_precision'] == 1.0
    assert summary['verified_accepted'] >= VERIFIED_FLOOR
    db = MapDatabase.load(map_path)
    frame_of = {stamp: i for i, stamp in enumerate(queries.stamps_ns)}
    map_frames = db.frame_indices[:, -1]
    timed = [d for d in docs if 'verify' in d['latency_ms']]
    first = [d['candidates'][0]['verification'] for d in timed if d['candidates']]
    verified = [v for v in first if v['verified']]
    older = [v for v in verified if v['frame_offset'] >= 5]
    print(f'rank 1 verified in {len(verified)} of {len(timed)} verified windows '
          f'({len(docs)} published), {len(older)} by a frame before the window')
    assert len(timed) >= 0.9 * len(docs)
    assert len(verified) >= 0.9 * len(timed) and older
    for d in timed:
        newest = frame_of[d['header']['stamp_ns']]
        for c in d['candidates']:
            check = c['verification']
            if not check['verified']:
                continue
            query_frame = frame_of[check['query_stamp_ns']]
            # the pair's query frame is frame_offset frames back in the stream
            assert query_frame == newest - check['frame_offset'], check
            if check['frame_offset'] < d['window']['length']:
                assert check['query_stamp_ns'] == \
                    d['window']['stamps_ns'][-1 - check['frame_offset']]
            # and the two frames of the pair show one place
            assert abs(int(map_frames[check['map_entry']]) - query_frame) <= 6, check


@pytest.fixture(scope='module')
def typed_run(tmp_path_factory, shared_map):
    """
    Every frame with every default and the deprecated JSON on; return what came back.

    (typed documents, JSON documents, LoopClosure messages, the node's topic types)
    """
    map_path, _, queries = shared_map
    tmp_path = tmp_path_factory.mktemp('typed')
    overrides = {'node.map_path': str(map_path), 'node.image_topic': queries.topic,
                 'node.image_transport': 'compressed', 'node.qos': 'reliable',
                 'node.top_k': 10, 'node.publish_json': True}
    with pytest.MonkeyPatch.context() as monkeypatch, \
            RunningNode(tmp_path, monkeypatch, overrides, transport='compressed') as node:
        cli = node.client
        texts = cli.collect(String, '/vpr_node/candidates_json', 1000)
        cli.play(queries.messages, RATE_HZ, lockstep_after=4, lockstep_timeout=30.0)
        cli.wait_quiet(3.0, timeout=60)
        types = dict(cli.node.get_topic_names_and_types())
        assert not cli.invalid and node.proc.poll() is None, node.log()
        return list(cli.docs), [cand.parse(m.data) for m in texts], list(cli.closures), types


def test_typed_messages_carry_the_json_documents(shared_map, typed_run):
    """Check PlaceCandidates against the JSON, field for field, and each LoopClosure too."""
    map_path, _, queries = shared_map
    docs, jsons, closures, types = typed_run
    assert types['/vpr_node/candidates'] == ['vdna_pr_msgs/msg/PlaceCandidates']
    assert types['/vpr_node/loop_closures'] == ['vdna_pr_msgs/msg/LoopClosure']
    assert types['/vpr_node/markers'] == ['visualization_msgs/msg/MarkerArray']
    assert len(docs) == len(jsons) >= 190
    db = MapDatabase.load(map_path)
    for typed, text in zip(docs, jsons):
        typed, text = dict(typed), dict(text)
        typed_block, json_block = typed.pop('loop_closure'), dict(text.pop('loop_closure'))
        assert typed == text
        if typed_block['map_stamp_ns'] is None:  # an older pair: the stamp is the message's
            json_block['map_stamp_ns'] = None
        assert typed_block == json_block
    by_stamp = {d['header']['stamp_ns']: d for d in jsons}
    decided = [d for d in jsons if d['loop_closure']['loop_closure']]
    print(f'{len(closures)} LoopClosure messages for {len(decided)} decided windows of '
          f'{len(docs)}')
    assert len(closures) == len(decided) >= VERIFIED_FLOOR
    for msg in closures:
        got = typed_messages.closure_dict(msg)
        doc = by_stamp[got['stamp_ns']]
        block, best = doc['loop_closure'], doc['candidates'][0]
        # accepted, or verified by ORB without the acceptance (verify.close_unaccepted)
        assert block['loop_closure'] and (doc['accepted'] or block['decided_by'] == 'verification')
        for key in ('query_stamp_ns', 'map_entry', 'map_stamp_ns', 'frame_offset', 'origin',
                    'decided_by', 'verifier', 'confidence'):
            assert got[key] == block[key], key
        assert got['map_stamp_ns'] == db.stamps_ns[got['map_entry'], -1]
        assert got['query_stamp_ns'] in queries.stamps_ns
        assert (got['frame_id'], got['map_id'], got['map_version'], got['map_frame_id']) == (
            doc['header']['frame_id'], doc['map']['id'], doc['map']['version'], 'map')
        assert (got['candidate_entry'], got['sequence_score'], got['inliers']) == (
            best['entry'], best['sequence_score'], best['verification']['inliers'])
        assert got['decided_by'] in EVIDENCE and got['decided_by'] == 'verification'
        # the bags carry no poses and no camera_info: no map pose, no relative pose
        assert got['map_pose'] is None and got['relative_pose'] is None
        assert not doc['verification']['intrinsics']
    # live recall is the same from either transport
    frame_of = {stamp: i for i, stamp in enumerate(queries.stamps_ns)}
    assert live_recall(docs, frame_of, db.frame_indices, 2).to_dict() == \
        live_recall(jsons, frame_of, db.frame_indices, 2).to_dict()


def readme_between_factor():
    """Return the README's ``between_factor`` (its python block, run as written)."""
    text = (Path(__file__).resolve().parents[1] / 'README.md').read_text()
    block = next(b for b in re.findall(r'^```python\n(.*?)^```', text, re.M | re.S)
                 if 'def between_factor' in b)
    namespace: dict = {}
    exec(compile(block, 'README.md', 'exec'), namespace)  # noqa: S102 (the README's own code)
    return namespace['between_factor']


def test_loop_closures_become_pose_graph_between_factors(shared_map, typed_run):
    """A back-end's graph: odometry along both walks, one between-factor per LoopClosure."""
    import gtsam
    import numpy as np
    map_path, _, queries = shared_map
    closures = typed_run[2]
    between_factor = readme_between_factor()
    db = MapDatabase.load(map_path)
    Q, M = gtsam.symbol_shorthand.Q, gtsam.symbol_shorthand.M
    query_frame = {stamp: i for i, stamp in enumerate(queries.stamps_ns)}
    map_frame = {int(s): int(f) for s, f in zip(db.stamps_ns[:, -1], db.frame_indices[:, -1])}
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    step = gtsam.Pose3(gtsam.Rot3(), np.array([0.0, 0.0, 1.0]))  # synthetic: 1 m ahead
    odometry = gtsam.noiseModel.Isotropic.Sigma(6, 0.1)
    # the query walk starts 50 m off: only the loop closures can bring it onto the map's
    for key, frames, start in ((Q, len(queries.stamps_ns), 50.0),
                               (M, max(map_frame.values()) + 1, 0.0)):
        for i in range(frames):
            values.insert(key(i), gtsam.Pose3(gtsam.Rot3(), np.array([0.0, 0.0, start + i])))
            if i:
                graph.add(gtsam.BetweenFactorPose3(key(i - 1), key(i), step, odometry))
    graph.add(gtsam.PriorFactorPose3(M(0), gtsam.Pose3(),
                                     gtsam.noiseModel.Isotropic.Sigma(6, 1e-3)))
    before = graph.size()
    for msg in closures:
        stamp_q = time_to_ns(msg.query_stamp)
        stamp_m = time_to_ns(msg.map_stamp)
        factor = between_factor(msg, Q(query_frame[stamp_q]), M(map_frame[stamp_m]))
        graph.add(factor)
        # the factor joins exactly the two frames the message names ...
        assert list(factor.keys()) == [Q(query_frame[stamp_q]), M(map_frame[stamp_m])]
        assert map_frame[stamp_m] == int(db.frame_indices[msg.map_entry, -1])
        # ... and they are one place (the walks are aligned frame for frame, +-6 frames)
        assert abs(query_frame[stamp_q] - map_frame[stamp_m]) <= 6
    assert graph.size() - before == len(closures) >= VERIFIED_FLOOR
    result = gtsam.LevenbergMarquardtOptimizer(graph, values).optimize()
    assert graph.error(result) <= graph.error(values)
    # the closures pull each query frame onto its map frame
    gaps = [abs(result.atPose3(Q(query_frame[time_to_ns(m.query_stamp)]))
                .translation()[2]
                - result.atPose3(M(map_frame[time_to_ns(m.map_stamp)]))
                .translation()[2]) for m in closures]
    print(f'{len(closures)} between-factors; median query-map gap after optimising '
          f'{np.median(gaps):.2f} m (50 m before)')
    assert np.median(gaps) < 6.0

"""The ~/candidates JSON, version 5: verification fields, re-ranked order, loop closures."""

from __future__ import annotations

import json

import pytest

from vdna_pr_ros.matching.decision import LoopDecision
from vdna_pr_ros.ros import candidates as cand
from vdna_pr_ros.verification import PairResult, REJECTED, VERIFIED

T = 1_600_000_000_000_000_000


def document(verifications: list, reranked: bool, distances=(0.1, 0.2), **kwargs) -> dict:
    """Build a two-candidate document; ``verifications`` are PairResults or None."""
    cands = [{'entry': i, 'stamp_ns': T + i, 'distance': d, 'origin': 'map', 'pose': None,
              'sequence_score': d, 'speed': 1.0,
              **({'verification': v.to_dict()} if v is not None else {})}
             for i, (d, v) in enumerate(zip(distances, verifications))]
    return cand.make_document(
        stamp_ns=T, frame_id='camera', window_stamps=[T - 1, T], method='vdna-quantile',
        map_info={'id': 'm', 'version': 0, 'size': 2, 'searched': 2, 'frame_id': 'map'},
        matching={'normalisation': 'standardise', 'sequence_length': 25, 'depth': 2,
                  'speed_min': 0.8, 'speed_max': 1.25},
        acceptance={'sequence_score': distances[0], 'ratio': 0.5, 'consistency': 1,
                    'accept_score': 1.0, 'accept_ratio': 0.964, 'agree_k': 1, 'agree_m': 1,
                    'accept_distance': 0.15},
        accepted=distances[0] <= 0.15, candidates=cands,
        latency_ms={'verify': 3.0, 'total': 9.0},
        verification=cand.verification_info(True, 'orb', 20, reranked, True), **kwargs)


def test_verified_candidate_with_pose_round_trips():
    pose = PairResult(VERIFIED, 50, 40, (0.0, 0.1, 0.0, 0.995), (1.0, 0.0, 0.0), 'essential')
    doc = document([pose, PairResult(REJECTED, 12)], reranked=False)
    parsed = cand.parse(cand.dumps(doc))
    assert parsed['schema_version'] == 5 and parsed['verification']['verified']
    first = parsed['candidates'][0]['verification']
    assert first['inliers'] == 40 and first['inlier_ratio'] == 0.8
    assert first['relative_pose']['scale'] == 'unknown'
    assert first['relative_pose']['translation_direction'] == {'x': 1.0, 'y': 0.0, 'z': 0.0}
    assert parsed['candidates'][1]['verification']['relative_pose'] is None


def test_unverified_candidates_default_to_off_and_rerank_allows_any_order():
    doc = cand.parse(cand.dumps(document([None, None], reranked=False)))
    assert [c['verification']['status'] for c in doc['candidates']] == ['off', 'off']
    assert not doc['verification']['verified']
    swapped = document([PairResult(VERIFIED, 30, 25), PairResult(REJECTED)], reranked=True,
                       distances=(0.3, 0.1))
    assert cand.parse(cand.dumps(swapped))['verification']['reranked']
    swapped['verification']['reranked'] = False
    with pytest.raises(ValueError, match='not ascending'):
        cand.validate(swapped)


def test_bad_verification_fields_are_named():
    doc = json.loads(cand.dumps(document([PairResult(VERIFIED, 30, 25), None], False)))
    doc['candidates'][0]['verification']['status'] = 'maybe'
    with pytest.raises(ValueError, match=r'candidates\[0\]\.verification\.status'):
        cand.validate(doc)
    del doc['candidates'][0]['verification']
    with pytest.raises(ValueError, match='missing key'):
        cand.validate(doc)
    old = json.loads(cand.dumps(document([None, None], False)))
    old['schema_version'] = 1
    with pytest.raises(ValueError, match='understands version 5'):
        cand.validate(old)


def test_verified_pair_names_its_query_frame():
    pair = PairResult(VERIFIED, 30, 25, frame_offset=7, map_entry=3, query_key=T - 7)
    doc = cand.parse(cand.dumps(document([pair, None], False)))
    first = doc['candidates'][0]['verification']
    assert (first['frame_offset'], first['map_entry'], first['query_stamp_ns']) == (7, 3, T - 7)
    assert doc['candidates'][1]['verification']['query_stamp_ns'] is None
    bad = json.loads(cand.dumps(document([pair, None], False)))
    bad['candidates'][0]['verification']['query_stamp_ns'] = 'yesterday'
    with pytest.raises(ValueError, match=r'verification\.query_stamp_ns'):
        cand.validate(bad)
    del bad['candidates'][0]['verification']['query_stamp_ns']
    with pytest.raises(ValueError, match='missing key'):
        cand.validate(bad)


def test_loop_closure_block_names_the_verifying_pair():
    pair = PairResult(VERIFIED, 30, 25, frame_offset=7, map_entry=3, query_key=T - 7,
                      model='homography')
    closure = LoopDecision(True, True, 'verification', 'orb', 0.875)
    doc = cand.parse(cand.dumps(document([pair, None], False, closure=closure,
                                         entry_stamp=lambda entry: T + 100 * entry)))
    assert doc['loop_closure'] == {
        'loop_closure': True, 'decided_by': 'verification', 'verifier': 'orb',
        'confidence': 0.875, 'origin': 'map', 'query_stamp_ns': T - 7, 'map_entry': 3,
        'map_stamp_ns': T + 300, 'frame_offset': 7}
    assert doc['candidates'][0]['verification']['model'] == 'homography'


def test_loop_closure_block_without_verification_or_calibration():
    closure = LoopDecision(True, True, 'sequence')  # confidence NaN: no calibration
    block = cand.parse(cand.dumps(document([None, None], False, closure=closure)))['loop_closure']
    assert block['confidence'] is None and block['verifier'] == ''
    assert (block['query_stamp_ns'], block['map_entry'], block['map_stamp_ns'],
            block['frame_offset']) == (T, 0, T, 0)
    rejected = LoopDecision(False, False, 'sequence', confidence=0.1)
    block = cand.parse(cand.dumps(document([None, None], False, closure=rejected)))['loop_closure']
    assert not block['loop_closure'] and block['confidence'] == 0.1
    assert block['map_entry'] is None and block['query_stamp_ns'] is None
    bad = json.loads(cand.dumps(document([None, None], False, closure=closure)))
    bad['loop_closure']['decided_by'] = 'hunch'
    with pytest.raises(ValueError, match=r'loop_closure\.decided_by'):
        cand.validate(bad)

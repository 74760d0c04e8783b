"""The ``~/candidates`` JSON v4: the matching fields (sequence score, acceptance)."""

import pytest

from vdna_pr_ros.ros import candidates as cand


def _doc(accepted=True, scores=(0.3, 0.5), distance=0.2):
    rows = [{'entry': 4 + i, 'stamp_ns': 100 + i, 'distance': distance if i == 0 else None,
             'sequence_score': s, 'speed': 1.0, 'origin': 'map', 'pose': None}
            for i, s in enumerate(scores)]
    return cand.make_document(
        stamp_ns=1_600_000_000_250_000_000, frame_id='camera', window_stamps=[1, 2, 3],
        map_info={'id': 'm', 'version': 0, 'size': 10, 'searched': 10, 'frame_id': 'map'},
        method='vdna-quantile',
        matching={'normalisation': 'standardise', 'sequence_length': 25, 'depth': 3,
                  'speed_min': 0.8, 'speed_max': 1.25},
        acceptance={'sequence_score': scores[0], 'ratio': 0.6, 'consistency': 3,
                    'accept_score': 1.0, 'accept_ratio': 0.964, 'agree_k': 3, 'agree_m': 3,
                    'accept_distance': 0.0},
        accepted=accepted, candidates=rows, latency_ms={'total': 12.0})


def test_v2_document_round_trip_and_fields():
    doc = cand.parse(cand.dumps(_doc()))
    assert doc['schema_version'] == 5 == cand.SCHEMA_VERSION
    assert doc['accepted'] and [c['accepted'] for c in doc['candidates']] == [True, False]
    assert doc['candidates'][1]['distance'] is None  # outside this window's shortlist
    assert doc['acceptance']['ratio'] == 0.6 and doc['matching']['depth'] == 3
    rejected = cand.parse(cand.dumps(_doc(accepted=False)))
    assert not rejected['accepted'] and not any(c['accepted'] for c in rejected['candidates'])


def test_v5_validation_names_the_problem():
    doc = _doc()
    doc['candidates'][1]['sequence_score'] = 0.1
    with pytest.raises(ValueError, match='sequence scores .* are not ascending'):
        cand.validate(doc)
    doc = _doc()
    doc['candidates'][1]['accepted'] = True
    with pytest.raises(ValueError, match='only the best can be accepted'):
        cand.validate(doc)
    doc = _doc()
    del doc['acceptance']['ratio']
    with pytest.raises(ValueError, match=r'candidates.acceptance: missing key\(s\) \[.ratio.\]'):
        cand.validate(doc)
    doc = _doc()
    doc['schema_version'] = 1
    with pytest.raises(ValueError, match='reader understands version 5'):
        cand.validate(doc)
    assert cand.JSON_SCHEMA['properties']['schema_version'] == {'const': 5}


def test_live_summary_reports_precision_and_recall_at_full_precision():
    import numpy as np

    from vdna_pr_ros.evaluation import live
    docs = []
    # four windows: two confident correct, one confident wrong, one rejected correct
    for q, (entry, ratio, accepted) in enumerate([(0, 0.2, True), (1, 0.3, True),
                                                  (9, 0.5, True), (3, 0.9, False)]):
        doc = _doc(accepted=accepted)
        doc['header']['stamp_ns'] = 1000 + q
        doc['candidates'][0]['entry'] = entry
        doc['acceptance']['ratio'] = ratio
        # verification on: the confident wrong window fails it, one correct one is verified
        doc['verification']['enabled'] = True
        doc['verification']['verified'] = q == 0
        doc['loop_closure'] = {**doc['loop_closure'], 'loop_closure': q == 0,
                               'decided_by': 'verification'}
        docs.append(doc)
    frame_of = {1000 + q: q for q in range(4)}
    run = live.LiveRun(docs, invalid=0, diagnostics=None, sent=4, rate_hz=4.0, took_s=1.0)
    summary = live.summarise(run, frame_of, np.arange(12), 0)
    out = summary.to_dict()
    assert out['accepted'] == 3 and out['accepted_precision'] == 2 / 3
    assert out['recall_at_100_precision'] == 0.5  # ratios 0.2, 0.3 before the wrong 0.5
    assert out['accepted_fraction'] == 0.75
    text = live.format_summary(summary)
    assert 'accepted 3 best matches, 66.7 % of them correct' in text
    assert 'recall at 100 % precision 50.0' in text
    assert out['verified_accepted'] == 1 and out['verified_precision'] == 1.0
    assert ('loop closures (to use) 1, 100.0 % of them correct; decided by '
            "{'verification': 1}") in text

"""Online loop closure: one walk replayed twice reports the revisits, never the recent past."""

from __future__ import annotations

from node_support import image_msgs, PERIOD, route, RunningNode, T0, tiny_calibration, tiny_params

N = 30
EXCLUDE_S = 3.0  # 12 frames at 4 Hz


def test_one_walk_twice_reports_revisits_not_recent_past(tmp_path, monkeypatch):
    walk = route(N, seed=21)
    calib = tiny_calibration(tmp_path / 'calib.pt', walk[:8])
    overrides = tiny_params(calib, online=True, exclude_recent_s=EXCLUDE_S,
                            accept_distance=1e-4, top_k=5)
    # every revisit must be reported from its first window on: single windows, no k-of-m
    # (a sequence of D windows needs about D / 2 windows on the revisited path to switch)
    # (a 30-frame walk: a 2-entry neighbourhood leaves the ratio test competitors from the
    # revisit's first window on, when 19 entries are searchable)
    overrides.update({'matching.sequence_length': 1, 'matching.agree_k': 1,
                      'matching.agree_m': 1, 'matching.neighbourhood': 2})
    # The second pass continues the clock: frame i is seen again at stamp (N + i) * PERIOD.
    msgs = image_msgs(walk + walk)
    with RunningNode(tmp_path, monkeypatch, overrides) as node:
        cli = node.client
        cli.play(msgs, rate_hz=10, lockstep_after=2)
        assert cli.wait_for_docs(2 * N - 2, timeout=60), node.log()
        docs = cli.docs
    stamp_of_entry = {}
    for doc in docs:
        query = doc['header']['stamp_ns']
        i = (query - T0) // PERIOD
        for cand in doc['candidates']:
            # Recent past never reported: every candidate is at least EXCLUDE_S older.
            assert query - cand['stamp_ns'] >= EXCLUDE_S * 1e9, (i, cand)
            assert cand['origin'] == 'online'
            stamp_of_entry[cand['entry']] = cand['stamp_ns']
        if i < N:
            assert not doc['accepted'], f'first pass frame {i} has no revisit to report'
    revisits = [d for d in docs if (d['header']['stamp_ns'] - T0) // PERIOD >= N + 2]
    assert len(revisits) == N - 2
    for doc in revisits:
        i = (doc['header']['stamp_ns'] - T0) // PERIOD - N
        best = doc['candidates'][0]
        assert doc['accepted'] and best['accepted'], (i, best)
        assert best['stamp_ns'] == T0 + i * PERIOD, f'revisit of frame {i} matched {best}'
        assert best['distance'] < 1e-5
    # While the first pass ran, fewer entries were searchable than stored (the gap).
    for doc in docs[:N - 2]:
        assert doc['map']['searched'] <= max(0, doc['map']['size'] - 12), doc['map']

"""Verification over the frame pairs a candidate claims, the pair memo, the node's rule."""

from __future__ import annotations

from conftest import require_shared
import numpy as np
from test_verification import plane_view, rotation, texture

from vdna_pr_ros.config import VerifyConfig
from vdna_pr_ros.evaluation.ground_truth import GroundTruth
from vdna_pr_ros.evaluation.verified import verified_scores
from vdna_pr_ros.io.images import read_image_file
from vdna_pr_ros.maps.map_db import MapDatabase
from vdna_pr_ros.pipeline.live_verify import LiveVerification
from vdna_pr_ros.pipeline.window_result import Result
from vdna_pr_ros.verification import (
    claim_order, claimed_frames, FeatureCache, FeatureExtractor, map_claim_frames, MapFrames,
    NOT_AVAILABLE, path_frames, query_claim_frames, QueryFrames, REJECTED, VERIFIED, Verifier)


class CountingExtractor(FeatureExtractor):
    """An ORB extractor that counts its calls (to check that frames are described once)."""

    calls = 0

    def extract(self, rgb):
        """Count, then extract."""
        type(self).calls += 1
        return super().extract(rgb)


def scene_pair(seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Return a textured view and the same scene from a camera turned by 6 degrees."""
    scene = texture(seed)
    return scene, plane_view(scene, rotation(6.0), np.array([0.2, 0.0, 0.05]), 2.0, 5.0)


def test_an_older_aligned_pair_verifies_a_window_whose_newest_frames_do_not():
    verifier = Verifier(VerifyConfig())
    ex = verifier.extractor
    views = [scene_pair(seed) for seed in (11, 12, 13)]
    blank = np.full_like(views[0][0], 128)  # the newest query frame sees nothing
    query = QueryFrames(ex, [(30, blank), (20, views[1][0]), (10, views[2][0])])
    pairs = [(7, ex.extract(views[0][1])), (6, ex.extract(views[1][1])),
             (5, ex.extract(views[2][1]))]
    (result,) = verifier.verify(query, [7], lambda entry, n: pairs[:n], budget_ms=0)
    assert result.status == VERIFIED and result.frame_offset == 1 and result.map_entry == 6
    doc = result.to_dict()
    assert doc['frame_offset'] == 1 and doc['map_entry'] == 6
    # the newest pair alone does not verify: what the window pairs add
    newest = Verifier(VerifyConfig(window_pairs=1))
    (alone,) = newest.verify(query, [7], lambda entry, n: pairs[:n], budget_ms=0)
    assert alone.status != VERIFIED and alone.frame_offset == 0


def test_an_off_speed_path_tries_the_claims_nearest_its_centre_first():
    # D = 25 windows of L = 5: 29 claims; claim k is in the window max(0, k - 4) back
    assert claim_order(29, 5, 1.0) == list(range(29))  # speed 1: newest first
    order = claim_order(29, 5, 1.12)
    assert sorted(order) == list(range(29))
    assert order[:3] == [16, 15, 17]  # the window 12 back is the centre; ties newest first
    assert order[-6:] == [0, 1, 2, 3, 4, 28]  # the newest window's and the oldest, farthest
    assert claim_order(5, 5, 0.8) == list(range(5))  # one window: no path to centre on
    # a path cut short (by the map's start) centres on the claims it has
    assert claim_order(9, 5, 0.8)[0] == 6


def test_an_ordered_candidate_reports_its_surest_verified_pair():
    verifier = Verifier(VerifyConfig())
    ex = verifier.extractor
    views = [scene_pair(seed) for seed in (21, 22, 23)]
    query = QueryFrames(ex, [(30 - 10 * k, views[k][0]) for k in range(3)])
    pairs = [(9 - k, ex.extract(views[k][1])) for k in range(3)]  # every pair verifies
    (newest,) = verifier.verify(query, [9], lambda entry, n: pairs[:n], budget_ms=0)
    assert newest.verified and (newest.frame_offset, newest.map_entry) == (0, 9)
    (surest,) = verifier.verify(query, [9], lambda entry, n: pairs[:n], budget_ms=0,
                                order_of=lambda rank, n: [2, 1, 0][:n])
    assert surest.verified and (surest.frame_offset, surest.map_entry) == (2, 7)
    assert surest.query_key == 10


def test_unrelated_windows_stay_rejected_and_report_their_best_pair():
    verifier = Verifier(VerifyConfig())
    ex = verifier.extractor
    query = QueryFrames(ex, [(k, texture(40 + k)) for k in range(3)])
    pairs = [(None, None), (4, ex.extract(texture(90))), (3, ex.extract(texture(91)))]
    (result,) = verifier.verify(query, [5], lambda entry, n: pairs[:n], budget_ms=0)
    assert result.status == REJECTED and result.frame_offset in (1, 2)
    (none,) = verifier.verify(query, [5], lambda entry, n: [(None, None)] * n, budget_ms=0)
    assert none.status == NOT_AVAILABLE


def test_query_frames_are_described_once_across_windows():
    ex = CountingExtractor()
    cache = FeatureCache(4)
    frames = [(s, texture(s)) for s in (1, 2, 3)]
    first = QueryFrames(ex, frames[::-1], cache)
    [first.features(k) for k in range(3)]
    second = QueryFrames(ex, [(4, texture(4))] + frames[::-1][:2], cache)
    [second.features(k) for k in range(3)]
    assert CountingExtractor.calls == 4  # frames 1, 2, 3, then only the new frame 4


def test_map_frames_find_the_entries_holding_a_windows_frames():
    seq_len, n = 3, 6
    db = MapDatabase(4, seq_len)
    stamps = np.arange(n)[:, None] + np.arange(-seq_len + 1, 1)[None, :] + 100
    db.extend(np.zeros((n, 4), np.float32), stamps, source='a')
    # a second traverse with the same stamps: its frames belong to its own entries
    db.extend(np.zeros((n, 4), np.float32), stamps, source='b')
    frames = MapFrames(db)
    assert frames.window_entries(4, 3) == [4, 3, 2]
    assert frames.window_entries(n + 4, 3) == [n + 4, n + 3, n + 2]
    assert frames.window_entries(1, 3) == [1, 0, None]  # frame 99 is no entry's newest
    # entries out of order (an online map): found by stamp, not by position
    db.extend(np.zeros((1, 4), np.float32), [[103, 104, 107]], source='a')
    assert frames.window_entries(2 * n, 3) == [2 * n, 4, 3]


def gt_of(correct: list[bool]) -> GroundTruth:
    """Ground truth where query i's only positive is entry i when ``correct[i]``, else 99."""
    return GroundTruth.from_lists([[i if ok else 99] for i, ok in enumerate(correct)], 100)


def test_scores_follow_the_nodes_rule_rank_one_accepted_and_verified():
    # four queries ranked [i, ...]; all rank-1s right but query 3's (its positive is entry 99)
    ranked = np.array([[0, 50], [1, 51], [2, 52], [3, 53]])
    distances = np.array([[0.1, 0.5], [0.2, 0.5], [0.3, 0.5], [0.05, 0.5]])
    gt = gt_of([True, True, True, False])
    precision = {'score': 'ratio', 'per_query': {'score': [0.1, 0.2, 0.3, 0.05],
                                                 'accepted': [True, True, False, True]}}
    verification = {'verified': np.array([[True, False], [False, True], [True, False],
                                          [False, False]]),
                    'inliers': np.array([[40, 0], [5, 30], [25, 0], [3, 2]]),
                    'matches': np.array([[90, 4], [11, 70], [60, 3], [9, 8]]),
                    'frame_offset': np.array([[0, -1], [-1, 0], [2, -1], [-1, -1]]),
                    'status': np.array([[VERIFIED, REJECTED], [REJECTED, VERIFIED],
                                        [VERIFIED, REJECTED], [REJECTED, REJECTED]]),
                    'time_ms': np.ones(4), 'statuses': {VERIFIED: 3, REJECTED: 5}}
    scores = verified_scores(ranked, distances, gt, verification, 0.0, 20, precision)
    plain, checked = scores['without_verification'], scores['with_verification']
    # without: the wrong query 3 has the surest score, so nothing is retrieved at 100 %
    assert plain['recall_at_100_precision'] == 0.0
    assert plain['operating_point']['retrieved'] == 3
    # with: query 1 is not verified at rank 1 (its rank 2 is: the node does not promote it)
    assert checked['operating_point']['retrieved'] == 1  # query 0 (query 2 not accepted)
    assert checked['recall_at_100_precision'] == 2 / 4  # queries 0 and 2 of 4 with a positive
    assert scores['verified_queries'] == 2 and scores['verified_in_top_k'] == 3
    assert scores['verified_by_frame_offset'] == {'0': 1, '1': 0, '2': 1}
    # each query's rank-1 evidence, for reading why a window did not close
    assert scores['rank1_status'] == [VERIFIED, REJECTED, VERIFIED, REJECTED]
    assert scores['rank1_matches'] == [90, 11, 60, 9]
    assert scores['rank1_correct'] == [True, True, True, False]
    assert scores['accepted'] == [True, True, False, True]
    assert scores['acceptance_score'] == [0.1, 0.2, 0.3, 0.05]


def test_a_sequence_claims_the_frames_of_its_earlier_windows():
    # depth 1: the window's own frames; depth D: D + L - 1 frames, each paired by the most
    # recent window holding it
    assert claimed_frames(3, 1) == [(0, 0), (0, 1), (0, 2)]
    assert claimed_frames(3, 4) == [(0, 0), (0, 1), (0, 2), (1, 2), (2, 2), (3, 2)]
    assert claimed_frames(3, 4, n=2) == [(0, 0), (0, 1)]
    # the map windows along the path, rounded as the sequence matcher rounds them
    assert path_frames(10, 1.0, 3, 4) == [(10, 0), (10, 1), (10, 2), (9, 2), (8, 2), (7, 2)]
    assert path_frames(10, 0.5, 3, 4) == [(10, 0), (10, 1), (10, 2), (10, 2), (9, 2), (8, 2)]
    assert path_frames(1, 1.0, 3, 4) == [(1, 0), (1, 1), (1, 2), (0, 2)]  # the map's start
    # on frame-number arrays (offline evaluation): windows of one stream, oldest first
    windows = np.arange(8)[:, None] + np.arange(3)[None, :]  # window i = frames i .. i + 2
    assert query_claim_frames(windows, 5, 4) == [7, 6, 5, 4, 3, 2]
    assert query_claim_frames(windows, 1, 4) == [3, 2, 1, 0]  # depth capped by the stream
    # windows 6, rint(4.75) = 5, rint(3.5) = 4 (half to even, as np.rint), rint(2.25) = 2
    assert map_claim_frames(windows, 6, 1.25, 4) == [8, 7, 6, 5, 4, 2]


def test_map_frames_follow_a_candidates_path():
    seq_len, n = 3, 12
    db = MapDatabase(4, seq_len)
    stamps = np.arange(n)[:, None] + np.arange(-seq_len + 1, 1)[None, :] + 100
    db.extend(np.zeros((n, 4), np.float32), stamps, source='a')
    frames = MapFrames(db)
    held = [e for e, _ in frames.pairs(10, 100, speed=1.0, depth=4)]
    assert held == [10, 9, 8, 7, 6, 5]
    # half speed: each map window is held by two query windows, then its older frames
    held = [e for e, _ in frames.pairs(10, 100, speed=0.5, depth=4)]
    assert held == [10, 9, 8, 8, 7, 6]
    assert [e for e, _ in frames.pairs(10, 2, speed=1.0, depth=4)] == [10, 9]


def test_an_earlier_window_of_the_sequence_verifies_when_the_window_cannot():
    verifier = Verifier(VerifyConfig())
    ex = verifier.extractor
    blank = np.full_like(texture(1), 128)
    scene, seen = scene_pair(21)
    # five query frames: the window (L = 3) sees nothing, the frame 4 before the newest does
    query = QueryFrames(ex, [(50 - k, blank) for k in range(4)] + [(46, scene)])
    pairs = [(20 - k, ex.extract(blank)) for k in range(4)] + [(16, ex.extract(seen))]
    (found,) = verifier.verify(query, [20], lambda entry, n: pairs[:n], budget_ms=0)
    assert found.status == VERIFIED and found.frame_offset == 4 and found.map_entry == 16
    assert found.to_dict()['query_stamp_ns'] == 46
    (window,) = Verifier(VerifyConfig(window_pairs=3)).verify(
        query, [20], lambda entry, n: pairs[:n], budget_ms=0)
    assert window.status != VERIFIED


def test_pair_outcomes_are_remembered_but_not_missing_features():
    verifier = Verifier(VerifyConfig())
    ex = verifier.extractor
    scene, seen = scene_pair(31)
    query = QueryFrames(ex, [(7, scene)])
    (missing,) = verifier.verify(query, [3], lambda entry, n: [(3, None)], budget_ms=0)
    assert missing.status == NOT_AVAILABLE and len(verifier.memo) == 0
    stored = [(3, ex.extract(seen))]  # the entry's features arrive later (online maps)
    (first,) = verifier.verify(query, [3], lambda entry, n: stored, budget_ms=0)
    assert first.status == VERIFIED and len(verifier.memo) == 1
    # asked again (the next window claims the same pair): the outcome, not a new RANSAC
    CountingExtractor.calls = 0
    again = QueryFrames(CountingExtractor(), [(7, scene)])
    (second,) = verifier.verify(again, [3], lambda entry, n: stored, budget_ms=0)
    assert (second.status, second.inliers, second.matches) == \
        (first.status, first.inliers, first.matches)
    assert CountingExtractor.calls == 0  # the query frame was not even described
    # frames without a key (newest-only callers) are never remembered
    verifier.memo.clear()
    verifier.verify_newest(ex.extract(scene), [3], lambda entry: stored[0][1], budget_ms=0)
    assert len(verifier.memo) == 0


def test_claims_keep_their_positions_when_map_and_query_windows_differ():
    # a query of L = 4 claims 6 frames at depth 3; a map of L = 2 holds only frames j < 2 of
    # each path window: the others are missing, position by position (never shifted)
    windows = np.arange(20)[:, None] + np.arange(2)[None, :]  # map window i = frames i, i + 1
    claimed = map_claim_frames(windows, 10, 0.5, 3, query_len=4)
    assert claimed == [11, 10, -1, -1, -1, -1]
    queries = np.arange(20)[:, None] + np.arange(4)[None, :]
    assert len(query_claim_frames(queries, 10, 3)) == len(claimed)
    # a query of L = 2 against a map of L = 4: the path's windows pair the older query frames
    long_windows = np.arange(20)[:, None] + np.arange(4)[None, :]
    assert map_claim_frames(long_windows, 10, 0.5, 3, query_len=2) == [13, 12, 12, 11]
    seq_len, n = 2, 12
    db = MapDatabase(4, seq_len)
    stamps = np.arange(n)[:, None] + np.arange(-seq_len + 1, 1)[None, :] + 100
    db.extend(np.zeros((n, 4), np.float32), stamps, source='a')
    held = [e for e, _ in MapFrames(db).pairs(10, 100, speed=1.0, depth=3, query_len=4)]
    assert held == [10, 9, None, None, None, None]


def test_map_frames_neighbours_stay_in_their_traverse_and_below_the_limit():
    ex = FeatureExtractor()
    db = MapDatabase(4, 1)
    db.extend(np.zeros((6, 4), np.float32), np.arange(6)[:, None] + 100, source='a')
    db.extend(np.zeros((3, 4), np.float32), np.arange(3)[:, None] + 100, source='b')
    frames = MapFrames(db)
    assert frames.neighbours(4, 2) == []  # no stored features: nothing to localise on
    blank = ex.extract(np.full((120, 160, 3), 128, np.uint8))
    db.attach_local_features(ex.describe(), {i: blank for i in range(len(db))})
    assert [e for e, _ in frames.neighbours(4, 2)] == [5, 3, 2]  # entry 6 is traverse b
    assert [e for e, _ in frames.neighbours(4, 2, limit=5)] == [3, 2]  # the search's bound
    assert [e for e, _ in frames.neighbours(7, 1)] == [8, 6]


def test_a_verified_pair_is_localised_to_the_centre_of_its_neighbours_inliers():
    corridor = require_shared('data', 'corridor')
    verifier = Verifier(VerifyConfig(localise_radius=2))
    ex = verifier.extractor
    ref = {j: ex.extract(read_image_file(corridor / 'ref' / f'{j:07d}.jpg'))
           for j in range(59, 67)}
    query = QueryFrames(ex, [(1061, read_image_file(corridor / 'query' / '0000061.jpg'))])
    # the path claims map frame 64 for query frame 61: verified, but 3 frames off (+-2 true)
    claimed = [(64, ref[64])]

    def neighbours(rank, entry, radius):
        return [(j, ref[j]) for s in range(1, radius + 1) for j in (entry + s, entry - s)
                if j in ref]

    (kept,) = verifier.verify(query, [64], lambda e, n: claimed, budget_ms=0)
    assert kept.verified and kept.map_entry == 64  # no neighbours given: the claim
    (moved,) = verifier.verify(query, [64], lambda e, n: claimed, budget_ms=0,
                               neighbours_of=neighbours)
    assert moved.verified and 59 <= moved.map_entry <= 63 and moved.frame_offset == 0
    (off,) = Verifier(VerifyConfig(localise_radius=0)).verify(
        query, [64], lambda e, n: claimed, budget_ms=0, neighbours_of=neighbours)
    assert off.map_entry == 64


def test_an_unaccepted_claim_is_localised_to_its_neighbours_inlier_peak():
    corridor = require_shared('data', 'corridor')
    verifier = Verifier(VerifyConfig(localise_radius=1))
    ex = verifier.extractor
    ref = {j: ex.extract(read_image_file(corridor / 'ref' / f'{j:07d}.jpg')) for j in (10, 11, 12)}
    query = QueryFrames(ex, [(1008, read_image_file(corridor / 'query' / '0000008.jpg'))])
    # the Corridor stream's first closure: map frame 11 claimed for query frame 8; frame 10
    # has the most inliers, frame 12 more than 11, so the centre stays at 11 (3 off)
    claimed = [(11, ref[11])]

    def neighbours(rank, entry, radius):
        return [(j, ref[j]) for j in (entry + 1, entry - 1) if j in ref]

    def localised(peak: bool):
        (result,) = verifier.verify(query, [11], lambda e, n: claimed, budget_ms=0,
                                    neighbours_of=neighbours, peak_of=lambda rank: peak)
        return result
    centre, peak = localised(False), localised(True)
    assert centre.verified and peak.verified
    assert centre.map_entry == 11 and peak.map_entry == 10


def test_only_the_accepted_rank_1_is_localised_to_the_centre():
    def result(accepted: bool) -> Result:
        return Result(0, [0], [{'entry': 3}, {'entry': 4}], 10, accepted=accepted)
    peaked = LiveVerification(VerifyConfig(), None).peaked
    assert [peaked(result(True))(r) for r in (0, 1)] == [False, True]
    assert [peaked(result(False))(r) for r in (0, 1)] == [True, True]
    centre = LiveVerification(VerifyConfig(localise_unaccepted='centre'), None).peaked
    assert [centre(result(False))(r) for r in (0, 1)] == [False, False]

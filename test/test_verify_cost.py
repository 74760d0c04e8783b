"""Verification cost per window: stop at the first verified candidate, prefetched features."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
import logging
from pathlib import Path
import time

import cv2
import numpy as np
import pytest
from synthetic import tiny_calibration

from vdna_pr_ros.config import config_from_dict, VerifyConfig
from vdna_pr_ros.pipeline.live import LivePipeline
from vdna_pr_ros.pipeline.run_records import Frame
from vdna_pr_ros.pipeline.runner import LiveRunner
from vdna_pr_ros.verification import (
    FeatureCache, FeatureExtractor, OFF, QueryFrames, REJECTED, VERIFIED, Verifier)

CORRIDOR = Path(__file__).resolve().parents[2] / 'shared' / 'data' / 'corridor'
T0 = 1_600_000_000 * 1_000_000_000
PERIOD = 250_000_000


def corridor(side: str, index: int) -> np.ndarray:
    """Return Corridor frame ``index`` of ``side`` (ref or query) as RGB, or skip."""
    path = CORRIDOR / side / f'{index:07d}.jpg'
    if not path.is_file():
        pytest.skip(f'needs the shared Corridor frames ({path})')
    return cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)


@pytest.fixture(scope='module')
def scene():
    """Query frame 60's features and four map frames: far, the same place, next, far."""
    extractor = FeatureExtractor.from_config(VerifyConfig())
    query = extractor.extract(corridor('query', 60))
    refs = [extractor.extract(corridor('ref', i)) for i in (5, 60, 61, 100)]
    return query, refs


def verify(scene, cfg: VerifyConfig, order_key=None):
    """Verify the four map frames as candidates 0..3 of one window; return results, memo."""
    query, refs = scene
    verifier = Verifier(cfg)
    results = verifier.verify(QueryFrames.single(query, key=1), range(4),
                              lambda entry, n: [(entry, refs[entry])], budget_ms=0,
                              order_key=order_key)
    return [r.status for r in results], len(verifier.memo)


def test_the_real_pairs_are_what_the_tests_below_assume(scene):
    statuses, computed = verify(scene, VerifyConfig(stop_at_verified=False))
    assert statuses == [REJECTED, VERIFIED, VERIFIED, REJECTED] and computed == 4


def test_candidates_after_a_verified_one_are_not_tried(scene):
    statuses, computed = verify(scene, VerifyConfig())
    assert statuses == [REJECTED, VERIFIED, OFF, OFF]
    assert computed == 2  # the pair memo holds every pair computed: none after rank 2


def test_with_a_rerank_key_nearer_candidates_are_still_tried(scene):
    # candidate 2 is nearer in descriptor distance than the verified candidate 1: a re-rank
    # would put it first, so it is verified; candidate 3 is farther: off
    statuses, computed = verify(scene, VerifyConfig(), order_key=[0.3, 0.2, 0.1, 0.4])
    assert statuses == [REJECTED, VERIFIED, VERIFIED, OFF] and computed == 3
    statuses, _ = verify(scene, VerifyConfig(), order_key=[0.3, 0.2, 0.2, 0.1])
    assert statuses == [REJECTED, VERIFIED, OFF, REJECTED]  # a tie ranks after: off


def test_a_pending_extraction_is_waited_for_and_used_once():
    extractor = FeatureExtractor.from_config(VerifyConfig())
    rgb = corridor('query', 30)
    cache = FeatureCache(4)
    with ThreadPoolExecutor(1) as pool:
        cache.put_pending(7, pool.submit(extractor.extract, rgb))
        # the image is no longer held: only the pending extraction can give the features
        got = QueryFrames(extractor, [(7, None)], cache).features(0)
    want = extractor.extract(rgb)
    assert got is not None and len(got) == len(want) > 100
    np.testing.assert_array_equal(got.keypoints, want.keypoints)
    assert cache.get(7) is got


def test_a_failed_extraction_is_dropped_and_done_again_on_demand():
    extractor = FeatureExtractor.from_config(VerifyConfig())
    cache = FeatureCache(4)
    with ThreadPoolExecutor(1) as pool:
        cache.put_pending(7, pool.submit(extractor.extract, np.zeros((200, 200, 5), np.uint8)))
        assert cache.get(7) is None and cache.get(7) is None
    rgb = corridor('query', 30)
    got = QueryFrames(extractor, [(7, rgb)], cache).features(0)
    assert got is not None and len(got) > 100 and cache.get(7) is got


def online_corridor(prefetch: bool, calibration: Path):
    """Online loop closure on Corridor ref 0..39 then query 0..39 (tiny backbone)."""
    return config_from_dict({
        'backbone': {'kind': 'tiny-random'},
        'vdna': {'calibration': str(calibration), 'bins': 24, 'seq_len': 3},
        'matching': {'sequence_length': 4},
        'verify': {'prefetch': prefetch, 'budget_ms': 0.0, 'stop_at_verified': False},
        'node': {'online': True, 'exclude_recent_s': 3.0, 'top_k': 5,
                 'pipeline_threads': 2}})


def run(cfg, frames, threaded: bool) -> list:
    """Feed ``frames`` one at a time, each window's verification done before the next frame."""
    outputs = []
    runner = LiveRunner(LivePipeline(cfg), outputs.append, logging.getLogger('test'),
                        threaded=threaded)
    runner.start()
    for i, rgb in enumerate(frames):
        runner.submit(Frame(rgb, T0 + i * PERIOD, 'camera'))
        deadline = time.monotonic() + 30
        # nothing dropped: frame i through the window stage, window i - 2 (L = 3) verified
        while threaded and (runner.status().processed <= i or len(outputs) < i - 1):
            assert time.monotonic() < deadline, f'frame {i} not through in 30 s'
            time.sleep(0.005)
    assert runner.close() == 0
    return outputs


@pytest.mark.parametrize('prefetch', [True, False])
def test_threaded_verification_gives_the_in_order_outcomes(prefetch, tmp_path):
    frames = [corridor('ref', i) for i in range(40)] + [corridor('query', i) for i in range(40)]
    calibration = tiny_calibration(tmp_path / 'calib.pt', frames[:8])
    offline = run(online_corridor(prefetch, calibration), frames, threaded=False)
    live = run(online_corridor(prefetch, calibration), frames, threaded=True)
    assert [o.result.stamp_ns for o in live] == [o.result.stamp_ns for o in offline]
    checks = [[c['verification'] for c in o.result.candidates] for o in offline]
    assert [[c['verification'] for c in o.result.candidates] for o in live] == checks
    statuses = [v['status'] for row in checks for v in row]
    assert statuses.count(VERIFIED) >= 10 and statuses.count(REJECTED) >= 10, statuses

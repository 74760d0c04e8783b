"""Domain normalisation, sequence matching and acceptance (vdna_pr_ros.matching)."""

import dataclasses

import numpy as np
import pytest

from vdna_pr_ros.config import MatchingConfig
from vdna_pr_ros.errors import ConfigError
from vdna_pr_ros.maps.domain_stats import DomainStats, parse_normalisation
from vdna_pr_ros.matching.acceptance import Acceptor, ratio_test
from vdna_pr_ros.matching.normalisation import QueryNormaliser, RunningStats
from vdna_pr_ros.matching.sequence import SequenceMatcher, SequenceResult, speed_ratios
from vdna_pr_ros.matching.stream import check_matching, match_traverse, MatchingStream


# -- normalisation ----------------------------------------------------------------------------
def test_parse_normalisation_names_and_errors():
    assert parse_normalisation('center') == ('center', 0)
    assert parse_normalisation('whiten:64') == ('whiten', 64)
    for bad in ('whiten', 'whiten:0', 'standardize', 'center:3', ''):
        with pytest.raises(ConfigError, match='expected none, center, standardise or whiten'
                           if bad != 'whiten:0' else 'd >= 1'):
            parse_normalisation(bad)


def test_causal_statistics_equal_batch_estimate_on_stationary_stream():
    rng = np.random.default_rng(0)
    stream = rng.normal(3.0, 2.0, (400, 16))
    prior = DomainStats.from_descriptors(rng.normal(0, 1, (50, 16)), 'standardise')
    exact = RunningStats(prior, warmup=0)
    for x in stream:
        exact.update(x)
    batch = DomainStats.from_descriptors(stream, 'standardise')
    np.testing.assert_allclose(exact.mean, batch.mean, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(exact.sq_mean, batch.sq_mean, rtol=1e-10)
    # warm-started from the map: converges to the stream's statistics as windows arrive
    warm = RunningStats(prior, warmup=20)
    errors = []
    for x in stream:
        warm.update(x)
        errors.append(np.abs(warm.mean - batch.mean).max())
    assert errors[0] > 2.0 and errors[-1] < 0.25
    np.testing.assert_allclose(warm.current().variance(), batch.variance(), rtol=0.15)


def test_running_estimate_starts_from_the_map_and_memory_forgets():
    rng = np.random.default_rng(1)
    prior = DomainStats.from_descriptors(rng.normal(0, 1, (100, 8)), 'center')
    running = RunningStats(prior, warmup=10, memory=30)
    np.testing.assert_array_equal(running.mean, prior.mean)
    for _ in range(300):
        running.update(np.full(8, 5.0))
    np.testing.assert_allclose(running.mean, 5.0, atol=1e-3)
    for _ in range(300):
        running.update(np.full(8, -5.0))
    np.testing.assert_allclose(running.mean, -5.0, atol=1e-3)  # memory 30: follows changes
    running.reset()
    np.testing.assert_array_equal(running.mean, prior.mean)


def test_normalisation_removes_a_domain_shift():
    rng = np.random.default_rng(2)
    places = rng.normal(0, 1, (200, 32))
    map_desc = places + rng.normal(0, 0.1, places.shape)
    query_desc = 1.5 * places + 4.0 + rng.normal(0, 0.1, places.shape)  # shifted and scaled
    stats = DomainStats.from_descriptors(map_desc, 'standardise')
    batch = DomainStats.from_descriptors(query_desc, 'standardise')
    nm = stats.apply(map_desc)
    nq = batch.apply(query_desc, stats.floor())
    assert np.abs(nm.mean(0)).max() < 1e-5 and np.abs(nq.mean(0)).max() < 1e-5
    assert np.abs(nq - nm).mean() < 0.15 < 1.0 < np.abs(query_desc - map_desc).mean()


def test_whiten_projects_and_normalises():
    rng = np.random.default_rng(3)
    desc = rng.normal(0, 1, (60, 40)) @ rng.normal(0, 1, (40, 40))
    stats = DomainStats.from_descriptors(desc, 'whiten:8')
    out = stats.apply(desc)
    assert out.shape == (60, 8)
    np.testing.assert_allclose(out.std(0), 1.0, rtol=0.05)
    np.testing.assert_allclose(np.corrcoef(out.T), np.eye(8), atol=1e-4)


def test_domain_stats_record_round_trip():
    rng = np.random.default_rng(4)
    stats = DomainStats.from_descriptors(rng.normal(0, 1, (30, 12)), 'whiten:5')
    meta, arrays = stats.to_record()
    back = DomainStats.from_record(meta, arrays)
    x = rng.normal(0, 1, (4, 12))
    np.testing.assert_allclose(back.apply(x), stats.apply(x), rtol=1e-6)
    with pytest.raises(ValueError, match='inconsistent shapes'):
        DomainStats.from_record(meta, {**arrays, 'mean': arrays['mean'][:2]})


def test_query_normaliser_none_is_identity_and_batch_is_fixed():
    rng = np.random.default_rng(5)
    x = rng.normal(0, 1, (3, 6)).astype(np.float32)
    ident = QueryNormaliser(DomainStats.from_descriptors(x, 'none'))
    np.testing.assert_array_equal(ident(x[0]), x[:1])
    stats = DomainStats.from_descriptors(x, 'center')
    fixed = QueryNormaliser(stats, batch=stats)
    np.testing.assert_allclose(fixed(x[1]), x[1:2] - x.mean(0), atol=1e-6)
    np.testing.assert_allclose(fixed(x[1]), x[1:2] - x.mean(0), atol=1e-6)


# -- sequence matching -----------------------------------------------------------------------
def _shortlists(dist: np.ndarray, k: int):
    idx = np.argsort(dist, axis=1, kind='stable')[:, :k]
    return np.take_along_axis(dist, idx, 1), idx


def _path_matrix(n_query, n_map, path, rng, noise=1.0, depth=0.6):
    """Random distances, lower along ``path`` (query i -> entry path[i]) except at outliers."""
    dist = rng.uniform(1.0, 1.0 + noise, (n_query, n_map))
    rows = np.flatnonzero(path >= 0)
    dist[rows, path[rows]] -= depth
    return dist


@pytest.mark.parametrize('speed,every', [(1.0, 1), (0.5, 1), (1.6, 1), (1.0, 3)])
def test_sequence_finds_known_paths_with_speed_changes_and_subsampled_maps(speed, every):
    rng = np.random.default_rng(10)
    n_query, n_map = 120, 400
    # the robot moves `speed` places per query; the map keeps every `every`-th place
    path = np.rint(20 + speed * np.arange(n_query) / every).astype(int)
    dist = _path_matrix(n_query, n_map, path, rng, depth=0.8)
    # single windows are ambiguous: a decoy beats the true entry half of the time
    decoys = rng.integers(0, n_map, n_query)
    fooled = rng.random(n_query) < 0.5
    dist[np.flatnonzero(fooled), decoys[fooled]] = 0.1
    d, i = _shortlists(dist, 30)
    single = SequenceMatcher(1)
    plain = np.array([single.step(i[t], d[t]).entries[0] for t in range(n_query)])
    assert np.mean(plain == path) < 0.6
    matcher = SequenceMatcher(10, speed_ratios(0.25, 2.0, 15))
    best = np.array([matcher.step(i[t], d[t]).entries[0] for t in range(n_query)])
    assert np.mean(np.abs(best[10:] - path[10:]) <= 1) > 0.95


def _stream_path(cfg: MatchingConfig, d: np.ndarray, i: np.ndarray, n_map: int) -> np.ndarray:
    """Run the node's matching stream over shortlists ``d`` / ``i``; (Q, 2) best entry, speed."""
    stream = MatchingStream(cfg, DomainStats.from_descriptors(np.zeros((2, 4)), 'none'))
    out = []
    for t in range(len(i)):
        match = stream.match(None, lambda _q, k, t=t: (d[t:t + 1, :k], i[t:t + 1, :k]), n_map)
        out.append((match.sequence.entries[0], match.sequence.speeds[0]))
    return np.array(out)


@pytest.mark.parametrize('speed', [1.2, 0.85])
def test_default_speed_range_follows_a_faster_and_a_slower_traverse(speed):
    """The shipped range (0.8-1.25 in 5 steps, D = 25) finds a path at 1.2 or 0.85 places."""
    cfg = MatchingConfig()
    assert (cfg.speed_min, cfg.speed_max, cfg.speed_steps) == (0.8, 1.25, 5)
    assert cfg.sequence_length == 25
    rng = np.random.default_rng(30)
    n_query, n_map = 100, 300
    path = 10 + speed * np.arange(n_query)  # map place of each query window (not integers)
    # a valley along the path (neighbouring places look alike), noise, and a decoy that
    # beats the true entry in half of the single windows
    offset = np.arange(n_map)[None, :] - path[:, None]
    dist = 1.0 - 0.6 * np.exp(-0.5 * offset ** 2) + rng.uniform(0, 0.3, (n_query, n_map))
    fooled = np.flatnonzero(rng.random(n_query) < 0.5)
    dist[fooled, rng.integers(0, n_map, fooled.size)] = 0.1
    d, i = _shortlists(dist, cfg.shortlist)
    truth = np.rint(path).astype(int)
    single = np.mean(i[:, 0] == truth)
    found = _stream_path(cfg, d, i, n_map)
    full = slice(cfg.sequence_length, None)  # windows with a full sequence
    hit = np.mean(np.abs(found[full, 0] - truth[full]) <= 1)
    fixed = _stream_path(dataclasses.replace(cfg, speed_min=1.0, speed_max=1.0), d, i, n_map)
    hit_fixed = np.mean(np.abs(fixed[full, 0] - truth[full]) <= 1)
    grid = speed_ratios(cfg.speed_min, cfg.speed_max, cfg.speed_steps)
    print(f'speed {speed}: single-window R@1 {single:.2f}, default range {hit:.3f} at median '
          f'speed {np.median(found[full, 1]):.3f} (grid {np.round(grid, 3).tolist()}), '
          f'speed 1 only {hit_fixed:.3f}')
    assert single < 0.6 and hit >= 0.95
    # the speed of the best path is a grid step next to the true speed, not 1
    assert abs(np.median(found[full, 1]) - speed) <= 0.06
    assert hit_fixed < hit - 0.2  # without the speed search the sequence drifts off the path


def test_sequence_length_one_is_the_plain_ranking():
    rng = np.random.default_rng(11)
    d, i = _shortlists(rng.uniform(0, 1, (5, 50)), 10)
    matcher = SequenceMatcher(1, speed_ratios(0.8, 1.25, 5))
    for t in range(5):
        res = matcher.step(i[t], d[t])
        np.testing.assert_array_equal(res.entries, i[t])
        np.testing.assert_allclose(res.distances, d[t])
        np.testing.assert_allclose(res.scores, d[t] / d[t].max())


def test_reset_restarts_the_sequence_and_padding_is_ignored():
    rng = np.random.default_rng(12)
    d, i = _shortlists(rng.uniform(0, 1, (8, 40)), 6)
    matcher = SequenceMatcher(5)
    for t in range(6):
        assert matcher.step(i[t], d[t]).depth == min(t + 1, 5)
    matcher.reset()
    padded = matcher.step(np.array([3, -1, -1]), np.array([0.2, np.inf, np.inf]))
    assert padded.depth == 1 and padded.entries.tolist() == [3]
    # the next window also considers entry 3 carried forward by one place (speed 1)
    carried = matcher.step(np.array([10, 20]), np.array([0.5, 0.6]), limit=30)
    assert carried.depth == 2 and sorted(carried.entries.tolist()) == [4, 10, 20]
    assert np.isnan(carried.distances[carried.entries == 4]).all()
    assert matcher.step(np.array([-1]), np.array([np.inf])).entries.size == 0


def test_speed_ratios_validation():
    np.testing.assert_allclose(speed_ratios(0.5, 2.0, 3), [0.5, 1.0, 2.0])
    assert speed_ratios(1.0, 1.0, 4).tolist() == [1.0]
    with pytest.raises(ConfigError, match='speed_min <= speed_max'):
        speed_ratios(2.0, 1.0, 3)


# -- acceptance ------------------------------------------------------------------------------
def _result(entries, scores):
    entries, scores = np.asarray(entries), np.asarray(scores, float)
    return SequenceResult(entries, scores, scores, np.ones(len(scores)), 1)


def test_ratio_test_uses_the_best_outside_the_neighbourhood():
    res = _result([50, 51, 49, 90, 10], [0.2, 0.25, 0.3, 0.5, 0.8])
    assert ratio_test(res, 2) == pytest.approx(0.2 / 0.5)
    assert ratio_test(res, 0) == pytest.approx(0.2 / 0.25)
    assert ratio_test(_result([5], [0.3]), 2) == pytest.approx(0.3)  # nothing outside: vs 1
    assert ratio_test(_result([], []), 2) == 1.0


def test_acceptance_thresholds_and_k_of_m_agreement():
    acc = Acceptor(accept_score=0.5, accept_ratio=0.8, neighbourhood=1, agree_k=3, agree_m=4,
                   speed_min=0.5, speed_max=2.0)
    decisions = [acc.step(_result([e, e + 40], [0.2, 0.6])) for e in (10, 11, 12, 13)]
    assert [d.consistency for d in decisions] == [1, 2, 3, 4]
    assert [d.accepted for d in decisions] == [False, False, True, True]
    jump = acc.step(_result([200, 100], [0.2, 0.6]))
    assert jump.consistency == 1 and not jump.accepted
    weak = Acceptor(accept_score=0.5, accept_ratio=0.8)
    assert not weak.step(_result([1, 30], [0.6, 0.9])).accepted      # score too high
    assert not weak.step(_result([1, 30], [0.45, 0.5])).accepted     # ratio 0.9 > 0.8
    assert weak.step(_result([1, 30], [0.2, 0.5])).accepted
    acc.reset()
    assert acc.step(_result([13], [0.1])).consistency == 1
    with pytest.raises(ConfigError, match='agree_k <= agree_m'):
        Acceptor(agree_k=3, agree_m=2)


# -- the stream ------------------------------------------------------------------------------
def test_match_traverse_recovers_a_shifted_domain_and_accepts_correct_matches():
    rng = np.random.default_rng(20)
    places = rng.normal(0, 1, (150, 64))
    map_desc = (places + rng.normal(0, 0.9, places.shape)).astype(np.float32)
    shift = rng.normal(0, 3.0, 64)  # the query domain moves every dimension its own way
    query_desc = (places + shift + rng.normal(0, 0.9, places.shape)).astype(np.float32)
    base = MatchingConfig(shortlist=20, warmup=5, accept_ratio=0.9)
    plain = match_traverse(map_desc, query_desc, dataclasses.replace(
        base, normalisation='none', sequence_length=1), k=5)
    norm = match_traverse(map_desc, query_desc, dataclasses.replace(
        base, normalisation='center', sequence_length=1), k=5)
    seq = match_traverse(map_desc, query_desc, dataclasses.replace(
        base, normalisation='center', sequence_length=8), k=5)
    truth = np.arange(150)
    r1 = [np.mean(m.indices[:, 0] == truth) for m in (plain, norm, seq)]
    assert r1[0] < r1[1] < r1[2] and r1[2] > 0.9
    assert seq.accepted.mean() > 0.5
    assert np.mean(seq.indices[seq.accepted, 0] == truth[seq.accepted]) > 0.98
    assert np.all(np.diff(seq.scores, axis=1)[np.isfinite(seq.scores[:, 1:])] >= 0)


@pytest.mark.parametrize('normalisation', ['none', 'standardise', 'whiten:16'])
def test_in_place_map_normalisation_changes_no_result(normalisation):
    rng = np.random.default_rng(21)
    places = rng.normal(0, 1, (300, 48))
    map_desc = (places + rng.normal(0, 0.5, places.shape)).astype(np.float32)
    query_desc = (places + 2.0 + rng.normal(0, 0.5, places.shape)).astype(np.float32)
    cfg = MatchingConfig(normalisation=normalisation, shortlist=20, warmup=5)
    copy = map_desc.copy()
    kept = match_traverse(map_desc, query_desc, cfg, k=5)
    assert np.array_equal(map_desc, copy)  # the default leaves the caller's array alone
    consumed = match_traverse(map_desc, query_desc, cfg, k=5, overwrite_map=True)
    for field in ('indices', 'scores', 'distances', 'accepted', 'ratio', 'consistency'):
        assert np.array_equal(getattr(kept, field), getattr(consumed, field),
                              equal_nan=field != 'accepted'), field
    stats = DomainStats.from_descriptors(copy, normalisation)
    if normalisation == 'standardise':
        assert np.array_equal(map_desc, stats.apply(copy))  # normalised where it lay
    big = np.repeat(copy, 200, axis=0)  # more rows than one chunk of apply()
    out = np.empty((len(big), stats.mean.shape[0]), np.float32)
    assert np.array_equal(stats.apply(big, out=out), stats.apply(big))


def test_check_matching_rejects_bad_settings():
    for change, text in (({'normalisation': 'zscore'}, 'expected none'),
                         ({'query_stats': 'future'}, 'query_stats'),
                         ({'sequence_length': 0}, 'sequence_length'),
                         ({'agree_k': 3, 'agree_m': 2}, 'agree_k'),
                         ({'accept_ratio': 1.5}, 'accept_ratio'),
                         ({'speed_min': 0.0}, 'speed')):
        with pytest.raises(ConfigError, match=text):
            check_matching(dataclasses.replace(MatchingConfig(), **change))


def _revisit(start_entry: int, n_before: int = 30, n_after: int = 20, n_map: int = 120,
             seed: int = 0):
    """Shortlists of a stream that wanders elsewhere, then revisits entries from start_entry."""
    rng = np.random.default_rng(seed)
    dist = rng.uniform(0.8, 1.0, (n_before + n_after, n_map))
    rows = np.arange(n_before, n_before + n_after)
    dist[rows, start_entry + rows - n_before] = rng.uniform(0.1, 0.3, n_after)
    return _shortlists(dist, 20)


def _scores_after(matcher, d, i, limit, n_before, overlap):
    """Return the matcher's result ``overlap`` windows into the revisit (the first is 1)."""
    for t in range(n_before + overlap):
        res = matcher.step(i[t], d[t], limit)
    return res


@pytest.mark.parametrize('min_steps, closes_after', [(5, 5), (10, 10)])
def test_a_path_that_leaves_the_map_is_scored_on_its_steps_inside(min_steps, closes_after):
    # the revisit starts at the map's first entry: every path back runs before entry 0
    d, i = _revisit(start_entry=0)
    for overlap in (closes_after - 1, closes_after, closes_after + 3):
        res = _scores_after(SequenceMatcher(25, min_steps=min_steps), d, i, 120, 30, overlap)
        true_entry = overlap - 1
        if overlap < closes_after:  # too few steps inside: no score yet
            assert res.scores[res.entries == true_entry][0] == 1.0
        else:
            assert res.entries[0] == true_entry and res.scores[0] < 0.45, overlap
    # counting the steps before the map as non-matches (all steps must be inside) loses it
    res = _scores_after(SequenceMatcher(25, min_steps=25), d, i, 120, 30, 10)
    assert res.entries[0] != 9


def test_the_excluded_recent_part_of_an_online_map_is_outside_too():
    # entries >= limit are the recent ones online loop closure excludes; here the query walks
    # the map backwards (speed -1: entries 39, 38, ...), so its paths run back into them
    rng = np.random.default_rng(1)
    dist = rng.uniform(0.8, 1.0, (40, 120))
    dist[np.arange(20, 40), 39 - np.arange(20)] = rng.uniform(0.1, 0.3, 20)
    d, i = _shortlists(dist, 20)
    backwards = np.array([-1.0])
    excluded = _scores_after(SequenceMatcher(25, backwards, min_steps=8), d, i, 40, 20, 10)
    assert excluded.entries[0] == 30 and excluded.scores[0] < 0.45
    # the same steps counted as searchable non-matches drown the ten good ones
    searchable = _scores_after(SequenceMatcher(25, backwards, min_steps=8), d, i, 120, 20, 10)
    assert searchable.scores[searchable.entries == 30][0] > 0.6


def test_adaptive_depth_closes_a_revisit_that_began_inside_the_sequence():
    # the revisit joins the map in its middle: the older windows of the sequence show other
    # places, so the full-depth mean stays poor while a recent sub-sequence is good
    d, i = _revisit(start_entry=50)
    full = _scores_after(SequenceMatcher(25), d, i, 120, 30, 6)
    adaptive = _scores_after(SequenceMatcher(25, min_depth=5, min_steps=5), d, i, 120, 30, 6)
    assert adaptive.entries[0] == 55 and adaptive.scores[0] < 0.45
    assert full.scores[full.entries == 55][0] > 0.7
    # the ratio test still separates it: the best elsewhere is scored the same way
    assert ratio_test(adaptive, 10) < 0.6
    with pytest.raises(ConfigError, match='min_steps'):
        SequenceMatcher(25, min_steps=0)


def test_nothing_is_accepted_while_too_few_entries_are_searchable():
    # an online map's first entries: the best has no competitor outside its neighbourhood
    acceptor = Acceptor(1.0, 1.0, neighbourhood=3)
    res = SequenceResult(np.array([2, 0]), np.array([0.1, 0.9]), np.array([0.1, 0.9]),
                         np.ones(2), 1)
    assert acceptor.min_searchable() == 8
    assert not acceptor.step(res, searchable=7).accepted
    assert acceptor.step(res, searchable=8).accepted
    assert acceptor.step(res).accepted  # offline: the whole map is searchable

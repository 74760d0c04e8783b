"""
Verification of a query's best candidates within a time budget, and re-ranking.

:class:`Verifier` holds the extractor and the RANSAC settings of a ``verify`` config section;
:meth:`Verifier.verify` checks the first ``top_k`` candidates against the map's stored local
features, each on the frame pairs the candidate claims (:mod:`.window`), and stops when
the budget is spent (the rest are ``skipped``). Consecutive windows claim mostly the same
pairs, so each pair's outcome is kept (:class:`PairMemo`) and a stream pays for about one new
pair per candidate and window; :func:`rerank` puts
verified candidates first, each group in descriptor order. Verification is a yes/no test of a
place hypothesis, as in RTAB-Map and ORB-SLAM, not a similarity: the inlier count grows with
texture and view overlap, so the most-inliers candidate can be a neighbouring place.

The cascade: a pair whose frames are too small for local features (``not_verifiable``) is
verified on the frames' dense grids instead when both carry one (``verify.dense``,
:mod:`.dense`); one grid pair can agree by chance, so a candidate is verified by the dense
stage only when ``verify.dense_min_pairs`` of its newest ``verify.dense_pairs`` pairs are.
"""

from __future__ import annotations

from collections import OrderedDict
import dataclasses
import threading
import time
from typing import Callable, Sequence

import numpy as np

from vdna_pr_ros.maps.local_features import LocalFeatures
from vdna_pr_ros.verification.dense import DenseFeatures, DenseParams, verify_dense
from vdna_pr_ros.verification.features import FeatureExtractor
from vdna_pr_ros.verification.geometry import (
    GeometryParams, Intrinsics, NOT_AVAILABLE, NOT_VERIFIABLE, OFF, PairResult, REJECTED,
    SKIPPED, VERIFIED, verify_pair)
from vdna_pr_ros.verification.window import MapPairs, QueryFrames

#: Frames whose dense features a verifier keeps (a window's claims and the candidates' paths).
DENSE_CACHE = 64

#: ``(candidate's position, entry, radius)`` -> the map entries within ``radius`` places of
#: ``entry`` that the candidate's verified pair may be localised to, nearest first, with their
#: stored features (none: the pair stays).
Neighbours = Callable[[int, int, int], MapPairs]

#: ``(candidate's position, number of its claimed pairs)`` -> the positions in trying order.
ClaimOrder = Callable[[int, int], Sequence[int]]


def intrinsics_from_config(cfg) -> Intrinsics | None:
    """``verify.fx/fy/cx/cy`` as Intrinsics (any image size), None when not all set."""
    if cfg.fx > 0 and cfg.fy > 0 and cfg.cx > 0 and cfg.cy > 0:
        return Intrinsics(cfg.fx, cfg.fy, cfg.cx, cfg.cy)
    return None


class PairMemo:
    """
    Outcomes of frame pairs, by (query frame key, map entry); the ``size`` most recent.

    Thread-safe: the node's verifier thread uses it while its worker may clear it.
    """

    #: Outcomes that do not change when asked again (the others depend on what is stored).
    FINAL = (VERIFIED, REJECTED, NOT_VERIFIABLE)

    def __init__(self, size: int = 4096) -> None:
        """Keep at most ``size`` outcomes."""
        self.size = max(1, int(size))
        self._items: OrderedDict[tuple[int, int], PairResult] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, key: tuple[int, int]) -> PairResult | None:
        """Return a copy of the outcome stored for ``key``, or None."""
        with self._lock:
            found = self._items.get(key)
        return None if found is None else dataclasses.replace(found, time_ms=0.0)

    def put(self, key: tuple[int, int], result: PairResult) -> None:
        """Store ``result`` for ``key`` when it is final, dropping the oldest beyond ``size``."""
        if result.status not in self.FINAL:
            return
        with self._lock:
            self._items[key] = dataclasses.replace(result)
            self._items.move_to_end(key)
            while len(self._items) > self.size:
                self._items.popitem(last=False)

    def clear(self) -> None:
        """Forget every outcome (frame keys were reused, e.g. stamps went backwards)."""
        with self._lock:
            self._items.clear()

    def __len__(self) -> int:
        """Return the number of outcomes kept."""
        return len(self._items)


class Verifier:
    """Geometric verification of candidates (ROS-free; the node and vdna-pr-eval use it)."""

    def __init__(self, cfg) -> None:
        """Build from a :class:`~vdna_pr_ros.config.VerifyConfig`."""
        self.cfg = cfg
        self.extractor = FeatureExtractor.from_config(cfg)
        self.params = GeometryParams.from_config(cfg, self.extractor.norm)
        self.intrinsics = intrinsics_from_config(cfg)
        self.dense = DenseParams.from_config(cfg) if cfg.dense != 'off' else None
        self.memo = PairMemo()
        self._dense_cache: OrderedDict[tuple, tuple[object, DenseFeatures]] = OrderedDict()
        self._dense_lock = threading.Lock()

    def verify(self, query: QueryFrames, entries: Sequence[int],
               pairs_of: Callable[[int, int], MapPairs],
               k_query: Intrinsics | None = None, k_map: Intrinsics | None = None,
               budget_ms: float | None = None,
               order_key: Sequence[float] | None = None,
               neighbours_of: Neighbours | None = None,
               order_of: ClaimOrder | None = None,
               peak_of: Callable[[int], bool] | None = None) -> list[PairResult]:
        """
        Verify ``entries`` (best first) against the ``query`` window; one PairResult each.

        ``pairs_of(entry, n)`` gives the entry's first ``n`` claimed map frames, newest first,
        paired with ``query``'s frames (see :mod:`.window`). A candidate is verified when one
        pair is, trying the newest first; it then reports that pair, otherwise its best
        rejected one. Pairs already tried (same query frame key, same map entry) are not
        computed again (:attr:`memo`). Only the first
        ``top_k`` are verified (the others get ``off``); once ``budget_ms`` (default
        ``verify.budget_ms``; 0 = no limit) is spent, the rest get ``skipped``. With
        ``verify.stop_at_verified`` the candidates after a verified one get ``off`` too,
        except, when ``order_key`` (the re-ranking's key, :func:`rerank`) is given, those
        whose key is below every verified one's (they would still be ranked first). ``k_map``
        defaults to ``k_query``: the same camera, possibly at another resolution. Given
        ``neighbours_of``, a pair verified by local features is localised
        (``verify.localise_radius``, :meth:`_localise`), to its neighbours' inlier peak
        where ``peak_of(rank)`` says so (else their centre). Given ``order_of``, frames with
        local features try a candidate's pairs in its order (:func:`.window.claim_order`:
        an off-speed path's surest claims first); the dense stage keeps newest first.
        """
        budget = self.cfg.budget_ms if budget_ms is None else budget_ms
        k_query = k_query or self.intrinsics
        k_map = k_map or k_query
        deadline = time.perf_counter() + budget / 1e3 if budget > 0 else None
        n_pairs = min(self.cfg.window_pairs or len(query), len(query))
        out: list[PairResult] = []
        for rank, entry in enumerate(entries):
            if rank >= self.cfg.top_k or self._settled(out, rank, order_key):
                out.append(PairResult(OFF))
                continue
            if deadline is not None and time.perf_counter() >= deadline:
                out.append(PairResult(SKIPPED))
                continue
            t0 = time.perf_counter()
            pairs = pairs_of(int(entry), n_pairs)[:n_pairs]
            order = order_of(rank, len(pairs)) \
                if order_of is not None and self._has_local_features(query) else None
            result = self._candidate(query, pairs, k_query, k_map, deadline,
                                     rank < self.cfg.dense_top_k, order)
            if result.verified and result.verifier != 'dense' and neighbours_of is not None \
                    and self.cfg.localise_radius > 0 and result.map_entry is not None:
                result = self._localise(query, result, neighbours_of(
                    rank, result.map_entry, self.cfg.localise_radius), k_query, k_map,
                    peak_of is not None and peak_of(rank))
            result.time_ms = (time.perf_counter() - t0) * 1e3
            out.append(result)
        return out

    def _settled(self, done: Sequence[PairResult], rank: int,
                 order_key: Sequence[float] | None) -> bool:
        """Whether candidate ``rank`` cannot change the outcome of those before it."""
        if not self.cfg.stop_at_verified:
            return False
        keys = [i if order_key is None else order_key[i]
                for i, result in enumerate(done) if result.verified]
        if not keys:
            return False
        return order_key is None or order_key[rank] >= min(keys)

    def verify_newest(self, query: LocalFeatures, entries: Sequence[int],
                      features_of: Callable[[int], LocalFeatures | None],
                      k_query: Intrinsics | None = None, k_map: Intrinsics | None = None,
                      budget_ms: float | None = None) -> list[PairResult]:
        """Verify ``entries`` on the newest frames only: ``query`` against each entry's own."""
        return self.verify(QueryFrames.single(query), entries,
                           lambda entry, _: [(entry, features_of(entry))], k_query, k_map,
                           budget_ms)

    def _has_local_features(self, query: QueryFrames) -> bool:
        """Whether the newest query frame is large enough for local features."""
        newest = query.features(0) if len(query) else None
        return newest is not None and (len(newest) > 0 or self.extractor.verifiable(*newest.size))

    def _candidate(self, query: QueryFrames, pairs: MapPairs, k_query: Intrinsics | None,
                   k_map: Intrinsics | None, deadline: float | None,
                   dense: bool = True, order: Sequence[int] | None = None) -> PairResult:
        best = PairResult(NOT_AVAILABLE)
        agreeing: list[PairResult] = []  # dense-verified pairs among the newest dense_pairs
        for tried, k in enumerate(range(len(pairs)) if order is None else order):
            held, cand = pairs[k]  # verify() cut them to the query's frames
            if tried and deadline is not None and time.perf_counter() >= deadline:
                break
            if k >= self.cfg.dense_pairs and (agreeing or best.verifier == 'dense'):
                continue  # dense pairs past the newest dense_pairs do not count
            result = self._pair_of(query, k, held, cand, k_query, k_map, dense)
            if result.verified and result.verifier != 'dense':
                return result
            if result.verified:
                agreeing.append(result)
                if len(agreeing) >= self.cfg.dense_min_pairs:
                    return agreeing[0]  # the newest of the agreeing pairs
                result = dataclasses.replace(result, status=REJECTED)  # not enough, yet
            if _rank(result) > _rank(best):
                best = result
        return best

    def _localise(self, query: QueryFrames, claimed: PairResult, neighbours: MapPairs,
                  k_query: Intrinsics | None, k_map: Intrinsics | None,
                  peak: bool = False) -> PairResult:
        """
        Return the pair nearest the inlier-weighted centre of ``claimed`` and its neighbours.

        The neighbours are paired with ``claimed``'s query frame; only verified pairs count.
        Inliers grow with view overlap, which falls off on both sides of the nearest view, so
        the centre of the inlier profile marks it; its peak alone is flat and moves with
        texture (Corridor, radius 1: the peak let 6 of 66 right claims out of +-2 frames,
        the centre 2). The centre leans on the claim, though: with ``peak`` (a claim the
        sequence tests did not accept, ``verify.localise_unaccepted``) the pair with the
        most inliers wins, ties to the one nearest the claim.
        """
        found = [claimed]
        for held, cand in neighbours:
            result = self._pair_of(query, claimed.frame_offset, held, cand, k_query, k_map,
                                   dense=False)
            if result.verified:
                found.append(result)
        if len(found) == 1:
            return claimed
        steps = [r.map_entry - claimed.map_entry for r in found]
        return found[localised_position(steps, [r.inliers for r in found], peak)]

    def _pair_of(self, query: QueryFrames, k: int, held: int | None,
                 cand: LocalFeatures | None, k_query: Intrinsics | None,
                 k_map: Intrinsics | None, dense: bool = True) -> PairResult:
        """
        Outcome of the claimed pair ``k`` (remembered by query frame key and map entry).

        ``dense``: whether the dense stage may run on it (else such a pair is not verifiable).
        """
        query_key = query.key(k)
        key = (query_key, int(held)) if held is not None and query_key is not None else None
        result = self.memo.get(key) if key is not None else None
        if result is not None and result.verifier == 'dense' and not dense:
            result = PairResult(NOT_VERIFIABLE)
        if result is None:
            result = self._pair(query.features(k) if cand is not None else None, cand,
                                k_query, k_map, dense)
            if key is not None and result.status != NOT_VERIFIABLE:
                self.memo.put(key, result)
        result.frame_offset, result.map_entry, result.query_key = k, held, query_key
        return result

    def _pair(self, query: LocalFeatures | None, cand: LocalFeatures | None,
              k_query: Intrinsics | None, k_map: Intrinsics | None,
              dense: bool = True) -> PairResult:
        if cand is None or query is None:
            return PairResult(NOT_AVAILABLE)
        if any(len(f) == 0 and not self.extractor.verifiable(*f.size) for f in (query, cand)):
            return self._dense_pair(query, cand) if dense else PairResult(NOT_VERIFIABLE)
        result = verify_pair(query, cand, self.params, k_query, k_map)
        result.verifier = self.cfg.features
        return result

    def _dense_pair(self, query: LocalFeatures, cand: LocalFeatures) -> PairResult:
        """Verify a pair too small for local features on dense grids (the cascade's stage 2)."""
        if self.dense is None or query.dense is None or cand.dense is None:
            return PairResult(NOT_VERIFIABLE)
        result = verify_dense(self._dense_of(query), self._dense_of(cand), self.dense)
        result.verifier = 'dense'
        return result

    def _dense_of(self, features: LocalFeatures) -> DenseFeatures:
        """
        Return the dense features of a frame's stored grid (kept for the frames used last).

        A stream pairs each frame again and again; the float32 copy of its float16 grid is
        made once. Keyed by where the descriptors live: the cache holds them, so no other
        array can take their place while the key is in use.
        """
        grid = features.dense
        key = (grid.descriptors.__array_interface__['data'][0], grid.descriptors.shape,
               grid.descriptors.dtype.str, tuple(features.size))
        with self._dense_lock:
            found = self._dense_cache.get(key)
            if found is not None:
                self._dense_cache.move_to_end(key)
                return found[1]
        made = DenseFeatures.from_cells(grid.descriptors, grid.cells, grid.grid, features.size)
        with self._dense_lock:
            self._dense_cache[key] = (grid.descriptors, made)
            while len(self._dense_cache) > DENSE_CACHE:
                self._dense_cache.popitem(last=False)
        return made


def localised_position(steps: Sequence[float], inliers: Sequence[float], peak: bool) -> int:
    """
    Position of the pair a verified claim is localised to (:meth:`Verifier._localise`).

    ``steps``: each verified pair's map entry minus the claimed one; ``inliers``: theirs.
    ``peak``: the most inliers, else the pair nearest the inlier-weighted centre; ties go to
    the pair nearest the claim.
    """
    steps, weights = np.asarray(steps, float), np.asarray(inliers, float)
    if peak:
        return int(np.argmax(weights - 1e-6 * np.abs(steps)))
    centre = float((steps * weights).sum() / weights.sum())
    return int(np.argmin(np.abs(steps - centre) + 1e-6 * np.abs(steps)))


def _rank(result: PairResult) -> tuple[int, int, int]:
    """Order of the unverified outcomes of a candidate's pairs: the most informative wins."""
    order = {NOT_AVAILABLE: 0, NOT_VERIFIABLE: 1, REJECTED: 2}
    return order.get(result.status, 0), result.inliers, result.matches


def rerank(order_key: Sequence[float], results: Sequence[PairResult]) -> list[int]:
    """Return the candidates' positions: verified ones first, each group by ``order_key``."""
    return sorted(range(len(results)), key=lambda i: (not results[i].verified, order_key[i]))


def status_counts(results: Sequence[PairResult]) -> dict[str, int]:
    """Count the candidates per status."""
    counts: dict[str, int] = {}
    for result in results:
        counts[result.status] = counts.get(result.status, 0) + 1
    return counts

"""
Geometric verification of a live window's candidates against the map's stored frames.

:class:`LiveVerification` pairs each candidate's claimed map frames (its window and, with
sequence matching, its path) with the query's claimed frames and runs the
:class:`~vdna_pr_ros.verification.Verifier` on them. A map's stored local features fix the
extractor settings (features of other settings would not match).
"""

from __future__ import annotations

import dataclasses
import logging
from typing import Callable

from vdna_pr_ros.config import VerifyConfig
from vdna_pr_ros.maps.map_db import MapDatabase
from vdna_pr_ros.pipeline.window_result import Result, VerificationSummary
from vdna_pr_ros.verification import (
    claim_order, ClaimOrder, EXTRACTOR_KEYS, extractor_settings, FeatureExtractor, Intrinsics,
    LocalFeatures, MapFrames, MapPairs, Neighbours, QueryFrames, rerank, Verifier)
from vdna_pr_ros.verification.dense_describer import DenseDescriber

LOG = logging.getLogger(__name__)


def map_verify_config(verify: VerifyConfig, db: MapDatabase | None,
                      where: str = 'the map') -> VerifyConfig:
    """Return ``verify`` with the extractor settings of the map's stored features."""
    store = db.local_features if db is not None else None
    if store is None:
        if db is not None and len(db):
            LOG.warning('map %s holds no local features: its entries cannot be verified '
                        '("not_available"); rebuild it with vdna-pr-map', where)
        return verify
    stored = extractor_settings(store.info)
    mine = extractor_settings(FeatureExtractor.from_config(verify).describe())
    if mine == stored:
        return verify
    LOG.info("verify: using the map's local feature settings %s",
             {k: v for k, v in stored.items() if v != mine[k]})
    return dataclasses.replace(verify, **stored)


class LiveVerification:
    """The verifier of a live map (not thread-safe: the runner serialises map access)."""

    def __init__(self, verify: VerifyConfig, live_map,
                 dense: DenseDescriber | None = None) -> None:
        """
        Verify against ``live_map`` (a :class:`~vdna_pr_ros.pipeline.live_map.LiveMap`).

        ``dense``: the describer of the cascade's dense stage (None: off).
        """
        self.cfg = verify
        self.map = live_map
        self.dense = dense
        self.verifier = Verifier(verify)
        self._map_frames: MapFrames | None = None

    def reconfigure(self, verify: VerifyConfig) -> None:
        """Take new matching / RANSAC settings; the extractor (and the map's features) stay."""
        self.cfg = dataclasses.replace(verify, **{k: getattr(self.cfg, k)
                                                  for k in EXTRACTOR_KEYS})
        self.verifier = Verifier(self.cfg)

    def pairs(self, result: Result, seq_len: int) -> list[MapPairs]:
        """
        Return each candidate's claimed map frames to verify against.

        Per candidate (the first ``verify.top_k``): ``(entry holding the frame, its stored
        features)`` newest first, along the candidate's path (its ``speed``, the sequence's
        depth); empty (``not_available``) for entries of a map store, which are not in this
        map, or when the map stores no features.
        """
        candidates = result.candidates[:self.cfg.top_k]
        db = self.map.db
        if db is None or db.local_features is None:
            return [[] for _ in candidates]
        if self._map_frames is None or self._map_frames.db is not db:
            self._map_frames = MapFrames(db)
        pairs = self.cfg.window_pairs or len(result.claimed_stamps) or db.seq_len
        return [self._map_frames.pairs(c['entry'], pairs, float(c.get('speed', 1.0)),
                                       max(1, result.depth), seq_len)
                if c['origin'] != 'store' and c['entry'] < len(db) else []
                for c in candidates]

    def neighbours(self, entry: int, radius: int, limit: int) -> MapPairs:
        """Return the entries a verified pair may be localised to (``MapFrames.neighbours``)."""
        if self._map_frames is None or self._map_frames.db is not self.map.db:
            return []
        return self._map_frames.neighbours(entry, radius, limit)

    def localised(self, result: Result, lock) -> Neighbours:
        """
        Where ``result``'s verified pairs may be localised: only off-speed paths' pairs.

        A path at speed 1 pairs the query and map frames one for one; a path at another
        speed was fitted over its D windows, and its pairs drift with the fit (on the
        Corridor stream every closure more than 2 frames off had speed 0.8 or 1.12), so
        only those pay the neighbours' pairs, among the entries the window's search could
        return. ``lock``: the runner's, held while the map is read (entries may be added).
        """
        speeds = [float(c.get('speed', 1.0)) for c in result.candidates]

        def of(rank: int, entry: int, radius: int) -> MapPairs:
            if rank >= len(speeds) or abs(speeds[rank] - 1.0) < 1e-6:
                return []
            with lock:
                return self.neighbours(entry, radius, result.searched)
        return of

    def peaked(self, result: Result) -> Callable[[int], bool]:
        """
        Whether a candidate's verified pair is localised to its neighbours' inlier peak.

        Only ``result``'s rank 1 carries the sequence acceptance; a claim it does not back
        goes to the peak (``verify.localise_unaccepted`` 'peak'), a backed one to the centre.
        """
        peak = self.cfg.localise_unaccepted == 'peak'
        return lambda rank: peak and not (rank == 0 and result.accepted)

    def orders(self, result: Result, seq_len: int) -> ClaimOrder | None:
        """Return the order each candidate's claimed pairs are tried in (verify.centre_first)."""
        if not self.cfg.centre_first:
            return None
        speeds = [float(c.get('speed', 1.0)) for c in result.candidates]
        return lambda rank, n: claim_order(n, seq_len, speeds[rank] if rank < len(speeds)
                                           else 1.0)

    def verify(self, result: Result, query: QueryFrames, pairs: list[MapPairs],
               intrinsics: Intrinsics | None, budget_ms: float | None = None,
               neighbours_of: Neighbours | None = None,
               order_of: ClaimOrder | None = None) -> None:
        """
        Verify ``result``'s candidates in place (adds ``verification``; may re-rank).

        ``neighbours_of``: where a verified pair may be localised (None: not localised; how:
        :meth:`peaked`); ``order_of``: the order of each candidate's pairs (:meth:`orders`;
        None: newest first).
        """
        # re-ranking puts the nearest verified candidate first: nearer ones are still tried
        distances = [c['distance'] for c in result.candidates] if self.cfg.rerank else None
        outcomes = self.verifier.verify(query, range(len(result.candidates)),
                                        lambda i, n: pairs[i][:n] if i < len(pairs) else [],
                                        intrinsics, self._map_intrinsics(), budget_ms,
                                        distances, neighbours_of, order_of,
                                        self.peaked(result))
        for cand, outcome in zip(result.candidates, outcomes):
            cand['verification'] = outcome.to_dict()
        if self.cfg.rerank and any(o.verified for o in outcomes):
            order = rerank([c['distance'] for c in result.candidates], outcomes)
            result.reranked = order != list(range(len(order)))
            result.candidates = [result.candidates[i] for i in order]
            if order[0] != 0:
                # the sequence decision was taken on the old rank 1, not on this entry
                result.accepted = False

    def _map_intrinsics(self) -> Intrinsics | None:
        store = self.map.db.local_features if self.map.db is not None else None
        values = store.intrinsics if store is not None else None
        return Intrinsics(*values) if values else None

    def attach(self, entry: int, query: LocalFeatures) -> None:
        """Store the local features of an entry added online."""
        self.map.db.attach_local_features(self.verifier.extractor.describe(), {entry: query})

    def summary(self, reranked: bool, live_intrinsics: bool) -> VerificationSummary:
        """Return the candidates document's ``verification`` block for one window."""
        return VerificationSummary(True, self.cfg.features, self.cfg.min_inliers, reranked,
                                   live_intrinsics or self.verifier.intrinsics is not None)

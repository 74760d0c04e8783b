"""
What the node does with one decoded frame, without any ROS: window, descriptor, search, add.

:class:`LivePipeline` is built from a :class:`~vdna_pr_ros.config.Config` (backbone,
calibration, method, map) and fails fast with a :class:`~vdna_pr_ros.errors.VdnaPrError` whose
message says what to fix. A map from ``vdna-pr-map`` records how it was built, so sections the
user left at their defaults (``backbone``, ``descriptor``, ``vdna.seq_len``, the calibration)
are taken from the map, and explicit ones are checked against it.
:meth:`LivePipeline.process` returns a :class:`Result` for every full window: the ranked
candidates among the searchable entries and, in online loop-closure mode, whether the window
was added to the map.

A pipeline takes no locks: one caller at a time. Live, that caller is
:class:`~vdna_pr_ros.pipeline.runner.LiveRunner`, which holds its one lock around every call
(its backbone thread calls only :meth:`LivePipeline.encode`, which reads no window or map
state).
"""

from __future__ import annotations

from collections import deque
import dataclasses
import logging
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from vdna_pr_ros.config import Config
from vdna_pr_ros.errors import ConfigError
from vdna_pr_ros.maps.build import compat_subset
from vdna_pr_ros.maps.domain_stats import DomainStats
from vdna_pr_ros.maps.local_features import GridDescriptors
from vdna_pr_ros.maps.map_record import calibrated_ratio, stored_statistics
from vdna_pr_ros.maps.settings import merge_with_map
from vdna_pr_ros.matching.acceptance import Decision
from vdna_pr_ros.matching.decision import ClosureCalibration, decide, LoopDecision
from vdna_pr_ros.matching.stream import effective_ratio, map_statistics, MatchingStream
from vdna_pr_ros.pipeline.assembly import assemble, backbone_threads
from vdna_pr_ros.pipeline.incremental import make_describer
from vdna_pr_ros.pipeline.live_map import LiveMap
from vdna_pr_ros.pipeline.live_store import StoreLink
from vdna_pr_ros.pipeline.live_verify import LiveVerification, map_verify_config
from vdna_pr_ros.pipeline.streaming import StageTimer
from vdna_pr_ros.pipeline.window_result import (
    AcceptanceSummary, MatchingSummary, Result, VerificationSummary)
from vdna_pr_ros.verification import claimed_frames, Verifier
from vdna_pr_ros.verification.dense_describer import DenseDescriber, resolve_layer

LOG = logging.getLogger(__name__)
#: Thumbnail size (width, height) kept per online entry for ~/match_image.
THUMB = (160, 120)


@dataclasses.dataclass
class EncodedFrame:
    """A frame's backbone features and, for a frame too small for local features, its grid."""

    features: Any
    grid: GridDescriptors | None = None


def adopt_map_settings(cfg: Config, stored: LiveMap) -> Config:
    """Fill the fields left at their defaults with the map's; refuse conflicting ones."""
    return merge_with_map(cfg, stored.db, where=f'map file {stored.path!r}',
                          map_path=stored.path)


def build_matching(cfg: Config, stored: LiveMap | None) -> MatchingStream:
    """
    Build the node's matching stage, against the prebuilt map's statistics and threshold.

    Without a prebuilt map (online loop closure from scratch) map and queries are the same
    stream, so there is nothing to normalise against: normalisation is off (logged).
    """
    matching = cfg.matching
    if stored is None or not len(stored):
        if matching.normalisation != 'none':
            LOG.info('no prebuilt map: matching.normalisation %r is not applied (map and '
                     'queries come from the same stream)', matching.normalisation)
        matching = dataclasses.replace(matching, normalisation='none')
        return MatchingStream(matching, DomainStats.from_descriptors(np.zeros((1, 1)), 'none'))
    db = stored.db
    stats = map_statistics(matching, db.descriptors, stored_statistics(db))
    if db.normalisation is None and matching.normalisation != 'none':
        LOG.info('the map stores no normalisation statistics: computed %r from its %d entries',
                 matching.normalisation, len(db))
    return MatchingStream(matching, stats, calibrated_ratio(db))


class LivePipeline:
    """Backbone -> streaming window -> descriptor -> map search (-> online add)."""

    def __init__(self, cfg: Config) -> None:
        """Load the map, calibration, backbone and method named by ``cfg`` (fails fast)."""
        self.cfg = cfg
        node = cfg.node
        if not node.map_path and not node.online and not node.map_store:
            raise ConfigError(
                'node.map_path is empty and node.online is false: give a map from vdna-pr-map, '
                'set node.online:=true to build one while driving, or node.map_store')
        stored = LiveMap.read(node.map_path) if node.map_path else None
        if stored is not None:
            cfg = self.cfg = adopt_map_settings(cfg, stored)
        cfg = self.cfg = backbone_threads(cfg)
        parts = assemble(cfg, map_db=stored.db if stored is not None else None,
                         needed_by='the node')
        self.backbone, self.calibration = parts.backbone, parts.calibration
        self.method, self.encoder = parts.method, parts.encoder
        record = parts.record()
        if stored is not None:
            expected = compat_subset(record)
            if not node.online:
                expected.pop('seq_len', None)  # queries may use another L than the map
            stored.check(expected)
            self.map = stored
        else:
            self.map = LiveMap(None, record)
        self.map.topic = node.image_topic
        self.matching = build_matching(cfg, stored)
        self.closure_calibration = ClosureCalibration.of_map(
            stored.db if stored is not None else None)
        transform = None if self.matching.map_stats.kind == 'none' else \
            self.matching.normalise_map
        self.map.configure_index(node.index, node.index_approx_above, transform)
        self.describer = self._describer(int(node.max_frame_gap * 1e9))
        self.store = self._open_store(record, stored) if node.map_store else None
        self.verification = self._make_verification()
        # the window stamps of the current sequence, newest first (its claimed query frames)
        self._sequence_windows: deque[list[int]] = deque(
            maxlen=max(1, cfg.matching.sequence_length))
        self.adding = node.online
        self._windows = 0
        self._last_added: int | None = None
        self._last_added_pose: np.ndarray | None = None
        self.thumbs: dict[int, np.ndarray] = {}

    def _make_verification(self) -> LiveVerification | None:
        """Build the ``verify`` section's verification (the map's features fix the extractor)."""
        verify = self.cfg.verify
        if not verify.enabled or verify.features == 'none':
            return None
        verify = map_verify_config(resolve_layer(verify, self.backbone.layer_names),
                                   self.map.db, self.map.path)
        self.cfg = dataclasses.replace(self.cfg, verify=verify)
        return LiveVerification(verify, self.map, DenseDescriber.from_config(
            verify, self.backbone.layer_names))

    @property
    def verifier(self) -> Verifier | None:
        """Geometric verifier of the ``verify`` section (None when it is off)."""
        return self.verification.verifier if self.verification is not None else None

    def _open_store(self, record: dict, stored: LiveMap | None) -> StoreLink:
        """Open ``node.map_store`` in the map's descriptor space (compact maps: projected)."""
        db = stored.db if stored is not None else None
        if db is not None:
            dim, projection = db.dim, db.projection
        else:
            dim, projection = self._descriptor_size(), None
        node = self.cfg.node
        return StoreLink(node.map_store, dim=dim, seq_len=self.cfg.vdna.seq_len, record=record,
                         compat=compat_subset(record), projection=projection,
                         robot=node.robot_id, session=node.session_id,
                         map_id=self.map.map_id)

    def _describer(self, max_gap_ns: int = 0):
        """Return a describer of this method (incremental unless node.incremental_window off)."""
        return make_describer(self.encoder, self.method, self.cfg.vdna.seq_len, max_gap_ns,
                              self.cfg.node.incremental_window)

    def _descriptor_size(self) -> int:
        """Descriptor length of this method, from one blank window."""
        describer = self._describer()
        desc = None
        for i in range(self.cfg.vdna.seq_len):
            desc, _ = describer.push(np.zeros((64, 64, 3), np.uint8), i)
        return int(desc.numel())

    # -- configuration that may change while running ----------------------------------------
    def update(self, cfg: Config) -> None:
        """Apply changed dynamic (``node``) parameters."""
        self.cfg = dataclasses.replace(self.cfg, node=cfg.node, matching=cfg.matching)
        if self.verification is not None:
            # the extractor and the map's features stay; the matching/RANSAC settings may change
            self.verification.reconfigure(cfg.verify)
            self.cfg = dataclasses.replace(self.cfg, verify=self.verification.cfg)
        self.describer.window.max_gap_ns = int(cfg.node.max_frame_gap * 1e9)
        acceptor = self.matching.acceptor
        acceptor.accept_score = cfg.matching.accept_score
        acceptor.accept_ratio = self.matching.ratio = effective_ratio(
            cfg.matching, calibrated_ratio(self.map.db if self.map.n_prebuilt else None))

    def warm_up(self, size: tuple[int, int] = (480, 640)) -> None:
        """Run one dummy window through every stage so that the first real frame is fast."""
        describer = self._describer()  # the same kind: its compiled kernels load here
        blank = np.zeros(size + (3,), np.uint8)
        for i in range(self.cfg.vdna.seq_len):
            describer.push(blank, i)

    def reset_window(self) -> None:
        """Empty the sliding window (the next L frames start a new sequence)."""
        self.describer.reset()
        self.matching.reset()
        self._sequence_windows.clear()

    def _claimed_stamps(self, depth: int) -> list[int]:
        """Return the stamps of the claimed query frames of a sequence ``depth`` windows deep."""
        history = self._sequence_windows
        return [int(history[s][-1 - j]) for s, j in
                claimed_frames(self.cfg.vdna.seq_len, min(max(depth, 1), len(history)))]

    # -- one frame --------------------------------------------------------------------------
    def process(self, rgb: np.ndarray, stamp_ns: int, pose: np.ndarray | None = None,
                timer: StageTimer | None = None) -> Result | None:
        """Push one frame; return the window's candidates once the window is full."""
        timer = timer or StageTimer()
        return self.process_encoded(self.encode(rgb, timer), rgb, stamp_ns, pose, timer)

    def encode(self, rgb: np.ndarray, timer: StageTimer | None = None):
        """
        First half of :meth:`process`: the backbone and binning of one frame.

        It reads no window or map state, so the node runs it on its own thread, the next
        frame's backbone beside this frame's :meth:`process_encoded`. A frame too small for
        local features comes back as an :class:`EncodedFrame` with its dense grid, taken
        from the same backbone pass (``verify.dense``).
        """
        dense = self.verification.dense if self.verification is not None else None
        size = (int(rgb.shape[1]), int(rgb.shape[0]))
        if dense is None or not dense.wanted(self.verifier.extractor, size):
            return self.describer.encode(rgb, timer)
        layers: list = []
        features = self.describer.encode(rgb, timer, layers)
        return EncodedFrame(features, dense.from_layers(layers, self.backbone.layer_names,
                                                        [size])[0])

    def process_encoded(self, frame, rgb: np.ndarray, stamp_ns: int,
                        pose: np.ndarray | None = None,
                        timer: StageTimer | None = None) -> Result | None:
        """Second half of :meth:`process`: window, descriptor, search, add (stamp order)."""
        timer = timer or StageTimer()
        if isinstance(frame, EncodedFrame):
            frame = frame.features
        resets = sum(self.describer.window.resets.values())
        desc, _ = self.describer.push_encoded(frame, stamp_ns, timer)
        if sum(self.describer.window.resets.values()) != resets:
            self.matching.reset()  # a gap or stamps going backwards: a new sequence
            self._sequence_windows.clear()
        if desc is None:
            return None
        window_stamps = self.describer.window.stamps()
        self._sequence_windows.appendleft(window_stamps)
        node = self.cfg.node
        query = desc.numpy()[None]
        searched = self.map.searchable(stamp_ns, int(node.exclude_recent_s * 1e9),
                                       node.exclude_recent_entries)
        # a compact map searches projected descriptors: normalise in the map's space
        in_map = self.map.db.project(query) if self.map.db is not None else query
        normalised = self.matching.normalise(in_map[0])
        timer.lap('normalise')
        candidates, decision, depth = [], None, 0
        if searched > 0:
            found = self.matching.match(
                normalised, lambda q, n: self.map.search_arrays(q, n, searched), searched)
            seq, top = found.sequence, node.top_k
            candidates = self.map.describe(seq.entries[:top], seq.distances[:top], {
                'sequence_score': seq.scores[:top], 'speed': seq.speeds[:top]})
            decision, depth = found.decision, seq.depth
        if self.store is not None:  # the fleet's entries: no sequence evidence, ranked after
            stored = self.store.search(query, node.top_k, stamp_ns,
                                       int(node.exclude_recent_s * 1e9),
                                       node.store_other_robots_only)
            # up to top_k of the map's, then up to top_k of the store's
            candidates = candidates + [{**c, 'sequence_score': 1.0, 'speed': 1.0}
                                       for c in stored][:node.top_k]
        timer.lap('search')
        self._last_added = None
        added = self._maybe_add(query, normalised, window_stamps, pose, rgb)
        timer.lap('add')
        return Result(int(stamp_ns), window_stamps, candidates, searched, added, timer.stages,
                      decision, depth, self._accept(decision, candidates), self._last_added,
                      claimed_stamps=(self._claimed_stamps(depth)
                                      if self.verification is not None else []))

    def _accept(self, decision: Decision | None, candidates: list[dict]) -> bool:
        """Return the matching decision, gated (when set) by the single-window distance."""
        best = candidates[0] if candidates else {}
        return decide(None if decision is None else decision.accepted, best.get('distance'),
                      best.get('origin'), self.cfg.node.accept_distance).accepted

    def decide_closure(self, result: Result) -> LoopDecision:
        """Return the loop-closure decision on ``result``'s best candidate (after verification)."""
        best = result.candidates[0] if result.candidates else {}
        status, verifier = None, self.cfg.verify.features
        if self.verification is not None:
            check = best.get('verification') or {}
            status, verifier = check.get('status', 'off'), check.get('verifier') or verifier
        decision = result.decision
        made = decide(None if decision is None else decision.accepted, best.get('distance'),
                      best.get('origin'), self.cfg.node.accept_distance, status,
                      1.0 if decision is None else decision.ratio, self.closure_calibration,
                      # a re-ranked rank 1 was not the sequence's: it needs the acceptance
                      verifier, self.cfg.verify.close_unaccepted and not result.reranked)
        if made.accepted and not result.accepted:  # re-ranked: rank 1 is another entry now
            made = dataclasses.replace(made, accepted=False, loop_closure=False,
                                       decided_by='verification')
        return made

    def describe_matching(self, result: Result) -> tuple[MatchingSummary, AcceptanceSummary]:
        """Return how ``result`` was matched and the evidence and thresholds of acceptance."""
        m, acceptor = self.matching.cfg, self.matching.acceptor
        decision = result.decision or Decision(False, 1.0, 1.0, 0)
        speeds = self.matching.sequence.speeds
        matching = MatchingSummary(self.matching.map_stats.name, m.sequence_length,
                                   result.depth, float(speeds.min()), float(speeds.max()))
        acceptance = AcceptanceSummary(
            decision.score, decision.ratio, decision.consistency, acceptor.accept_score,
            acceptor.accept_ratio, acceptor.agree_k, acceptor.agree_m,
            self.cfg.node.accept_distance)
        return matching, acceptance

    def verification_summary(self, reranked: bool, live_intrinsics: bool
                             ) -> VerificationSummary:
        """How this window's candidates were verified (the document's ``verification``)."""
        if self.verification is None:
            return VerificationSummary(False, 'none', self.cfg.verify.min_inliers, reranked,
                                       False)
        return self.verification.summary(reranked, live_intrinsics)

    def resets(self) -> dict[str, int]:
        """How often the window restarted, by reason (``backwards``, ``gap``)."""
        return dict(self.describer.window.resets)

    def resets_since(self, before: dict[str, int]) -> list[str]:
        """Return the reasons the window restarted since :meth:`resets` returned ``before``."""
        return [k for k, v in self.describer.window.resets.items() if v != before.get(k)]

    def _maybe_add(self, query: np.ndarray, normalised: np.ndarray, window_stamps: list[int],
                   pose: np.ndarray | None, rgb: np.ndarray) -> bool:
        if not self.adding:
            return False
        self._windows += 1
        node = self.cfg.node
        if node.add_every_metres > 0 and pose is not None:
            last = self._last_added_pose
            if last is not None and np.linalg.norm(pose[:3] - last[:3]) < node.add_every_metres:
                return False
        elif (self._windows - 1) % node.add_every:
            return False
        if self.store is not None:
            self.store.add(query, window_stamps, pose)
            if pose is not None:
                self._last_added_pose = pose
            return True
        entry = self.map.add(query, window_stamps, pose, normalised)
        self._last_added = entry
        if pose is not None:
            self._last_added_pose = pose
        if node.publish_match_image:
            self.thumbs[entry] = cv2.resize(rgb, THUMB, interpolation=cv2.INTER_AREA)
        return True

    def thumbnail(self, entry: int) -> np.ndarray | None:
        """RGB image of an entry added online for ~/match_image (prebuilt maps store none)."""
        return self.thumbs.get(entry)

    def map_info(self, searched: int, frame_id: str) -> dict:
        """Return the ``map`` block of a candidates document (store entries counted in)."""
        info = self.map.info(searched, frame_id)
        if self.store is not None:
            info['size'] += self.store.size()
            info['version'] += self.store.added
            info['searched'] = min(info['size'], info['searched'] + self.store.size())
        return info

    def save_map(self, path: str | Path, overwrite: bool = False) -> int:
        """Write the map (prebuilt plus online entries) atomically; return its size."""
        if self.store is not None:
            self.store.store.flush()
            if not len(self.map):
                return self.store.size()
        self.map.save(path, overwrite)
        return len(self.map)

    def close(self) -> None:
        """Release the map store (a file store is written, a server flushed)."""
        if self.store is not None:
            self.store.close()

"""
The live runner's verification stage: claimed query frames, their local features, the verifier.

The window stage hands each window's candidates over (:meth:`VerifyStage.hand_over`) and goes
on with the next frame. The stage keeps the window's images (by reference) and, once
described, the local features of the claimed frames: a candidate also claims its sequence's
earlier windows (up to D + L - 1 frames), whose images are gone but whose features stay
cached. Threaded, it runs on its own thread with a newest-only slot, and a window it had no
time for goes out with its candidates ``skipped``; in order (offline), every window is
verified before the next frame. Threaded (and with ``verify.prefetch``), each frame's local
features are extracted on one more thread as soon as the window stage takes the frame
(:meth:`VerifyStage.keep_image`): the extraction overlaps the window, descriptor and search
instead of adding to the window's verification (the
:class:`~vdna_pr_ros.verification.FeatureCache` holds the pending result, which the verifier
waits for).
"""

from __future__ import annotations

from collections import deque
from concurrent.futures import ThreadPoolExecutor
import dataclasses
import threading
import time
from typing import Callable

import numpy as np

from vdna_pr_ros.maps.local_features import GridDescriptors
from vdna_pr_ros.pipeline.live import LivePipeline
from vdna_pr_ros.pipeline.run_records import Frame, VerifyJob
from vdna_pr_ros.pipeline.run_stats import RateLimitedLog, Stats
from vdna_pr_ros.pipeline.streaming import LatestSlot
from vdna_pr_ros.pipeline.window_result import Result
from vdna_pr_ros.verification import (
    FeatureCache, FeatureExtractor, Intrinsics, PairResult, QueryFrames, SKIPPED)

#: Called with a job once its candidates carry their verification (or ``skipped``).
Emit = Callable[[VerifyJob], None]


class VerifyStage:
    """Verification of the candidates of each window, on its own thread or in order."""

    def __init__(self, pipeline: LivePipeline, lock: threading.RLock, stats: Stats,
                 log: RateLimitedLog, emit: Emit, threaded: bool) -> None:
        """Hold the window's images and the claimed frames' features for ``pipeline``."""
        self.pipeline = pipeline
        self._lock = lock  # the runner's lock over the pipeline and the map
        self._stats = stats
        self._log = log
        self._emit = emit
        cfg = pipeline.cfg
        self._recent: deque[tuple[int, np.ndarray]] = deque(maxlen=cfg.vdna.seq_len)
        self._features = FeatureCache(cfg.matching.sequence_length + 2 * cfg.vdna.seq_len)
        # dense grids of frames too small for local features, from the backbone pass
        self._grids = FeatureCache(self._features.size)
        self.intrinsics: Intrinsics | None = None
        self.generation = 0  # bumped when stamps go backwards (frame keys are reused)
        self._slot = LatestSlot()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._work, name='vpr_verify', daemon=True) \
            if threaded else None
        self._describer = ThreadPoolExecutor(1, 'vpr_describe') \
            if threaded and cfg.verify.prefetch else None
        self._extractor: FeatureExtractor | None = None  # the describer's own detector

    def start(self) -> None:
        """Start the verifier thread (threaded mode)."""
        if self._thread is not None:
            self._thread.start()

    def close(self, timeout: float = 30.0) -> None:
        """Stop the thread after the job it is on."""
        self._stop.set()
        self._slot.close()
        if self._thread is not None and self._thread.is_alive():
            self._thread.join(timeout=timeout)
        if self._describer is not None:
            self._describer.shutdown(wait=False, cancel_futures=True)

    def keep_image(self, frame: Frame, grid: GridDescriptors | None = None) -> None:
        """
        Hold ``frame``'s image while it is in the window; threaded, start describing it.

        ``grid``: the frame's dense grid when it is too small for local features.
        """
        self._recent.append((frame.stamp_ns, frame.rgb))
        if grid is not None:
            self._grids.put(frame.stamp_ns, grid)
        if self._describer is not None and not self._stop.is_set():
            self._features.put_pending(frame.stamp_ns,
                                       self._describer.submit(self._describe, frame.rgb))

    def _describe(self, rgb: np.ndarray):
        """Extract ``rgb``'s local features with the map's settings, on the describer thread."""
        # its own detector: OpenCV's are not documented as safe to share between threads
        wanted = self.pipeline.verifier.extractor
        if self._extractor is None or self._extractor.describe() != wanted.describe():
            self._extractor = FeatureExtractor.from_config(self.pipeline.verifier.cfg)
        return self._extractor.extract(rgb)

    def set_intrinsics(self, intrinsics: Intrinsics) -> None:
        """Use ``intrinsics`` for relative poses; outcomes kept so far used other ones."""
        if intrinsics != self.intrinsics:
            self.pipeline.verifier.memo.clear()
        self.intrinsics = intrinsics

    def forget(self) -> None:
        """Drop the query frames' features and pair outcomes, which are keyed by stamp."""
        self.generation += 1
        self._features.clear()
        self._grids.clear()
        self.pipeline.verifier.memo.clear()

    def hand_over(self, frame: Frame, result: Result, map_info: dict,
                  thumb: np.ndarray | None, timer) -> None:
        """Verify ``result``'s candidates now (in order) or on the thread (newest-only)."""
        images = dict(self._recent)
        frames = [(s, images.get(s)) for s in result.claimed_stamps]
        with self._lock:
            pairs = self.pipeline.verification.pairs(result, self.pipeline.cfg.vdna.seq_len)
        job = VerifyJob(frame, result, map_info, thumb, timer, frames, pairs, self.generation)
        if self._thread is None:
            self._run(job, budget_ms=0.0)
            return
        old = self._slot.swap(job)
        if old is not None:
            self._emit_unverified(old)

    def _work(self) -> None:
        while not self._stop.is_set():
            job = self._slot.get(timeout=0.2)
            if job is not None:
                self._run(job, self.pipeline.cfg.verify.budget_ms)

    def _run(self, job: VerifyJob, budget_ms: float) -> None:
        try:
            self._verify(job, budget_ms)
        except Exception as err:  # keep the runner alive; the window goes out unverified
            self._log.warn('verify', f'verification failed: {type(err).__name__}: {err}')
            self._emit(job)

    def _verify(self, job: VerifyJob, budget_ms: float) -> None:
        """Verify ``job``'s candidates within ``budget_ms`` (0: no limit) and emit it."""
        start = time.monotonic()
        job.timer.lap('verify_wait')
        pipeline = self.pipeline
        query = QueryFrames(pipeline.verifier.extractor, job.frames, self._features,
                            self._grids)
        if job.result.added_entry is not None and len(query):
            with self._lock:
                pipeline.verification.attach(job.result.added_entry, query.features(0))
        left = max(1e-3, budget_ms - (time.monotonic() - start) * 1e3) if budget_ms > 0 \
            else 0.0
        verification = pipeline.verification
        verification.verify(job.result, query, job.pairs, self.intrinsics, left,
                            verification.localised(job.result, self._lock),
                            verification.orders(job.result, pipeline.cfg.vdna.seq_len))
        job.timer.lap('verify')
        best = job.result.candidates[0] if job.result.candidates else None
        self._stats.count('verified', int(bool(best and best['verification']['verified'])))
        self._emit(job)
        if job.generation != self.generation:
            self.forget()  # the stamps went backwards while this window was verified
            return
        # Describe the window's frames while their images are held (after emitting: no
        # latency for this window). Later windows claim them too, when the images are gone;
        # frames of windows the verifier skipped would otherwise stay undescribed.
        try:
            for k in range(min(len(query), pipeline.cfg.vdna.seq_len)):
                query.features(k)
        except Exception as err:  # the window is out; later windows report not_available
            self._log.warn('verify', f'describing frames failed: {type(err).__name__}: {err}')

    def _emit_unverified(self, job: VerifyJob) -> None:
        """Emit a window the verifier had no time for, its candidates ``skipped``."""
        skipped = PairResult(SKIPPED).to_dict()
        for candidate in job.result.candidates[:self.pipeline.cfg.verify.top_k]:
            candidate['verification'] = dict(skipped)
        if job.result.added_entry is not None:
            query = self._features.get(job.frame.stamp_ns)
            if query is None:
                query = self.pipeline.verifier.extractor.extract(job.frame.rgb)
            grid = self._grids.get(job.frame.stamp_ns)
            if grid is not None and query.dense is None:
                query = dataclasses.replace(query, dense=grid)
            self._features.put(job.frame.stamp_ns, query)
            with self._lock:
                self.pipeline.verification.attach(job.result.added_entry, query)
        self._stats.count('verify_skipped')
        self._emit(job)

"""
The live runner: camera frames in, one :class:`WindowOutput` per full window out, no ROS.

Threaded (the node): :meth:`LiveRunner.submit` leaves a decoded frame in a newest-only slot;
a backbone thread runs the backbone (and binning) on the newest frame and hands it to the
worker thread, which runs the window, descriptor, search and acceptance in stamp order while
the backbone thread goes on with the next frame (``node.pipeline_threads`` 2; with 1 the
worker does both). The hand-off holds one frame, so a slow pipeline drops stale frames in the
inbound slot (counted) instead of building a queue. Verification runs on a third thread
(:class:`~vdna_pr_ros.pipeline.verify_stage.VerifyStage`).

In order (``threaded=False``: offline replays, tests): :meth:`submit` runs every stage for
the frame before it returns, verification without a time budget, and nothing is dropped, so
offline results come from the same code path as live ones.

Locking: the runner's one lock guards the pipeline and its map; :class:`LivePipeline` itself
takes no locks, and nothing outside this module calls into it while the runner runs.
"""

from __future__ import annotations

import queue
import threading
import time
from typing import Any, Callable, Iterable

from vdna_pr_ros.config import Config
from vdna_pr_ros.errors import ActivationError, VdnaPrError
from vdna_pr_ros.pipeline.arrivals import ArrivalMonitor
from vdna_pr_ros.pipeline.live import LivePipeline
from vdna_pr_ros.pipeline.live_map import backup_path, MapOverwriteError, rescue_path
from vdna_pr_ros.pipeline.pose_history import PoseHistory
from vdna_pr_ros.pipeline.run_records import Encoded, Frame, VerifyJob, WindowOutput
from vdna_pr_ros.pipeline.run_stats import RateLimitedLog, RunnerStatus, Stats
from vdna_pr_ros.pipeline.streaming import LatestSlot, StageTimer
from vdna_pr_ros.pipeline.verify_stage import VerifyStage
from vdna_pr_ros.pipeline.window_result import Result
from vdna_pr_ros.verification import Intrinsics

#: Called with every full window, from the runner's threads (or in order from submit).
Publish = Callable[[WindowOutput], None]


class LiveRunner:
    """Threads, slots and the lock around a :class:`LivePipeline` (see the module docstring)."""

    def __init__(self, pipeline: LivePipeline, publish: Publish, logger: Any,
                 threaded: bool = True) -> None:
        """Wrap ``pipeline``; ``publish`` gets each window, ``logger`` its warnings."""
        self.pipeline = pipeline
        self._publish = publish
        self.log = RateLimitedLog(logger)
        self.stats = Stats()
        self.arrivals = ArrivalMonitor()
        self.poses = PoseHistory()
        self._lock = threading.RLock()
        self._threaded = threaded
        self._slot = LatestSlot()
        self._handoff: queue.Queue[Encoded] = queue.Queue(maxsize=1)
        self._stop = threading.Event()
        self._last_stamp: int | None = None
        self._threads: list[threading.Thread] = []
        # with one pipeline thread the worker runs the backbone too
        self._worker_encodes = self.cfg.node.pipeline_threads < 2
        if threaded:
            self._threads.append(threading.Thread(target=self._work, name='vpr_worker',
                                                  daemon=True))
            if not self._worker_encodes:
                self._threads.append(threading.Thread(target=self._encode_work,
                                                      name='vpr_backbone', daemon=True))
        self.verify = VerifyStage(pipeline, self._lock, self.stats, self.log, self._emit_job,
                                  threaded) if pipeline.verifier is not None else None

    @property
    def cfg(self) -> Config:
        """Return the pipeline's configuration (the map's settings adopted)."""
        return self.pipeline.cfg

    def start(self) -> None:
        """Start the threads (threaded mode)."""
        if self.verify is not None:
            self.verify.start()
        for thread in self._threads:
            thread.start()

    # -- input ------------------------------------------------------------------------------
    def admit(self, stamp_ns: int) -> bool:
        """
        Count a frame's arrival (losses told from stamp gaps); False to skip decoding it.

        A frame less than ``node.min_stamp_gap`` after the previous one is throttled.
        """
        self.stats.count('received')
        with self.stats.lock:  # status() reads the monitor from the diagnostics thread
            missing = self.arrivals.observe(stamp_ns, self.cfg.node.expected_rate_hz)
        if missing:
            self.log.warn('lost', 'frames are missing between arrivals (stamp gaps of several '
                          'camera periods): see lost_frames in /diagnostics')
        gap, last = self.cfg.node.min_stamp_gap, self._last_stamp
        if gap > 0 and last is not None and 0 <= stamp_ns - last < gap * 1e9:
            self.stats.count('throttled')
            return False
        return True

    def submit(self, frame: Frame) -> None:
        """Queue a decoded, admitted frame (threaded) or process it now (in order)."""
        self._last_stamp = frame.stamp_ns
        if not self._threaded:
            timer = self._start_timer(frame)
            self._guarded(lambda: self._process(frame, self.pipeline.encode(frame.rgb, timer),
                                                timer))
            return
        if self._slot.put(frame):
            self.log.warn('dropped', 'dropping frames: the pipeline is slower than the input; '
                          'it processes the newest frame (see dropped_frames in /diagnostics)')

    def middleware_lost(self, change: int) -> None:
        """Count frames the middleware reports lost (DDS sample-lost status) before arrival."""
        with self.stats.lock:
            self.arrivals.middleware_lost(change)
        if change > 0:
            self.log.warn('lost', 'the middleware reports camera messages lost before arrival: '
                          'see lost_frames in /diagnostics')

    def reject(self, reason: str, text: str) -> None:
        """Count a message the face could not turn into a frame, and log it (rate-limited)."""
        self.stats.reject(reason)
        self.log.warn(f'reject:{reason}', text)

    def set_intrinsics(self, intrinsics: Intrinsics) -> None:
        """Camera intrinsics for relative poses (from ``camera_info``)."""
        if self.verify is not None:
            self.verify.set_intrinsics(intrinsics)

    # -- threads ----------------------------------------------------------------------------
    def _encode_work(self) -> None:
        """Backbone thread: newest inbound frame -> backbone + binning -> the worker."""
        while not self._stop.is_set():
            frame = self._slot.get(timeout=0.2)
            if frame is None:
                continue
            timer = self._start_timer(frame)
            encoded = self._guarded(lambda: Encoded(
                frame, self.pipeline.encode(frame.rgb, timer), timer))
            while encoded is not None and not self._stop.is_set():
                try:  # blocks while the worker is busy: the inbound slot then drops frames
                    self._handoff.put(encoded, timeout=0.2)
                    break
                except queue.Full:
                    continue

    def _work(self) -> None:
        """Worker thread: window, descriptor, search (and the backbone with one thread)."""
        while not self._stop.is_set():
            if self._worker_encodes:
                frame = self._slot.get(timeout=0.2)
                if frame is not None:
                    timer = self._start_timer(frame)
                    self._guarded(lambda: self._process(
                        frame, self.pipeline.encode(frame.rgb, timer), timer))
                continue
            try:
                encoded = self._handoff.get(timeout=0.2)
            except queue.Empty:
                continue
            encoded.timer.lap('handoff')
            self._guarded(lambda: self._process(encoded.frame, encoded.features,
                                                encoded.timer))

    @staticmethod
    def _start_timer(frame: Frame) -> StageTimer:
        timer = StageTimer()
        timer.stages['decode'] = frame.decode_s
        timer.stages['queue'] = time.monotonic() - frame.decoded if frame.decoded else 0.0
        return timer

    def _guarded(self, step: Callable[[], Any]) -> Any:
        """Run ``step()``; a failure skips the frame (counted, logged) and returns None."""
        try:
            return step()
        except ActivationError as err:
            self.reject('nan', f'frame skipped: {err}')
        except VdnaPrError as err:
            self.reject('pipeline', f'frame skipped: {err}')
        except Exception as err:  # keep the runner alive; report what broke
            self.stats.reject('error')
            self.log.warn('worker', f'frame skipped: {type(err).__name__}: {err}')
        return None

    def _process(self, frame: Frame, features: Any, timer: StageTimer) -> None:
        if self.verify is not None:
            self.verify.keep_image(frame, getattr(features, 'grid', None))
        node = self.cfg.node
        with self._lock:
            resets = self.pipeline.resets()
            result = self.pipeline.process_encoded(features, frame.rgb, frame.stamp_ns,
                                                   self.poses.at(frame.stamp_ns), timer)
            restarted = self.pipeline.resets_since(resets)
            map_info = self.pipeline.map_info(result.searched if result else 0, node.map_frame)
            thumb = None
            if result is not None and result.candidates and node.publish_match_image:
                thumb = self.pipeline.thumbnail(result.candidates[0]['entry'])
        for reason in restarted:
            self._window_restarted(reason, frame.stamp_ns)
        self.stats.count('processed')
        if result is None:
            return
        if self.verify is None:
            self._emit(frame, result, map_info, thumb, timer)
        else:
            self.verify.hand_over(frame, result, map_info, thumb, timer)

    def _window_restarted(self, reason: str, stamp_ns: int) -> None:
        if reason == 'backwards' and self.verify is not None:
            self.verify.forget()  # stamps may now name other images
        self.log.warn(f'reset:{reason}', f'window restarted: stamp {stamp_ns} ' + (
            'went backwards' if reason == 'backwards' else
            f'is more than node.max_frame_gap={self.cfg.node.max_frame_gap} s after the '
            'previous frame'))

    # -- output -----------------------------------------------------------------------------
    def _emit_job(self, job: VerifyJob) -> None:
        self._emit(job.frame, job.result, job.map_info, job.thumb, job.timer)

    def _emit(self, frame: Frame, result: Result, map_info: dict, thumb: Any,
              timer: StageTimer) -> None:
        latency = dict(timer.stages)
        latency['total'] = time.monotonic() - frame.received if frame.received else 0.0
        with self._lock:
            result.closure = self.pipeline.decide_closure(result)
            matching, acceptance = self.pipeline.describe_matching(result)
            summary = self.pipeline.verification_summary(
                result.reranked, self.verify is not None and self.verify.intrinsics is not None)
        self._publish(WindowOutput(frame, result, map_info, matching, acceptance, summary,
                                   self.pipeline.method.name, latency, thumb))
        timer.lap('publish')
        latency['publish'] = timer.stages['publish']
        latency['total'] = time.monotonic() - frame.received if frame.received else 0.0
        with self.stats.lock:
            self.stats.windows += 1
            self.stats.added += int(result.added)
            self.stats.latency.append(latency)

    def status(self) -> RunnerStatus:
        """Snapshot of rates, counters, map state and latencies (for /diagnostics)."""
        input_hz, processed_hz = self.stats.rates()
        stats = self.stats
        with stats.lock:
            counts = (stats.received, stats.processed, stats.windows, self._slot.dropped,
                      stats.throttled, self.arrivals.lost, dict(stats.rejected), stats.added,
                      stats.verified, stats.verify_skipped)
            self.arrivals.expect(self.cfg.node.expected_rate_hz)  # changed since a frame
            arrivals, period = self._arrival_fields(), self.arrivals.period_ns
        with self._lock:
            size, adding = len(self.pipeline.map), self.pipeline.adding
            resets = self.pipeline.resets()
        return RunnerStatus(input_hz, processed_hz, *counts, size, adding, resets,
                            period / 1e6 if period else None, stats.percentiles(), **arrivals)

    def _arrival_fields(self) -> dict[str, Any]:
        expected = self.cfg.node.expected_rate_hz
        return {'lost_by_stamps': self.arrivals.by_stamps,
                'lost_by_middleware': self.arrivals.by_middleware,
                'expected_rate_hz': expected or None,
                'received_rate_hz': self.arrivals.received_rate_hz,
                'rate_shortfall': self.arrivals.rate_shortfall()}

    # -- control ----------------------------------------------------------------------------
    def update(self, cfg: Config, adding: bool | None = None) -> None:
        """Apply changed dynamic parameters (and switch online adding when given)."""
        with self._lock:
            self.pipeline.update(cfg)
            if adding is not None:
                self.pipeline.adding = adding

    def reset_window(self) -> None:
        """Empty the sliding window (the next L frames start a new sequence)."""
        with self._lock:
            self.pipeline.reset_window()

    def save_map(self, path: str, overwrite: bool | None = None) -> int:
        """Write the map atomically (``node.overwrite_map`` unless given); return its size."""
        overwrite = self.cfg.node.overwrite_map if overwrite is None else overwrite
        with self._lock:
            return self.pipeline.save_map(path, overwrite)

    def close(self) -> int:
        """
        Stop the threads, save the map when ``node.save_map_on_shutdown`` is set, close.

        Return the exit code: 0, or 1 when the save failed (logged in one line; the previous
        file is unchanged). A path holding another map gets a timestamped file beside it.
        """
        self._stop.set()
        self._slot.close()
        for thread in reversed(self._threads):
            if thread.is_alive():
                thread.join(timeout=30.0)
        if self.verify is not None:
            self.verify.close()
        code = self._shutdown_save()
        try:
            with self._lock:
                self.pipeline.close()  # a file map store is written, a server flushed
        except Exception as err:
            self.log.logger.error(f'cannot close the map store: {one_line(err)}')
            code = 1
        return code

    def _shutdown_save(self) -> int:
        path, logger = self.cfg.node.save_map_on_shutdown, self.log.logger
        if not path:
            return 0
        if not len(self.pipeline.map):
            logger.warning(f'the map is empty: nothing saved to {path}')
            return 0
        try:
            try:
                size = self.save_map(path)
            except MapOverwriteError as err:
                logger.warning(str(err))
                path = str(backup_path(path))
                size = self.save_map(path, overwrite=False)
        except Exception as err:  # report any writer failure in one line
            logger.error(f'cannot save the map to {path} at shutdown: {one_line(err)}')
            self._save_rescue_copy()
            return 1
        logger.info(f'saved the map ({size} entries) to {path}')
        return 0

    def _save_rescue_copy(self) -> None:
        """Last resort before the map in memory is gone: a copy in the temporary folder."""
        rescue = rescue_path(self.pipeline.map.map_id)
        try:
            size = self.save_map(rescue, overwrite=True)
        except Exception as err:
            self.log.logger.error(f'no rescue copy either ({rescue}): {one_line(err)}')
            return
        self.log.logger.warning(f'saved a rescue copy of the map ({size} entries) to '
                                f'{rescue}')


def run_in_order(pipeline: LivePipeline, frames: Iterable[Frame], publish: Publish,
                 logger: Any) -> RunnerStatus:
    """
    Run ``frames`` through the live runner in order (no threads, no drops, no time budget).

    What the node would publish for a camera slow enough never to drop a frame, computed by
    the node's own code path; the map is saved at the end when ``node.save_map_on_shutdown``
    is set. Returns the runner's final status.
    """
    runner = LiveRunner(pipeline, publish, logger, threaded=False)
    for frame in frames:
        frame.received = frame.received or time.monotonic()
        if runner.admit(frame.stamp_ns):
            runner.submit(frame)
    status = runner.status()
    code = runner.close()
    if code:
        raise VdnaPrError('the in-order run could not save or close its map (see the log)')
    return status


def one_line(err: BaseException) -> str:
    """Return an exception as one line (its type named unless it is one of ours)."""
    text = ' '.join(str(err).split())
    return text if isinstance(err, VdnaPrError) else f'{type(err).__name__}: {text}'

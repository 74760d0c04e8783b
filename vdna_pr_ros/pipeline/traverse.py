"""
The one traverse service of the tools: sources -> calibration -> per-frame features -> windows.

Every offline tool (calibrate, map, eval, train, bench) goes through these functions, so a
traverse is read and run through the backbone once, the same code path serves bags and image
folders, and there is one cache key scheme (:func:`cache_folder`) and one "load a calibration
or calibrate" path (:func:`calibration_for`).

:func:`traverse_windows` streams a source through the encoder and the streaming window
(:func:`~vdna_pr_ros.features.windows.describe_stream`): memory does not grow with the
traverse. :func:`traverse_features` writes the per-frame features a method needs to an
on-disk cache as they come and returns them memory-mapped; it serves what needs a whole
traverse at once (exact EMD, VLAD's k-means, training, the benchmark's shared pass).
"""

from __future__ import annotations

import contextlib
from dataclasses import asdict, dataclass
import hashlib
import json
import logging
from pathlib import Path
import tempfile
from typing import Any, Iterable, Iterator, Sequence

import numpy as np

from vdna_pr_ros.backbones import build_backbone
from vdna_pr_ros.backbones.base import Backbone
from vdna_pr_ros.config import Config
from vdna_pr_ros.errors import ArtefactFormatError, ConfigError
from vdna_pr_ros.features.frames import (batched, encode_frames, FeatureWriter, FrameEncoder,
                                         TraverseFeatures)
from vdna_pr_ros.features.windows import describe_stream, TraverseWindows
from vdna_pr_ros.io.sources import FrameSource, open_source
from vdna_pr_ros.methods import Method
from vdna_pr_ros.vdna.calibration import calibrate, Calibration

logger = logging.getLogger(__name__)

#: Fewest frames a calibration may use (``--min-calibration-frames`` lowers it) ...
CALIBRATION_MIN_FRAMES = 5
#: ... and below how many a warning says the neuron ranges are poorly estimated.
CALIBRATION_FEW_FRAMES = 50


@dataclass
class SourceSpec:
    """Where frames come from and which of them to keep (see ``open_source``)."""

    path: str
    topic: str | None = None
    start_s: float | None = None
    stop_s: float | None = None
    every_n: int = 1
    every_seconds: float = 0.0
    every_metres: float = 0.0
    poses: str | None = None
    pose_topic: str | None = None
    period_s: float = 0.0
    #: Image folders: a CSV of per-image stamps (see io.sources.read_stamps_csv).
    stamps: str | None = None
    #: Decoded frames ``start_frame:stop_frame`` only (stop 0 = to the end); benchmarks.
    start_frame: int = 0
    stop_frame: int = 0
    #: Fewest frames a calibration on this source may use (not part of the cache key).
    calibration_min_frames: int = CALIBRATION_MIN_FRAMES

    def open_frames(self) -> FrameSource:
        """Open the source with its selection."""
        source = open_source(self.path, topic=self.topic, start_s=self.start_s,
                             stop_s=self.stop_s, every_n=self.every_n,
                             every_seconds=self.every_seconds, every_metres=self.every_metres,
                             poses=self.poses, pose_topic=self.pose_topic,
                             period_s=self.period_s, stamps=self.stamps)
        if self.start_frame or self.stop_frame:
            return FrameRange(source, self.start_frame, self.stop_frame)
        return source

    def key(self) -> str:
        """Stable identity of the selection (absolute path + options), for caches."""
        data = asdict(self)
        data['path'] = str(Path(self.path).resolve())
        del data['calibration_min_frames']
        if data['stamps'] is None:  # keys of caches written before the option stay valid
            del data['stamps']
        return json.dumps(data, sort_keys=True)

    def label(self) -> str:
        """Path plus the frame range, for logs and calibration records."""
        if not (self.start_frame or self.stop_frame):
            return self.path
        return f'{self.path} frames {self.start_frame}:{self.stop_frame or "end"}'

    def count_frames(self) -> tuple[int | None, str]:
        """Return (frames a pass yields before bad ones are skipped, or None if unknown; kind)."""
        source = self.open_frames()
        try:
            return len(source), source.kind
        except TypeError:  # stamp- or distance-based selection: known only once read
            return None, source.kind


class FrameRange:
    """Frames ``start:stop`` (by decoded index) of a source; otherwise the source itself."""

    def __init__(self, source: FrameSource, start: int, stop: int) -> None:
        """Wrap ``source``; ``stop`` 0 means to the end."""
        self.source, self.start, self.stop = source, int(start), int(stop)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.source, name)

    def __len__(self) -> int:
        total = len(self.source)
        return max(0, min(total, self.stop or total) - self.start)

    def __iter__(self) -> Iterator:
        for frame in self.source:
            if self.stop and frame.index >= self.stop:
                return
            if frame.index >= self.start:
                yield frame


def require_window(spec: SourceSpec, seq_len: int, what: str) -> None:
    """Fail before any backbone pass when ``spec`` cannot fill one window of ``seq_len``."""
    count, kind = spec.count_frames()
    if count is not None and count < seq_len:
        raise ConfigError(
            f'{what} {spec.path!r} ({kind}) has {count} frame(s) after selection, fewer than '
            f'one window of L={seq_len}; give a longer traverse, a looser selection or a '
            f'smaller --seq-len')


def _check_calibration_size(count: int, spec: SourceSpec) -> None:
    minimum = spec.calibration_min_frames
    if count < minimum:
        raise ConfigError(
            f'calibration on {spec.path!r} would use {count} image(s), fewer than the minimum '
            f'of {minimum}: neuron ranges from so few images do not describe a traverse; '
            f'calibrate on a longer traverse, or pass --min-calibration-frames {max(count, 1)} '
            f'to do it anyway')
    if count < CALIBRATION_FEW_FRAMES:
        logger.warning('calibrating on only %d image(s) of %s: neuron ranges are poorly '
                       'estimated below ~%d images (activations outside them are clipped into '
                       'the edge bins)', count, spec.path, CALIBRATION_FEW_FRAMES)


def batched_images(frames: Iterable, size: int) -> Iterator[list[np.ndarray]]:
    """Group frames' RGB images into lists of ``size``."""
    for batch in batched(frames, size):
        yield [frame.rgb for frame in batch]


def load_backbone(cfg: Config) -> Backbone:
    """Build the configured backbone."""
    return build_backbone(cfg.backbone)


def method_meta(backbone: Backbone, calibration: Calibration | None) -> dict:
    """Return what a method is built from: the calibration's meta, else the backbone's."""
    if calibration is not None:
        return calibration.meta()
    return {'backbone_id': backbone.backbone_id, 'layer_names': list(backbone.layer_names),
            'neurons_per_layer': list(backbone.neurons_per_layer), 'bins': None,
            'calibration_id': None}


def _digest(text: str, n: int = 16) -> str:
    return hashlib.sha256(text.encode()).hexdigest()[:n]


def calibration_for(cfg: Config, backbone: Backbone,
                    fallback: SourceSpec | Sequence[SourceSpec] | None,
                    cache_dir: str | Path | None = None, batch_size: int | None = None,
                    ) -> Calibration:
    """
    Load ``cfg.vdna.calibration``, or calibrate on ``fallback`` (domain calibration).

    A loaded calibration is checked against the backbone; its bin count wins over
    ``cfg.vdna.bins`` (a trained encoder is tied to its calibration). ``fallback`` may be
    several sources (training calibrates on all its traverses). With ``cache_dir`` a
    calibration made here is kept and reused, keyed by the sources, backbone, bins and range.
    """
    if cfg.vdna.calibration:
        calib = Calibration.load(cfg.vdna.calibration)
        calib.check_backbone(backbone)
        if calib.bins != cfg.vdna.bins:
            logger.info('calibration %s has %d bins; using them (config said %d)',
                        cfg.vdna.calibration, calib.bins, cfg.vdna.bins)
        return calib
    specs = [fallback] if isinstance(fallback, SourceSpec) else list(fallback or [])
    if not specs:
        raise ArtefactFormatError('no calibration given (vdna.calibration / --calibration) and '
                                  'no traverse to calibrate on')
    path = None
    if cache_dir:
        key = '|'.join([*(s.key() for s in specs), backbone.backbone_id, str(cfg.vdna.bins),
                        str(cfg.vdna.range_scale)])
        path = Path(cache_dir) / f'calibration-{Path(specs[0].path).name}-{_digest(key)}.pt'
        if path.is_file():
            calib = Calibration.load(path)
            calib.check_backbone(backbone)
            logger.info('reusing calibration %s', path)
            return calib
    size = batch_size or cfg.backbone.batch_size
    counts = [s.count_frames()[0] for s in specs]
    known = None if None in counts else sum(counts)
    if known is not None:  # before the backbone runs
        _check_calibration_size(known, specs[0])
    images = (batch for s in specs for batch in batched_images(s.open_frames(), size))
    what = ', '.join(s.label() for s in specs)
    calib = calibrate(backbone, images, cfg.vdna.bins, cfg.vdna.range_scale,
                      source=f'domain calibration on {what}')
    if known is None or calib.n_images != known:  # selection by time/distance, skipped frames
        _check_calibration_size(calib.n_images, specs[0])
    logger.info('calibrated %d neurons on %d images of %s', calib.n_neurons, calib.n_images,
                what)
    if path is not None:
        calib.save(path)
    return calib


def cache_folder(cache_dir: str | Path, spec: SourceSpec, encoder: FrameEncoder) -> Path:
    """Return the folder of the one cache key: source, calibration, local layer, needs."""
    meta = encoder.meta()
    key = f'{spec.key()}|{meta["calibration_id"]}|{encoder.local_layer}|{meta["needs"]}'
    return Path(cache_dir) / f'{Path(spec.path).name}-{_digest(key)}'


def _source_meta(source: Any, spec: SourceSpec, encoder: FrameEncoder) -> dict:
    if source.stats.skipped:
        logger.warning('%s', source.summary())
    return {**encoder.meta(), 'source': spec.label(), 'source_summary': source.summary(),
            'topic': source.topic}


def _poses(source: Any, spec: SourceSpec, stamps_ns: np.ndarray,
           names: list[str]) -> np.ndarray | None:
    if source.poses is None:
        return None
    positions = source.poses.positions(stamps_ns, names)
    _check_matched(positions, spec, source)
    return positions


def _total(source: Any) -> int | None:
    try:
        return len(source)
    except TypeError:
        return None


def _check_matched(positions: np.ndarray, spec: SourceSpec, source: FrameSource) -> None:
    """No frame with a pose is an error (never a silent NaN or constant track); some, a warning."""
    missing = int(np.count_nonzero(~np.isfinite(positions).all(axis=1)))
    if not missing:
        return
    how = 'file name' if source.poses.by_name else (
        f'stamp (nearest within {source.poses.max_gap_ns / 1e9:g} s)')
    if missing == len(positions):
        raise ConfigError(
            f'no frame of {spec.path!r} matches a pose of {source.poses.source!r} by {how}; '
            f'check that the poses belong to this traverse (and for image folders its period, '
            f'rate or stamps)')
    logger.warning('%d of %d frames of %s have no pose in %s (matched by %s)', missing,
                   len(positions), spec.path, source.poses.source, how)


def traverse_features(spec: SourceSpec, encoder: FrameEncoder, batch_size: int = 8,
                      cache_dir: str | Path | None = None,
                      progress: bool = True) -> TraverseFeatures:
    """
    Per-frame features of a source: a memory-mapped cache folder under ``cache_dir``.

    A folder that matches exactly (:func:`cache_folder`) is reused; otherwise the frames are
    encoded and appended to a new one batch by batch. Without ``cache_dir`` the features are
    kept in RAM (small traverses and tests only).
    """
    folder = cache_folder(cache_dir, spec, encoder) if cache_dir else None
    if folder is not None and folder.exists():
        try:
            feats = TraverseFeatures.load(folder)
            if encoder.calibration is not None:
                feats.check_calibration(encoder.calibration)
            logger.info('reusing feature cache %s', folder)
            return feats
        except ArtefactFormatError as err:
            logger.warning('rebuilding unreadable feature cache %s: %s', folder, err)
    source = spec.open_frames()
    batches = encode_frames(encoder, source, batch_size, spec.path, progress, _total(source))
    if folder is None:
        feats = TraverseFeatures.from_batches(batches, {'source': spec.label()})
        feats.meta = _source_meta(source, spec, encoder)
        feats.poses = _poses(source, spec, feats.stamps_ns, feats.names)
        return feats
    writer = FeatureWriter(folder)
    try:
        stamps, names = [], []
        for batch in batches:
            writer.append(batch)
            stamps.append(batch.stamps_ns)
            names.extend(batch.names)
        if not stamps:
            raise ConfigError(f'{spec.label()} yielded no decodable frames')
        stamps_ns = np.concatenate(stamps)
        writer.finish(_source_meta(source, spec, encoder),
                      _poses(source, spec, stamps_ns, names))
    finally:
        writer.abort()
    return TraverseFeatures.load(folder)


def windows_of(feats: TraverseFeatures, method: Method, seq_len: int,
               keep_thumbs: bool = False, spill_dir: Path | None = None) -> TraverseWindows:
    """Window descriptors of cached features, streamed through the same window as live."""
    needs = set(method.needs) | ({'thumbs'} if keep_thumbs else set())
    windows = describe_stream(feats.iter_batches(needs), method, seq_len, keep_thumbs,
                              expected_windows=max(1, len(feats) - seq_len + 1),
                              spill_dir=spill_dir)
    windows.poses, windows.meta = feats.poses, dict(feats.meta)
    return windows


def traverse_windows(spec: SourceSpec, encoder: FrameEncoder, method: Method, seq_len: int,
                     batch_size: int = 8, cache_dir: str | Path | None = None,
                     keep_thumbs: bool = False, progress: bool = True,
                     spill_dir: Path | None = None) -> TraverseWindows:
    """
    Window descriptors of a source, streamed: frames -> encoder -> window -> ``method``.

    Only the features ``encoder.needs`` are computed; memory holds L frames and the
    descriptors, never the traverse's counts. With ``cache_dir`` the per-frame features are
    cached on disk first (and reused by later calls with the same key). With ``spill_dir``
    the descriptors are kept in a file there, memory-mapped (map building).
    """
    if cache_dir:
        feats = traverse_features(spec, encoder, batch_size, cache_dir, progress)
        return windows_of(feats, method, seq_len, keep_thumbs, spill_dir)
    source = spec.open_frames()
    batches = encode_frames(encoder, source, batch_size, spec.path, progress, _total(source))
    total = _total(source)
    windows = describe_stream(batches, method, seq_len, keep_thumbs,
                              expected_windows=None if not total else max(1, total - seq_len + 1),
                              spill_dir=spill_dir)
    windows.meta = _source_meta(source, spec, encoder)
    windows.poses = _poses(source, spec, windows.stamps_ns, windows.names)
    return windows


@contextlib.contextmanager
def scratch_dir(cache_dir: str | Path | None) -> Iterator[Path]:
    """``cache_dir`` itself, or a temporary folder removed afterwards (whole-traverse data)."""
    if cache_dir:
        yield Path(cache_dir)
        return
    with tempfile.TemporaryDirectory(prefix='vdna-pr-frames-') as tmp:
        yield Path(tmp)


def describe_traverse(spec: SourceSpec, encoder: FrameEncoder, method: Method, seq_len: int,
                      batch_size: int, scratch: Path, cache_dir: str | Path | None = None,
                      keep_thumbs: bool = False, fit: bool = False,
                      spill: bool = False) -> TraverseWindows | TraverseFeatures:
    """
    Return what an evaluation or a map needs of one traverse for ``method``.

    A matcher gets the per-frame features cached on disk (it ranks whole traverses); a
    descriptor method its streamed windows. ``fit`` (the map traverse) first fits a method
    that needs the whole map (VLAD's k-means) on the cached features, then describes them.
    Whole-traverse data goes to ``cache_dir`` when given, else to ``scratch``; ``spill``
    keeps the window descriptors in a file in ``scratch`` too (memory-mapped: map building).
    """
    if not method.has_descriptor:
        return traverse_features(spec, encoder, batch_size, cache_dir or scratch)
    if fit and method.whole_traverse:
        feats = traverse_features(spec, encoder, batch_size, cache_dir or scratch)
        method.fit(feats)
        return windows_of(feats, method, seq_len, keep_thumbs, scratch if spill else None)
    return traverse_windows(spec, encoder, method, seq_len, batch_size, cache_dir, keep_thumbs,
                            spill_dir=scratch if spill else None)

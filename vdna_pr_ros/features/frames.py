"""
Per-frame features of a traverse: one backbone pass feeds every method and the trainer.

:class:`FrameEncoder` runs the backbone (and the binner) on a batch of frames and returns only
what a method needs (:data:`~vdna_pr_ros.methods.NEEDS`): per-neuron histogram counts (the
VDNA building block), per-neuron mean activations (global average pooling), the local features
of one layer (VLAD) and small RGB thumbnails (SeqSLAM, plots). :func:`encode_frames` turns a
frame source into a stream of :class:`FrameBatch` es; the streaming window
(:mod:`vdna_pr_ros.features.windows`) consumes it without ever holding a whole traverse.

Where a whole traverse is needed at once (exact EMD, VLAD's k-means, training, the benchmark's
shared pass), :class:`FeatureWriter` appends the batches to a cache folder as they come:
``meta.json`` plus one raw array file per feature, read back memory-mapped by
:meth:`TraverseFeatures.load`, so caches larger than RAM work. The folder is written under a
temporary name and renamed, so an interrupted write leaves no half cache.
"""

from __future__ import annotations

from dataclasses import dataclass, field
import json
import os
from pathlib import Path
import shutil
import tempfile
from typing import Callable, Iterable, Iterator, Sequence

import cv2
import numpy as np
import torch
from tqdm import tqdm

from vdna_pr_ros.artefacts import require_match
from vdna_pr_ros.backbones.base import Backbone
from vdna_pr_ros.errors import ArtefactFormatError, ConfigError, DatasetError
from vdna_pr_ros.vdna.calibration import Calibration, check_finite
from vdna_pr_ros.vdna.histogram import Binner

FEATURES_KIND = 'traverse-features'
FEATURES_VERSION = 2  # v2: raw arrays appended frame batch by frame batch
THUMB_SIZE = (80, 60)  # (width, height) of the stored RGB thumbnails
#: Per-frame arrays a cache may hold (any subset), besides the stamps.
FEATURE_ARRAYS = ('counts', 'pooled', 'local', 'thumbs')
ALL_NEEDS = frozenset(FEATURE_ARRAYS)
#: Features computed by the backbone (thumbnails are not).
BACKBONE_FEATURES = frozenset({'counts', 'pooled', 'local'})


@dataclass
class FrameBatch:
    """Consecutive frames' features; a feature the consumer did not ask for is None."""

    stamps_ns: np.ndarray                  # (b,) int64
    names: list[str]
    counts: torch.Tensor | None = None     # (b, N, B) uint8 / int16 histogram counts
    pooled: torch.Tensor | None = None     # (b, N) float32 mean activation per neuron
    local: torch.Tensor | None = None      # (b, C, P) float16 local features
    thumbs: np.ndarray | None = None       # (b, h, w, 3) uint8

    def __len__(self) -> int:
        """Return the number of frames."""
        return len(self.names)


@dataclass
class TraverseFeatures:
    """Ordered per-frame features of one traverse under one calibration."""

    counts: np.ndarray | None     # (F, N, B) uint8 / int16 histogram counts
    pooled: np.ndarray | None     # (F, N) float32 mean activation per neuron
    thumbs: np.ndarray | None     # (F, h, w, 3) uint8
    stamps_ns: np.ndarray         # (F,) int64
    names: list[str]
    meta: dict = field(default_factory=dict)  # calibration meta, source, topic, local layer
    local: np.ndarray | None = None  # (F, C, P) float16 local features of meta['local_layer']
    poses: np.ndarray | None = None  # (F, 3) float64 xyz, NaN when unknown

    def __len__(self) -> int:
        return int(len(self.stamps_ns))

    def check_calibration(self, calibration: Calibration, what: str = 'feature cache') -> None:
        """Fail when these features were binned under another calibration."""
        require_match(f'calibration of the {what}', calibration.calibration_id,
                      self.meta.get('calibration_id'),
                      'the cache was built with another calibration; rebuild it')

    def has(self, needs: Iterable[str]) -> bool:
        """Whether every feature in ``needs`` is present."""
        return all(getattr(self, name) is not None for name in needs)

    def require(self, needs: Iterable[str], what: str) -> None:
        """Fail with the missing feature names when ``what`` needs more than is here."""
        missing = sorted(n for n in needs if getattr(self, n) is None)
        if missing:
            raise ConfigError(f'{what} needs the per-frame {missing} of '
                              f'{self.meta.get("source", "the traverse")!r}, which were not '
                              'extracted; extract them with those needs')

    def subset(self, index: np.ndarray) -> 'TraverseFeatures':
        """Frames ``index`` (e.g. a train/val split), in that order."""
        index = np.asarray(index)
        take = lambda a: None if a is None else np.asarray(a[index])  # noqa: E731
        return TraverseFeatures(take(self.counts), take(self.pooled), take(self.thumbs),
                                np.asarray(self.stamps_ns[index]),
                                [self.names[i] for i in index], dict(self.meta),
                                take(self.local), take(self.poses))

    def frames(self, start: int, stop: int) -> 'TraverseFeatures':
        """Frames ``start:stop`` as a view (memory-mapped arrays stay memory-mapped)."""
        if not 0 <= start < stop <= len(self):
            raise DatasetError(f'frame range {start}:{stop} is outside the traverse of '
                               f'{len(self)} frames ({self.meta.get("source", "")})')
        sl = slice(start, stop)
        cut = lambda a: None if a is None else a[sl]  # noqa: E731
        return TraverseFeatures(cut(self.counts), cut(self.pooled), cut(self.thumbs),
                                self.stamps_ns[sl], self.names[sl], dict(self.meta),
                                cut(self.local), cut(self.poses))

    def iter_batches(self, needs: Iterable[str] = ALL_NEEDS,
                     size: int = 16) -> Iterator[FrameBatch]:
        """Yield the frames in order as :class:`FrameBatch` es holding ``needs`` only."""
        needs = set(needs)
        self.require(needs, 'this method')

        def tensor(name: str, sl: slice) -> torch.Tensor | None:
            # a copy: caches are read-only memory maps, torch wants writable arrays
            return torch.from_numpy(np.array(getattr(self, name)[sl])) if name in needs else None

        for start in range(0, len(self), size):
            sl = slice(start, start + size)
            yield FrameBatch(np.asarray(self.stamps_ns[sl]), self.names[sl],
                             tensor('counts', sl), tensor('pooled', sl), tensor('local', sl),
                             np.array(self.thumbs[sl]) if 'thumbs' in needs else None)

    @classmethod
    def from_batches(cls, batches: Iterable[FrameBatch], meta: dict) -> 'TraverseFeatures':
        """Concatenate batches in RAM (small traverses and tests; tools use a cache)."""
        parts = list(batches)
        if not parts:
            raise DatasetError(f'{meta.get("source") or "the source"} yielded no decodable '
                               'frames')
        joined = {name: (np.concatenate([np.asarray(getattr(b, name)) for b in parts])
                         if getattr(parts[0], name) is not None else None)
                  for name in FEATURE_ARRAYS}
        return cls(joined['counts'], joined['pooled'], joined['thumbs'],
                   np.concatenate([b.stamps_ns for b in parts]).astype(np.int64),
                   [n for b in parts for n in b.names], dict(meta), joined['local'])

    def save(self, folder: str | Path) -> None:
        """Write atomically as a cache folder (see :class:`FeatureWriter`)."""
        writer = FeatureWriter(folder)
        try:
            present = {n for n in FEATURE_ARRAYS if getattr(self, n) is not None}
            for batch in self.iter_batches(present, 256):
                writer.append(batch)
            writer.finish(self.meta, self.poses)
        finally:
            writer.abort()

    @classmethod
    def load(cls, folder: str | Path, mmap: bool = True) -> 'TraverseFeatures':
        """Read a folder written by :class:`FeatureWriter` (memory-mapped when ``mmap``)."""
        folder = Path(folder)
        try:
            meta = json.loads((folder / 'meta.json').read_text())
        except (OSError, ValueError) as err:
            raise ArtefactFormatError(f'{str(folder)!r} is not a feature cache: {err}') from err
        if meta.get('kind') != FEATURES_KIND or meta.get('format_version') != FEATURES_VERSION:
            raise ArtefactFormatError(
                f'{str(folder)!r}: expected {FEATURES_KIND} v{FEATURES_VERSION}, found '
                f'{meta.get("kind")!r} v{meta.get("format_version")!r}; rebuild the cache')
        arrays = {name: _read_array(folder / f'{name}.bin', spec, mmap)
                  for name, spec in meta.pop('arrays').items()}
        names = meta.pop('names')
        for key in ('kind', 'format_version'):
            meta.pop(key)
        get = arrays.get
        poses = None if get('poses') is None else np.asarray(arrays['poses'])
        return cls(get('counts'), get('pooled'), get('thumbs'), np.asarray(arrays['stamps_ns']),
                   names, meta, get('local'), poses)


def _read_array(path: Path, spec: dict, mmap: bool) -> np.ndarray:
    dtype, shape = np.dtype(spec['dtype']), tuple(spec['shape'])
    try:
        if shape[0] == 0:
            return np.zeros(shape, dtype)
        if mmap:
            return np.memmap(path, dtype=dtype, mode='r', shape=shape)
        return np.fromfile(path, dtype=dtype).reshape(shape)
    except (OSError, ValueError) as err:
        raise ArtefactFormatError(f'{str(path)!r}: cannot read a {dtype} array of shape '
                                  f'{shape} ({err}); rebuild the cache') from err


class FeatureWriter:
    """Append frame batches to a cache folder as they arrive; :meth:`finish` publishes it."""

    def __init__(self, folder: str | Path) -> None:
        """Start writing into a temporary folder beside ``folder``."""
        self.folder = Path(folder)
        self.folder.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = Path(tempfile.mkdtemp(prefix=f'.{self.folder.name}.', dir=self.folder.parent))
        self._files: dict[str, object] = {}
        self._layout: dict[str, dict] = {}
        self._names: list[str] = []

    def _write(self, name: str, value) -> None:
        arr = np.ascontiguousarray(value.numpy() if torch.is_tensor(value) else value)
        spec = self._layout.get(name)
        if spec is None:
            spec = self._layout[name] = {'dtype': arr.dtype.str, 'shape': [0, *arr.shape[1:]]}
            self._files[name] = open(self._tmp / f'{name}.bin', 'wb')
        if list(arr.shape[1:]) != spec['shape'][1:] or arr.dtype.str != spec['dtype']:
            raise DatasetError(f'frame feature {name!r} changed shape or type within the '
                               f'traverse: {arr.dtype}{arr.shape[1:]} after {spec}')
        self._files[name].write(arr.tobytes())
        spec['shape'][0] += arr.shape[0]

    def append(self, batch: FrameBatch) -> None:
        """Write one batch's present features (and stamps, names)."""
        for name in FEATURE_ARRAYS:
            value = getattr(batch, name)
            if value is not None:
                self._write(name, value)
        self._write('stamps_ns', np.asarray(batch.stamps_ns, np.int64))
        self._names.extend(batch.names)

    def finish(self, meta: dict, poses: np.ndarray | None = None) -> Path:
        """Close the arrays, write ``meta.json`` and rename into place atomically."""
        if poses is not None:
            self._write('poses', np.asarray(poses, np.float64))
        for f in self._files.values():
            f.close()
        doc = {**meta, 'kind': FEATURES_KIND, 'format_version': FEATURES_VERSION,
               'arrays': self._layout, 'names': self._names}
        (self._tmp / 'meta.json').write_text(json.dumps(doc))
        if self.folder.exists():
            shutil.rmtree(self.folder)
        os.replace(self._tmp, self.folder)
        return self.folder

    def abort(self) -> None:
        """Remove the temporary folder (no-op after :meth:`finish`)."""
        for f in self._files.values():
            f.close()
        if self._tmp.exists():
            shutil.rmtree(self._tmp)


def batched(frames: Iterable, size: int) -> Iterable[list]:
    """Group items into lists of ``size`` (the last one may be shorter)."""
    batch = []
    for frame in frames:
        batch.append(frame)
        if len(batch) == size:
            yield batch
            batch = []
    if batch:
        yield batch


class FrameEncoder:
    """Backbone + binner: RGB frames in, the per-frame features ``needs`` names out."""

    def __init__(self, backbone: Backbone, calibration: Calibration | None,
                 local_layer: str | None = None, needs: Iterable[str] = ALL_NEEDS) -> None:
        """Check the calibration (required when counts are needed) and the local layer."""
        self.needs = frozenset(needs) - ({'local'} if local_layer is None else set())
        if not self.needs <= ALL_NEEDS:
            raise ConfigError(f'unknown per-frame features {sorted(self.needs - ALL_NEEDS)}; '
                              f'expected some of {sorted(ALL_NEEDS)}')
        if calibration is not None:
            calibration.check_backbone(backbone)
        elif 'counts' in self.needs:
            raise ConfigError('histogram counts need a calibration; none was given')
        self.backbone = backbone
        self.calibration = calibration
        self.binner = Binner(calibration) if 'counts' in self.needs else None
        if local_layer is not None and local_layer not in backbone.layer_names:
            raise DatasetError(f'local-feature layer {local_layer!r} is not one of the '
                               f'backbone layers {list(backbone.layer_names)}')
        self.local_layer = local_layer

    @property
    def runs_backbone(self) -> bool:
        """Whether any needed feature comes from the backbone (SeqSLAM's thumbnails do not)."""
        return bool(self.needs & BACKBONE_FEATURES)

    def meta(self) -> dict:
        """Return what a cache of these features records (calibration, local layer)."""
        calib = self.calibration.meta() if self.calibration is not None else {
            'backbone_id': self.backbone.backbone_id, 'calibration_id': None}
        return {**calib, 'local_layer': self.local_layer, 'needs': sorted(self.needs)}

    def encode(self, images: Sequence[np.ndarray],
               lap: Callable[[str], None] = lambda stage: None,
               layers_out: list | None = None) -> dict:
        """
        Run the backbone once on a batch; return the needed backbone features by name.

        ``lap(stage)`` is called after ``'backbone'`` and after ``'binning'`` so that callers
        (the node) can time the stages; ``layers_out``, when given, receives the backbone's
        layers (the node's dense verification reads one of them).
        """
        if not self.runs_backbone:
            return {}
        layers = self.backbone.forward(images)
        if layers_out is not None:
            layers_out.extend(layers)
        lap('backbone')
        out = {}
        if self.binner is not None:
            out['counts'] = self.binner.bin_batch(layers)  # checks for NaN / inf itself
        else:
            check_finite(layers, self.backbone.layer_names)
        if 'pooled' in self.needs:
            out['pooled'] = torch.cat([a.mean(dim=2) for a in layers], dim=1)
        if 'local' in self.needs:
            out['local'] = layers[self.backbone.layer_names.index(self.local_layer)].half()
        lap('binning')
        return out


def thumbnail(rgb: np.ndarray) -> np.ndarray:
    """Return the small RGB copy of a frame kept for SeqSLAM and plots."""
    return cv2.resize(rgb, THUMB_SIZE, interpolation=cv2.INTER_AREA)


def encode_frames(encoder: FrameEncoder, frames: Iterable, batch_size: int = 8,
                  source: str = '', progress: bool = True,
                  total: int | None = None) -> Iterator[FrameBatch]:
    """Stream ordered frames (objects with ``rgb``, ``stamp_ns``, ``name``) as batches."""
    bar = tqdm(total=total, desc=f'features {Path(source).name or source}', unit='frame',
               disable=not progress, leave=False)
    try:
        for batch in batched(frames, batch_size):
            out = encoder.encode([f.rgb for f in batch])
            thumbs = (np.stack([thumbnail(f.rgb) for f in batch])
                      if 'thumbs' in encoder.needs else None)
            yield FrameBatch(np.asarray([int(f.stamp_ns) for f in batch], np.int64),
                             [str(f.name) for f in batch], out.get('counts'),
                             out.get('pooled'), out.get('local'), thumbs)
            bar.update(len(batch))
    finally:
        bar.close()


def extract_features(encoder: FrameEncoder, frames: Iterable, batch_size: int = 8,
                     source: str = '', progress: bool = True,
                     total: int | None = None) -> TraverseFeatures:
    """All features of a few frames in RAM (tests, small traverses; tools stream instead)."""
    meta = {**encoder.meta(), 'source': str(source)}
    return TraverseFeatures.from_batches(
        encode_frames(encoder, frames, batch_size, source, progress, total), meta)

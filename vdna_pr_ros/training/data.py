"""
Per-frame feature caches for training, from the one traverse service.

Calibration and caches go through :mod:`vdna_pr_ros.pipeline.traverse` (one key scheme: source
selection, calibration id, local layer, features kept), so a cache binned under another
calibration is never picked up by mistake, and a traverse cached by one tool serves the others.
The trainer reads the counts memory-mapped from the cache folder, never all in RAM.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Sequence

from vdna_pr_ros.backbones.base import Backbone
from vdna_pr_ros.config import Config, VdnaConfig
from vdna_pr_ros.errors import DatasetError
from vdna_pr_ros.features.frames import FrameEncoder, TraverseFeatures
from vdna_pr_ros.pipeline.traverse import calibration_for, SourceSpec, traverse_features
from vdna_pr_ros.vdna.calibration import Calibration

LOG = logging.getLogger(__name__)
#: What the trainer (and studies over its caches) read per frame.
TRAINING_NEEDS = frozenset({'counts', 'pooled', 'thumbs'})


def calibrate_on(backbone: Backbone, paths: Sequence[str | Path], bins: int,
                 range_scale: float = 1.2, every_n: int = 8, limit: int | None = None,
                 batch_size: int = 16) -> Calibration:
    """Calibrate on every ``every_n``-th frame of each source (the first ``limit`` kept)."""
    cfg = Config(vdna=VdnaConfig(bins=bins, range_scale=range_scale))
    specs = [SourceSpec(str(p), every_n=every_n, stop_frame=limit or 0) for p in paths]
    return calibration_for(cfg, backbone, specs, batch_size=batch_size)


def load_or_extract(backbone: Backbone, calibration: Calibration, source: str | Path,
                    cache_root: str | Path, batch_size: int = 16,
                    progress: bool = True) -> TraverseFeatures:
    """Load the cached features of ``source`` or run the backbone once and cache them."""
    encoder = FrameEncoder(backbone, calibration, needs=TRAINING_NEEDS)
    return traverse_features(SourceSpec(str(source)), encoder, batch_size, cache_root, progress)


def frame_range(feats: TraverseFeatures, start: int, stop: int) -> TraverseFeatures:
    """Frames ``start:stop`` as a view (memory-mapped arrays stay memory-mapped)."""
    return feats.frames(start, stop)


def split_at_name(feats: TraverseFeatures, last_train_name: str) -> tuple[TraverseFeatures,
                                                                          TraverseFeatures]:
    """Split a traverse into frames up to and including ``last_train_name``, and the rest."""
    try:
        cut = feats.names.index(last_train_name) + 1
    except ValueError:
        raise DatasetError(f'split frame {last_train_name!r} is not in '
                           f'{feats.meta.get("source", "the traverse")!r} (frames '
                           f'{feats.names[0]!r} .. {feats.names[-1]!r})') from None
    return frame_range(feats, 0, cut), frame_range(feats, cut, len(feats))

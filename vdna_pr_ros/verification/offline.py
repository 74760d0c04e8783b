"""
Local features for the offline tools: one pass over a source, frames chosen by index.

The frame indices are those of the tools' per-frame features (the same source selection
yields the same frames in the same order), so map entry ``j``'s newest frame and query window
``i``'s newest frame are found by index.
"""

from __future__ import annotations

import logging
from typing import Iterable

import numpy as np
from tqdm import tqdm

from vdna_pr_ros.maps.local_features import LocalFeatures
from vdna_pr_ros.verification.dense_describer import DenseDescriber
from vdna_pr_ros.verification.features import FeatureExtractor

logger = logging.getLogger(__name__)


def frames_features(frames: Iterable, extractor: FeatureExtractor, wanted: Iterable[int],
                    progress: bool = True,
                    dense: DenseDescriber | None = None) -> dict[int, LocalFeatures]:
    """
    Return ``{frame index: features}`` of the ``wanted`` frames of a frame iterable.

    With ``dense``, frames too small for local features carry their dense grid too (the
    backbone runs on those frames again: the tools do not keep per-frame activations).
    """
    wanted = {int(i) for i in wanted}
    last = max(wanted) if wanted else -1
    out: dict[int, LocalFeatures] = {}
    bar = tqdm(total=len(wanted), desc=f'{extractor.kind} features', disable=not progress,
               leave=False)
    for frame in frames:
        if frame.index in wanted:
            feats = extractor.extract(frame.rgb)
            if dense is not None:
                feats = dense.join(extractor, feats, frame.rgb)
            out[frame.index] = feats
            bar.update(1)
        if frame.index >= last:
            break
    bar.close()
    missing = len(wanted) - len(out)
    if missing:
        logger.warning('local features: %d wanted frame(s) were not read again', missing)
    return out


def attach_map_features(db, source_frames: Iterable, extractor: FeatureExtractor,
                        intrinsics: list[float] | None = None, progress: bool = True,
                        dense: DenseDescriber | None = None) -> int:
    """Extract the newest frame of every map entry and store it in ``db``; return the count."""
    newest = np.asarray(db.frame_indices[:, -1])
    feats = frames_features(source_frames, extractor, newest[newest >= 0], progress, dense)
    info = extractor.describe()
    if intrinsics:
        info['intrinsics'] = [float(v) for v in intrinsics]
    db.attach_local_features(info, {j: feats[int(i)] for j, i in enumerate(newest)
                                    if int(i) in feats})
    return sum(int(i) in feats for i in newest)

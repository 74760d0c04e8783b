"""Per-frame feature caches written as frames arrive, read back memory-mapped."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from vdna_pr_ros.errors import ArtefactFormatError, ConfigError, DatasetError
from vdna_pr_ros.features.frames import FeatureWriter, FrameBatch, TraverseFeatures


def _batch(start: int, n: int, bins: int = 6) -> FrameBatch:
    rng = np.random.default_rng(start)
    return FrameBatch(np.arange(start, start + n, dtype=np.int64) * 10,
                      [f'f{i}' for i in range(start, start + n)],
                      counts=torch.from_numpy(rng.integers(0, 9, (n, 5, bins), dtype=np.uint8)),
                      pooled=torch.from_numpy(rng.normal(size=(n, 5)).astype(np.float32)))


def test_cache_written_batch_by_batch_reads_back_memory_mapped(tmp_path):
    batches = [_batch(0, 4), _batch(4, 3)]
    writer = FeatureWriter(tmp_path / 'cache')
    for b in batches:
        writer.append(b)
    writer.finish({'source': 'synthetic', 'calibration_id': 'c'}, np.zeros((7, 3)))
    feats = TraverseFeatures.load(tmp_path / 'cache')
    assert isinstance(feats.counts, np.memmap) and feats.thumbs is None and feats.local is None
    assert np.array_equal(feats.counts, np.concatenate([b.counts.numpy() for b in batches]))
    assert feats.names == [f'f{i}' for i in range(7)] and feats.stamps_ns[-1] == 60
    assert feats.poses.shape == (7, 3) and feats.meta['source'] == 'synthetic'
    again = list(feats.iter_batches({'counts'}, size=5))
    assert [len(b) for b in again] == [5, 2] and again[0].pooled is None
    assert torch.equal(again[1].counts, batches[1].counts[1:])
    with pytest.raises(ConfigError, match=r"needs the per-frame \['thumbs'\]"):
        next(feats.iter_batches({'thumbs'}))
    view = feats.frames(2, 6)
    assert len(view) == 4 and isinstance(view.counts, np.memmap)
    with pytest.raises(DatasetError, match='frame range 3:9 is outside the traverse of 7'):
        feats.frames(3, 9)


def test_interrupted_write_leaves_no_cache(tmp_path):
    writer = FeatureWriter(tmp_path / 'cache')
    writer.append(_batch(0, 2))
    with pytest.raises(DatasetError, match="frame feature 'counts' changed shape"):
        writer.append(_batch(2, 2, bins=7))
    writer.abort()
    assert list(tmp_path.iterdir()) == []


def test_foreign_or_old_cache_is_refused(tmp_path):
    writer = FeatureWriter(tmp_path / 'cache')
    writer.append(_batch(0, 2))
    writer.finish({})
    meta = json.loads((tmp_path / 'cache' / 'meta.json').read_text())
    (tmp_path / 'cache' / 'meta.json').write_text(json.dumps({**meta, 'format_version': 1}))
    with pytest.raises(ArtefactFormatError, match='expected traverse-features v2, found'):
        TraverseFeatures.load(tmp_path / 'cache')
    with pytest.raises(ArtefactFormatError, match='is not a feature cache'):
        TraverseFeatures.load(tmp_path / 'nothing')

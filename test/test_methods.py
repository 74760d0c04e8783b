"""The method registry, declared needs, and streamed descriptors equal to whole-traverse ones."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from vdna_pr_ros import methods
from vdna_pr_ros.backbones import build_backbone
from vdna_pr_ros.cli import eval as eval_cli
from vdna_pr_ros.cli import map as map_cli
from vdna_pr_ros.config import DescriptorConfig
from vdna_pr_ros.errors import ConfigError
from vdna_pr_ros.features.frames import extract_features, FrameEncoder
from vdna_pr_ros.features.windows import describe_stream, iter_windows, WindowBatch
from vdna_pr_ros.maps.map_db import MapDatabase
from vdna_pr_ros.methods import build_method, method_class, METHODS, NEEDS
from vdna_pr_ros.vdna.calibration import calibrate
from vdna_pr_ros.vdna.histogram import Binner

TINY = ['--backbone', 'tiny-random', '--bins', '16', '--batch-size', '4']


def _images(folder: Path, n: int, seed: int) -> Path:
    """Write a drive past n distinct places (gradients plus noise) as PNG files."""
    rng = np.random.default_rng(seed)
    folder.mkdir()
    for i in range(n):
        ramp = np.linspace(0, 255, 64)[None, :, None] * np.array([1.0, 0.5, 0.2]) * (i % 7) / 7
        img = np.clip(ramp + rng.normal(0, 20, (48, 64, 3)), 0, 255).astype(np.uint8)
        cv2.imwrite(str(folder / f'frame{i:03d}.png'), img)
    return folder


@pytest.fixture
def bin_calls(monkeypatch) -> list:
    """Record every histogram binning call (the real binning still runs)."""
    calls = []
    real = Binner.bin_batch

    def spy(self, layers, check=True):
        calls.append(len(layers[0]))
        return real(self, layers, check)
    monkeypatch.setattr(Binner, 'bin_batch', spy)
    return calls


def test_registry_lists_every_method_and_names_unknown_ones():
    assert set(METHODS) == {'vdna-quantile', 'vdna-emd', 'gap', 'vdna-pr', 'vdna-pr-w',
                            'seqvlad-calib', 'seqvlad-frozen', 'seqslam'}
    for name in METHODS:
        cls = method_class(name)
        assert cls.name == name and cls.needs and cls.needs <= NEEDS
        assert cls.whole_traverse <= cls.needs
    assert method_class('gap').needs == {'pooled'}
    assert method_class('seqslam').needs == {'thumbs'}
    with pytest.raises(ConfigError, match=r"unknown method 'nope'; choose one of \['gap'"):
        method_class('nope')


def test_unloadable_method_is_an_error_naming_it(monkeypatch):
    monkeypatch.setitem(METHODS, 'broken', methods._lazy('vdna_pr_ros.no_such_module', 'X'))
    with pytest.raises(ConfigError, match="method 'broken' cannot be loaded: No module named"):
        build_method(DescriptorConfig(method='broken'), {})


@pytest.mark.parametrize('method', ['gap', 'seqslam'])
def test_gap_and_seqslam_evaluations_never_bin(tmp_path, bin_calls, method):
    right = _images(tmp_path / 'right', 10, 0)
    left = _images(tmp_path / 'left', 10, 1)
    out = tmp_path / 'r.json'
    assert eval_cli.main(TINY + ['--map-source', str(right), '--query-source', str(left),
                                 '--method', method, '--seq-len', '3', '--tolerance-frames',
                                 '1', '--json', str(out)]) == 0
    assert bin_calls == []
    results = json.loads(out.read_text())
    assert results['counts']['queries'] == 8 and results['descriptor']['calibration'] is None


def test_quantile_evaluation_bins_every_frame_once_per_pass(tmp_path, bin_calls):
    right = _images(tmp_path / 'right', 10, 0)
    left = _images(tmp_path / 'left', 10, 1)
    assert eval_cli.main(TINY + ['--map-source', str(right), '--query-source', str(left),
                                 '--seq-len', '3', '--tolerance-frames', '1']) == 0
    assert sum(bin_calls) == 20


def _features(n: int = 13):
    backbone = build_backbone('tiny-random')
    rng = np.random.default_rng(5)
    frames = [rng.integers(0, 255, (40, 56, 3), dtype=np.uint8) for _ in range(n)]
    calib = calibrate(backbone, [frames], 12)
    records = [type('F', (), {'rgb': f, 'stamp_ns': i, 'name': str(i)}) for i, f in
               enumerate(frames)]
    return extract_features(FrameEncoder(backbone, calib), records, 4, progress=False), calib


@pytest.mark.parametrize('name', ['vdna-quantile', 'gap', 'seqslam'])
def test_streamed_descriptors_equal_whole_traverse_windows(name):
    feats, calib = _features()
    method = build_method(DescriptorConfig(method=name), calib.meta())
    streamed = describe_stream(feats.iter_batches(method.needs, size=3), method, 4, chunk=2)
    whole = torch.cat([method.describe_windows(b) for b in iter_windows(feats, 4)]).numpy()
    assert np.array_equal(streamed.descriptors, whole.reshape(len(whole), -1))
    assert streamed.window_ids.tolist() == list(range(3, 13))
    assert streamed.window_frames[0].tolist() == [0, 1, 2, 3]


def test_window_batch_holds_only_what_the_method_reads():
    feats, calib = _features(6)
    gap = build_method(DescriptorConfig(method='gap'), calib.meta())
    seen = []
    real = gap.describe_windows

    def spy(batch: WindowBatch):
        seen.append(batch)
        return real(batch)
    gap.describe_windows = spy
    describe_stream(feats.iter_batches(gap.needs), gap, 3)
    assert seen and all(b.counts is None and b.thumbs is None and b.pooled is not None
                        for b in seen)


def test_map_of_a_matcher_is_refused(tmp_path, capsys):
    right = _images(tmp_path / 'right', 6, 0)
    assert map_cli.main(TINY + ['--map-source', str(right), '--method', 'seqslam', '--out',
                                str(tmp_path / 'm.pt')]) == 1
    assert "method 'seqslam' is a matcher without descriptors" in capsys.readouterr().err


def test_map_built_by_streaming_matches_evaluation_descriptors(tmp_path):
    right = _images(tmp_path / 'right', 9, 0)
    out = tmp_path / 'm.pt'
    assert map_cli.main(TINY + ['--map-source', str(right), '--seq-len', '3', '--out',
                                str(out)]) == 0
    db = MapDatabase.load(out)
    assert len(db) == 7 and db.frame_indices[:, -1].tolist() == list(range(2, 9))
    assert db.frame_names[0].tolist() == ['frame000.png', 'frame001.png', 'frame002.png']


def test_seqvlad_training_reads_a_frame_range_through_the_traverse_service(tmp_path):
    from vdna_pr_ros.baselines.seqvlad_train import extract_local
    from vdna_pr_ros.pipeline.traverse import SourceSpec
    folder = _images(tmp_path / 'route', 7, 0)
    backbone = build_backbone('tiny-random')
    layer = backbone.layer_names[0]
    local = extract_local(backbone, SourceSpec(str(folder), start_frame=2, stop_frame=6),
                          layer, 3)
    assert local.shape[:2] == (4, backbone.neurons_per_layer[0]) and local.dtype == np.float16

"""The offline tools end to end on real images and bags: calibrate, vdna, map, eval."""

from __future__ import annotations

import json
from pathlib import Path

from conftest import copy_walk, require_shared
import numpy as np
import pytest
import torch

from vdna_pr_ros.cli import calibrate as calibrate_cli
from vdna_pr_ros.cli import eval as eval_cli
from vdna_pr_ros.cli import map as map_cli
from vdna_pr_ros.cli import vdna as vdna_cli
from vdna_pr_ros.cli.common import config_from_args
from vdna_pr_ros.config import DescriptorConfig
from vdna_pr_ros.errors import ConfigError, IncompatibleArtefactError
from vdna_pr_ros.features.frames import FrameEncoder, TraverseFeatures
from vdna_pr_ros.maps.build import compat_subset, map_calibration
from vdna_pr_ros.maps.map_db import MapDatabase
from vdna_pr_ros.methods import build_method
from vdna_pr_ros.pipeline.traverse import (
    calibration_for, load_backbone, SourceSpec, traverse_features)
from vdna_pr_ros.vdna.calibration import Calibration
from vdna_pr_ros.vdna.store import VdnaSet

TINY = ['--backbone', 'tiny-random', '--bins', '16', '--batch-size', '4']


def _walk(tmp_path: Path, walk: str, n: int = 24) -> Path:
    return copy_walk(tmp_path, walk, range(n))


def test_calibrate_and_vdna_cli(tmp_path, capsys):
    walk = _walk(tmp_path, 'day_left', 12)
    calib_path = tmp_path / 'calib.pt'
    assert calibrate_cli.main(TINY + ['--images-source', str(walk), '--out',
                                      str(calib_path)]) == 0
    calib = Calibration.load(calib_path)
    assert calib.n_images == 12 and calib.bins == 16
    out = tmp_path / 'vdna.pt'
    assert vdna_cli.main(TINY + ['--images-source', str(walk), '--calibration',
                                 str(calib_path), '--seq-len', '5', '--out', str(out)]) == 0
    printed = capsys.readouterr().out
    assert '12 frames -> 8 windows of L=5' in printed
    vdnas = VdnaSet.load(out)
    vdnas.check_calibration(calib)
    hist = vdnas.histograms()
    assert hist.shape == (8, calib.n_neurons, 16)
    assert torch.allclose(hist.sum(-1), torch.ones(8, calib.n_neurons))


def test_bad_inputs_print_errors(tmp_path, capsys):
    assert calibrate_cli.main(TINY + ['--images-source', str(tmp_path / 'nope'),
                                      '--out', str(tmp_path / 'c.pt')]) == 1
    assert 'does not exist' in capsys.readouterr().err
    empty = tmp_path / 'empty'
    empty.mkdir()
    (empty / 'broken.jpg').write_bytes(b'\xff\xd8 not a jpeg')
    assert calibrate_cli.main(TINY + ['--images-source', str(empty),
                                      '--out', str(tmp_path / 'c.pt')]) == 1
    assert 'would use 1 image(s), fewer than the minimum' in capsys.readouterr().err
    assert calibrate_cli.main(TINY + ['--images-source', str(empty), '--min-calibration-frames',
                                      '1', '--out', str(tmp_path / 'c.pt')]) == 1
    assert 'no images' in capsys.readouterr().err
    walk = _walk(tmp_path, 'day_right', 6)
    assert eval_cli.main(TINY + ['--map-source', str(walk), '--query-source', str(walk),
                                 '--method', 'nope', '--tolerance-frames', '1']) == 1
    assert "unknown method 'nope'; choose one of" in capsys.readouterr().err


def test_corrupt_frames_are_skipped_and_counted(tmp_path):
    walk = _walk(tmp_path, 'day_left', 8)
    (walk / 'Image003.jpg').write_bytes(b'')
    (walk / 'Image005.jpg').write_bytes(b'\xff\xd8\xff garbage')
    cfg = config_from_args(eval_cli.parser().parse_args(TINY))
    backbone = load_backbone(cfg)
    spec = SourceSpec(str(walk))
    calib = calibration_for(cfg, backbone, spec)
    feats = traverse_features(spec, FrameEncoder(backbone, calib), progress=False)
    assert len(feats) == 6
    assert 'skipped 2' in feats.meta['source_summary']


def test_feature_cache_is_reused_and_checked(tmp_path):
    walk = _walk(tmp_path, 'day_left', 6)
    cfg = config_from_args(eval_cli.parser().parse_args(TINY))
    backbone = load_backbone(cfg)
    spec = SourceSpec(str(walk))
    calib = calibration_for(cfg, backbone, spec)
    enc = FrameEncoder(backbone, calib)
    first = traverse_features(spec, enc, cache_dir=str(tmp_path / 'cache'), progress=False)
    (folder,) = (tmp_path / 'cache').iterdir()
    again = TraverseFeatures.load(folder)
    assert np.array_equal(np.asarray(again.counts), first.counts)
    other = calib.with_bins(8)
    with pytest.raises(IncompatibleArtefactError, match='calibration of the feature cache'):
        again.check_calibration(other)


def test_map_from_bag_then_eval_against_it(tmp_path, capsys):
    bags = require_shared('data', 'bags')
    map_path = tmp_path / 'map.pt'
    assert map_cli.main(TINY + ['--map-source', str(bags / 'gardens_point_day_right'),
                                '--map-stop', '9.75', '--out', str(map_path)]) == 0
    db = MapDatabase.load(map_path)
    assert len(db) == 40 - 4 and db.seq_len == 5
    assert db.stamps_ns[0, 0] == 1_600_000_000 * 10**9
    assert np.all(np.diff(db.stamps_ns, axis=1) == 250_000_000)
    calib = map_calibration(db)
    assert 'domain calibration' in db.notes
    with pytest.raises(IncompatibleArtefactError, match='method'):
        db.check_compatible({**compat_subset(db.descriptor_config), 'method': 'gap'})
    out = tmp_path / 'r.json'
    assert eval_cli.main(['--map', str(map_path), '--query-source',
                          str(bags / 'gardens_point_day_left'), '--query-stop', '9.75',
                          '--tolerance-frames', '2', '--json', str(out)]) == 0
    results = json.loads(out.read_text())
    assert results['counts']['queries'] == 36 and results['counts']['map_entries'] == 36
    assert 'Recall@1' in capsys.readouterr().out
    assert calib.n_neurons == 56


def test_eval_map_and_query_lengths_and_plots(tmp_path):
    left, right = _walk(tmp_path, 'day_left'), _walk(tmp_path, 'day_right')
    out = tmp_path / 'r.json'
    plots = tmp_path / 'plots'
    assert eval_cli.main(TINY + ['--map-source', str(right), '--query-source', str(left),
                                 '--method', 'gap', '--map-seq-len', '1', '--query-seq-len',
                                 '5', '--tolerance-frames', '2', '--json', str(out),
                                 '--plots', str(plots)]) == 0
    results = json.loads(out.read_text())
    assert results['counts']['map_entries'] == 24 and results['counts']['queries'] == 20
    assert results['descriptor']['map_seq_len'] == 1
    for name in ('recall_at_n.png', 'pr_curve.png', 'matches.png'):
        assert (plots / name).read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'


def test_quantile_vdna_on_real_mobilenet_subset(tmp_path, mobilenet_path):
    """The real pretrained backbone localises Gardens Point far above chance (1 / 40)."""
    left, right = _walk(tmp_path, 'day_left', 40), _walk(tmp_path, 'day_right', 40)
    out = tmp_path / 'r.json'
    assert eval_cli.main(['--backbone', f'onnx:{mobilenet_path}', '--bins', '100',
                          '--map-source', str(right), '--query-source', str(left),
                          '--method', 'vdna-quantile', '--seq-len', '5',
                          '--tolerance-frames', '2', '--json', str(out)]) == 0
    r1 = json.loads(out.read_text())['recall']['all_queries']['1']
    print(f'R@1 {r1:.3f} on 36 windows')
    # measured 1.0 (36 of 36 windows); the floor leaves one window: 35 / 36 = 0.972
    assert r1 >= 35 / 36


def test_selection_applies_to_methods():
    meta = {'layer_names': ['a', 'b'], 'neurons_per_layer': [3, 2], 'calibration_id': 'x',
            'backbone_id': 'y', 'bins': 4}
    method = build_method(DescriptorConfig(method='vdna-quantile', selection='2'), meta)
    assert method.neurons.tolist() == [3, 4]
    with pytest.raises(ConfigError, match='out of range'):
        build_method(DescriptorConfig(method='vdna-quantile', selection='3'), meta)

"""The node's incremental vdna-quantile window gives the reference path's descriptors exactly."""

from __future__ import annotations

import dataclasses
import logging

from conftest import require_shared
from node_support import route
import numpy as np
import pytest
import torch

from vdna_pr_ros.backbones import build_backbone
from vdna_pr_ros.cli import map as map_cli
from vdna_pr_ros.config import Config, DescriptorConfig
from vdna_pr_ros.errors import ActivationError
from vdna_pr_ros.features.frames import FrameEncoder
from vdna_pr_ros.methods import build_method
from vdna_pr_ros.pipeline.incremental import IncrementalDescriber, make_describer
from vdna_pr_ros.pipeline.live import LivePipeline
from vdna_pr_ros.pipeline.streaming import StreamingDescriber
from vdna_pr_ros.ros import messages
from vdna_pr_ros.ros.replay import read_bag_images
from vdna_pr_ros.vdna.calibration import calibrate
from vdna_pr_ros.vdna.histogram import Binner
from vdna_pr_ros.vdna.incremental import IncrementalQuantiles, IndexBinner
from vdna_pr_ros.vdna.quantiles import quantile_codes_from_counts

SEQ = 4


@pytest.fixture(scope='module')
def encoder():
    backbone = build_backbone('tiny-random')
    calib = calibrate(backbone, [route(6, seed=1)], bins=37, source='test')
    return FrameEncoder(backbone, calib, needs={'counts'})


def _pair(encoder, seq_len=SEQ, max_gap_ns=0, **cfg):
    method = build_method(DescriptorConfig(method='vdna-quantile', **cfg),
                          encoder.calibration.meta())
    return (StreamingDescriber(encoder, method, seq_len, max_gap_ns),
            make_describer(encoder, method, seq_len, max_gap_ns))


@pytest.mark.parametrize('seq_len, selection', [(SEQ, 'all'), (1, 'all'), (300, 'all'),
                                                (SEQ, '1')])
def test_bit_identical_through_gaps_and_backwards_stamps(encoder, seq_len, selection):
    # L = 300 makes the window sums too big for int16: the int32 path is checked as well
    reference, fast = _pair(encoder, seq_len, max_gap_ns=1000, selection=selection)
    assert isinstance(fast, IncrementalDescriber)
    frames = route(14 + seq_len) if seq_len < 100 else route(8) * 40
    stamps = [100 * i for i in range(len(frames))]
    stamps[9:] = [s + 5000 for s in stamps[9:]]  # a gap restarts the window
    stamps[12:] = [s - 9000 for s in stamps[12:]]  # stamps going backwards restart it too
    described = 0
    for rgb, stamp in zip(frames, stamps):
        ref, ref_reason = reference.push(rgb, stamp)
        mine, reason = fast.push(rgb, stamp)
        assert reason == ref_reason
        assert (ref is None) == (mine is None)
        if ref is not None:
            assert torch.equal(ref, mine)  # bit-identical, not merely close
            described += 1
        assert fast.window.stamps() == reference.window.stamps()
    assert described > 0
    assert fast.window.resets == reference.window.resets == {'backwards': 1, 'gap': 1}


def test_reset_and_nan_frames(encoder):
    reference, fast = _pair(encoder)
    frames = route(12)
    for i, rgb in enumerate(frames[:6]):
        reference.push(rgb, i)
        fast.push(rgb, i)
    reference.reset()
    fast.reset()
    assert len(fast.window) == 0

    class Broken:  # the real backbone, with one NaN activation
        def __getattr__(self, name):
            return getattr(encoder.backbone, name)

        def forward(self, images):
            layers = encoder.backbone.forward(images)
            layers[0][0, 0, 0] = float('nan')
            return layers

    good = fast.encoder
    fast.encoder = FrameEncoder(Broken(), encoder.calibration, needs={'counts'})
    with pytest.raises(ActivationError, match='NaN'):
        fast.push(frames[6], 6)
    fast.encoder = good
    assert len(fast.window) == 0  # the bad frame never entered the window
    for i, rgb in enumerate(frames[6:], 7):
        ref, _ = reference.push(rgb, i)
        mine, _ = fast.push(rgb, i)
        assert (ref is None) == (mine is None)
        if ref is not None:
            assert torch.equal(ref, mine)


def test_other_methods_keep_the_reference_window(encoder, caplog):
    method = build_method(DescriptorConfig(method='gap'), encoder.calibration.meta())
    with caplog.at_level(logging.INFO):
        describer = make_describer(encoder, method, SEQ)
    assert type(describer) is StreamingDescriber
    assert 'no incremental path' in caplog.text
    quantile = build_method(DescriptorConfig(method='vdna-quantile'),
                            encoder.calibration.meta())
    assert type(make_describer(encoder, quantile, SEQ, incremental=False)) is StreamingDescriber


@pytest.fixture(scope='module')
def gardens_point(tmp_path_factory):
    """Build the day_right map (real MobileNetV2) and decode the day_left frames, once."""
    model = require_shared('models', 'mobilenet_v2_1.0_224.onnx')
    right = require_shared('data', 'bags', 'gardens_point_day_right')
    left = require_shared('data', 'bags', 'gardens_point_day_left')
    map_path = tmp_path_factory.mktemp('incremental') / 'map.pt'
    assert map_cli.main(['--map-source', str(right), '--backbone', f'onnx:{model}',
                         '--seq-len', '5', '--local-features', 'none',
                         '--out', str(map_path)]) == 0
    bag = read_bag_images(left)
    frames = [messages.image_to_rgb(m, f'{left} #{i}', 10**8)
              for i, m in enumerate(bag.messages)]
    return map_path, frames, bag.stamps_ns


def _candidates(map_path, frames, stamps, incremental):
    cfg = Config()
    cfg = dataclasses.replace(
        cfg, node=dataclasses.replace(cfg.node, map_path=str(map_path), top_k=5,
                                      incremental_window=incremental),
        verify=dataclasses.replace(cfg.verify, enabled=False))
    pipeline = LivePipeline(cfg)
    assert isinstance(pipeline.describer, IncrementalDescriber) == incremental
    out = []
    for rgb, stamp in zip(frames, stamps):
        result = pipeline.process(rgb, stamp)
        if result is not None:
            out.append(result)
    return out


def test_same_candidates_as_the_reference_path_on_the_shared_bags(gardens_point):
    map_path, frames, stamps = gardens_point
    fast = _candidates(map_path, frames, stamps, True)
    reference = _candidates(map_path, frames, stamps, False)
    assert len(fast) == len(reference) == len(frames) - 4
    for mine, ref in zip(fast, reference):
        assert [c['entry'] for c in mine.candidates] == [c['entry'] for c in ref.candidates]
        for key in ('distance', 'sequence_score'):
            values = [[np.nan if c[key] is None else c[key] for c in r.candidates]
                      for r in (mine, ref)]
            np.testing.assert_allclose(*values, rtol=1e-6, equal_nan=True)
        assert mine.accepted == ref.accepted
    # and the shared bags are not trivial for it: most windows find a candidate
    assert sum(bool(r.candidates) for r in fast) > 0.9 * len(fast)


@pytest.mark.parametrize('name, memory', [('standardise', 0), ('center', 0),
                                          ('standardise', 3)])
def test_compiled_query_normalisation_is_bit_identical(monkeypatch, name, memory):
    from vdna_pr_ros.maps.domain_stats import DomainStats
    from vdna_pr_ros.matching import normalisation
    from vdna_pr_ros.matching.normalisation import QueryNormaliser
    rng = np.random.default_rng(3)
    prior = DomainStats.from_descriptors(rng.normal(size=(30, 50)).astype(np.float32), name)
    queries = (rng.normal(size=(12, 50)) * 2 + 1).astype(np.float32)
    compiled = QueryNormaliser(prior, warmup=4, memory=memory)
    fast = [compiled(q) for q in queries]
    monkeypatch.setattr(normalisation.kernels, 'normalise_step', None)
    numpy_path = QueryNormaliser(prior, warmup=4, memory=memory)
    for q, mine in zip(queries, fast):
        ref = numpy_path(q)
        assert ref.dtype == mine.dtype == np.float32 and ref.shape == mine.shape == (1, 50)
        assert np.array_equal(ref, mine)
    assert np.array_equal(compiled.running.mean, numpy_path.running.mean)


def test_sparse_frames_count_every_activation_once(encoder):
    # ReLU-like activations: half of them exactly 0, so the hot bins carry much of the mass
    calib = encoder.calibration
    rng = np.random.default_rng(5)
    frames = [[torch.relu(torch.from_numpy(rng.standard_normal((1, n, 7 + 3 * i))
                                           .astype(np.float32)))
               for i, n in enumerate(calib.neurons_per_layer)] for _ in range(6)]
    binner, dense = IndexBinner(calib), Binner(calib)
    state = IncrementalQuantiles(calib, 3, 4)
    for t, layers in enumerate(frames):
        sparse = binner.bin_frame(layers)
        counts = dense.bin_batch(layers)[0].numpy().astype(np.int64)
        rows = np.repeat(np.arange(calib.n_neurons), np.diff(sparse.offsets))
        rebuilt = np.zeros_like(counts)
        np.add.at(rebuilt, (rows, sparse.indices), 1)
        rebuilt[np.arange(calib.n_neurons), sparse.hot] += sparse.hot_counts
        np.testing.assert_array_equal(rebuilt, counts)
        assert sparse.hot_counts.sum() > 0.4 * counts.sum()
        state.push(sparse)
        if t >= 2:
            window = sum(torch.from_numpy(dense.bin_batch(f)[0].numpy().astype(np.int64))
                         for f in frames[t - 2:t + 1])
            assert torch.equal(state.codes(), quantile_codes_from_counts(window[None], 4)[0])

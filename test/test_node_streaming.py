"""The streaming window state gives the same descriptors as the offline window path."""

from __future__ import annotations

import threading
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from vdna_pr_ros.backbones import build_backbone
from vdna_pr_ros.config import DescriptorConfig
from vdna_pr_ros.errors import ActivationError
from vdna_pr_ros.features.frames import extract_features, FrameEncoder
from vdna_pr_ros.features.windows import StreamingWindow
from vdna_pr_ros.methods import build_method
from vdna_pr_ros.pipeline.streaming import (
    encode_frame, LatestSlot, StageTimer, StreamingDescriber)
from vdna_pr_ros.vdna.calibration import calibrate

SEQ = 4


def _route(n, seed=0):
    """Smoothly changing frames, like a camera moving along a route."""
    rng = np.random.default_rng(seed)
    base = rng.integers(0, 256, (48, 48 + 4 * n, 3), dtype=np.uint8)
    return [np.ascontiguousarray(base[:, 4 * i:4 * i + 64]) for i in range(n)]


@pytest.fixture(scope='module')
def encoder():
    backbone = build_backbone('tiny-random')
    calib = calibrate(backbone, [_route(6, seed=1)], bins=24, source='test')
    return FrameEncoder(backbone, calib)


@pytest.mark.parametrize('method_name', ['vdna-quantile', 'gap'])
def test_streaming_equals_offline_windows(encoder, method_name):
    frames = _route(12)
    method = build_method(DescriptorConfig(method=method_name), encoder.calibration.meta())
    feats = extract_features(encoder, [SimpleNamespace(rgb=f, stamp_ns=i, name=str(i))
                                       for i, f in enumerate(frames)], progress=False)
    offline = method.window_descriptors(feats, SEQ)
    describer = StreamingDescriber(encoder, method, SEQ)
    live = [describer.push(f, i * 100)[0] for i, f in enumerate(frames)]
    assert all(d is None for d in live[:SEQ - 1])
    live = torch.stack(live[SEQ - 1:]).numpy()
    assert live.shape == offline.shape
    np.testing.assert_allclose(live, offline, rtol=0, atol=1e-6)


def test_encode_frame_equals_frame_encoder(encoder):
    rgb = _route(1)[0]
    timer = StageTimer()
    staged = encode_frame(encoder, rgb, timer.lap)
    whole = encoder.encode([rgb])
    assert set(staged) == set(whole)
    for key in whole:
        assert torch.equal(staged[key], whole[key])
    assert set(timer.stages) == {'backbone', 'binning'}


def test_window_resets_on_backwards_stamp_and_gap():
    window = StreamingWindow(3, max_gap_ns=1000)
    counts, pooled = torch.ones(2, 5, dtype=torch.uint8), torch.zeros(2)
    for stamp in (0, 100, 200):
        assert window.push(counts, pooled, stamp) is None
    assert window.full and window.stamps() == [0, 100, 200]
    assert torch.equal(window.batch().counts[0], counts.to(torch.int32) * 3)
    assert window.push(counts, pooled, 150) == 'backwards'
    assert len(window) == 1 and window.stamps() == [150]
    assert window.push(counts, pooled, 5000) == 'gap'
    assert window.resets == {'backwards': 1, 'gap': 1}
    with pytest.raises(ValueError, match='holds 1 of 3 frames'):
        window.batch()


def test_batch_is_a_snapshot():
    window = StreamingWindow(2)
    window.push(torch.ones(1, 3, dtype=torch.uint8), torch.zeros(1), 0)
    window.push(torch.ones(1, 3, dtype=torch.uint8), torch.zeros(1), 1)
    snap = window.batch()
    window.push(torch.full((1, 3), 5, dtype=torch.uint8), torch.zeros(1), 2)
    assert snap.counts.tolist() == [[[2, 2, 2]]]
    assert window.batch().counts.tolist() == [[[6, 6, 6]]]


def test_nan_activations_leave_the_window_unchanged(encoder):
    method = build_method(DescriptorConfig(), encoder.calibration.meta())
    describer = StreamingDescriber(encoder, method, SEQ)
    describer.push(_route(1)[0], 0)
    broken = build_backbone('tiny-random')  # same id and layers, weights corrupted to NaN
    with torch.no_grad():
        broken._convs[1].weight.fill_(float('nan'))
    describer.encoder = FrameEncoder(broken, encoder.calibration)
    with pytest.raises(ActivationError, match='NaN'):
        describer.push(_route(1)[0], 1)
    assert len(describer.window) == 1


def test_latest_slot_keeps_only_the_newest():
    slot = LatestSlot()
    assert slot.put(1) is False
    assert slot.put(2) is True and slot.put(3) is True
    assert slot.dropped == 2 and slot.get(0.01) == 3 and slot.get(0.01) is None
    got = []
    consumer = threading.Thread(target=lambda: got.append(slot.get(5.0)))
    consumer.start()
    slot.put('late')
    consumer.join(5.0)
    assert got == ['late']
    slot.close()
    assert slot.get(5.0) is None

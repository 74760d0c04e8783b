"""Calibration, binning, sliding windows, EMD and quantile codes on hand-checkable cases."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from vdna_pr_ros.artefacts import save_artefact
from vdna_pr_ros.backbones import build_backbone
from vdna_pr_ros.errors import ActivationError, ArtefactFormatError, IncompatibleArtefactError
from vdna_pr_ros.vdna.calibration import calibrate, Calibration
from vdna_pr_ros.vdna.distances import emd, emd_matrix, emd_per_neuron
from vdna_pr_ros.vdna.histogram import Binner, histc_reference, normalise
from vdna_pr_ros.vdna.quantiles import quantile_codes, quantile_codes_from_counts, quantile_emd
from vdna_pr_ros.vdna.window import SlidingWindow, window_sums


def _images(n, seed=0, size=40):
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, (size, size + 8, 3), dtype=np.uint8) for _ in range(n)]


@pytest.fixture
def tiny():
    return build_backbone('tiny-random')


@pytest.fixture
def calib(tiny):
    return calibrate(tiny, [_images(4)], bins=16, source='random')


def test_calibration_round_trip(tmp_path, calib, tiny):
    path = tmp_path / 'calib.pt'
    calib.save(path)
    back = Calibration.load(path)
    assert back.calibration_id == calib.calibration_id
    assert torch.equal(back.lo, calib.lo) and back.layer_names == calib.layer_names
    back.check_backbone(tiny)
    other = build_backbone('tiny-random:7')
    with pytest.raises(IncompatibleArtefactError, match='backbone mismatch'):
        back.check_backbone(other)


def test_calibration_rejects_other_kinds(tmp_path):
    path = tmp_path / 'x.pt'
    save_artefact(path, 'map', 1, {}, {})
    with pytest.raises(ArtefactFormatError, match="holds a 'map', expected a 'calibration'"):
        Calibration.load(path)
    path.write_bytes(b'not a torch file')
    with pytest.raises(ArtefactFormatError, match='not a readable calibration'):
        Calibration.load(path)


def test_range_is_widened_about_midpoint(calib, tiny):
    layers = tiny.forward(_images(4))
    mins = torch.cat([a.amin(dim=(0, 2)) for a in layers])
    maxs = torch.cat([a.amax(dim=(0, 2)) for a in layers])
    live = maxs > mins
    width = (calib.hi - calib.lo)[live]
    assert torch.allclose(width, 1.2 * (maxs - mins)[live], rtol=1e-5)
    assert (calib.lo <= mins).all() and (calib.hi >= maxs).all()


def test_binning_matches_histc_loop(calib, tiny):
    layers = tiny.forward(_images(1, seed=3))
    counts = Binner(calib).bin_batch(layers)[0].to(torch.int64)
    assert torch.equal(counts, histc_reference(layers, calib))
    positions = torch.cat([torch.full((a.shape[1],), a.shape[2]) for a in layers])
    assert torch.equal(counts.sum(-1), positions)


def test_binning_rejects_nan(calib, tiny):
    layers = tiny.forward(_images(1))
    layers[1][0, 2, 5] = float('nan')
    with pytest.raises(ActivationError, match="layer 'conv2': 1 NaN/inf"):
        Binner(calib).bin_batch(layers)


def test_streaming_window_equals_recomputation(calib, tiny):
    binner = Binner(calib)
    frames = binner.bin_batch(tiny.forward(_images(9, seed=1)))
    window = SlidingWindow(4, calib.n_neurons, calib.bins, dtype=frames.dtype)
    sums = window_sums(frames, 4)
    for i in range(9):
        window.push(frames[i], stamp_ns=i)
        if i >= 3:
            assert torch.equal(window.counts(), frames[i - 3:i + 1].to(torch.int32).sum(0))
            assert torch.equal(window.counts(), sums[i - 3])
            assert window.stamps() == list(range(i - 3, i + 1))
    window.reset()
    assert len(window) == 0 and window.stamps() == []


def test_vdna_does_not_depend_on_window_length():
    one = torch.tensor([[2, 1, 1, 0]], dtype=torch.int32)
    assert torch.allclose(normalise(one), normalise(one * 5))


def test_emd_hand_computed():
    # all mass in bin 0 vs all mass in bin 3 of 4 bins over [-1, 1]: distance 3 bins * 0.5
    a = torch.tensor([[1.0, 0, 0, 0]])
    b = torch.tensor([[0, 0, 0, 1.0]])
    assert emd_per_neuron(a, b).item() == pytest.approx(1.5)
    c = torch.tensor([[0.5, 0.5, 0, 0]])
    # CDF differences: |0.5-0| + |1-0| + |1-0| = 2.5 bins -> 1.25
    assert emd_per_neuron(c, b).item() == pytest.approx(1.25)
    ab = torch.stack([a, c])
    assert emd_matrix(ab, b[None])[:, 0].tolist() == pytest.approx([1.5, 1.25])
    assert emd(ab, b[None].expand(2, 1, 4)).tolist() == pytest.approx([1.5, 1.25])


def test_quantile_codes_approach_exact_emd():
    gen = torch.Generator().manual_seed(0)
    a = normalise(torch.randint(0, 5, (32, 64), generator=gen))
    b = normalise(torch.randint(0, 5, (32, 64), generator=gen))
    exact = emd_per_neuron(a, b)
    errs = [(quantile_emd(quantile_codes(a, k), quantile_codes(b, k)) - exact).abs().mean()
            for k in (4, 64, 1024)]
    assert errs[2] < errs[1] < errs[0]
    assert errs[2] < 0.01 * exact.mean()


def test_quantiles_of_a_point_mass():
    hist = torch.zeros(1, 10)
    hist[0, 7] = 1.0
    codes = quantile_codes(hist, 4)
    # bin 7 covers [0.4, 0.6] of [-1, 1]; quantile levels fall at 1/8, 3/8, 5/8, 7/8 of it
    assert codes[0].tolist() == pytest.approx([0.425, 0.475, 0.525, 0.575])


def test_compiled_and_torch_binning_agree(calib, tiny):
    layers = tiny.forward(_images(3, seed=5))
    fast = Binner(calib, compiled=True).bin_batch(layers)
    slow = Binner(calib, compiled=False).bin_batch(layers)
    assert fast.dtype == slow.dtype and torch.equal(fast, slow)


def test_torch_binning_rejects_nan(calib, tiny):
    layers = tiny.forward(_images(1))
    layers[0][0, 0, 0] = float('inf')
    with pytest.raises(ActivationError, match="layer 'conv1'"):
        Binner(calib, compiled=False).bin_batch(layers)


def test_compiled_quantiles_match_the_torch_definition():
    gen = torch.Generator().manual_seed(1)
    counts = torch.randint(0, 4, (3, 50, 40), generator=gen, dtype=torch.int32)
    counts[0, 0] = 0
    counts[0, 0, 7] = 9  # a point mass
    counts[1, 1, :] = 0
    counts[1, 1, -1] = 3  # mass only in the last bin
    fast = quantile_codes_from_counts(counts, 4)
    slow = quantile_codes(normalise(counts), 4)
    assert torch.allclose(fast, slow, atol=1e-5)

"""Encoder E and head W: shapes, per-neuron normalisation, checkpoints, methods, selection."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from vdna_pr_ros.backbones import build_backbone
from vdna_pr_ros.backbones.onnx_backbone import MOBILENET_V2_LAYERS
from vdna_pr_ros.config import BackboneConfig, DescriptorConfig, EncoderConfig
from vdna_pr_ros.encoder.checkpoint import EncoderCheckpoint, POLICY_PER_DOMAIN
from vdna_pr_ros.encoder.model import code_descriptor, NeuronEncoder, TrainingHead
from vdna_pr_ros.encoder.shipped import inference_copy, load_shipped, SHIPPED_NAME, shipped_path
from vdna_pr_ros.errors import ArtefactFormatError, ConfigError, IncompatibleArtefactError
from vdna_pr_ros.features.frames import TraverseFeatures
from vdna_pr_ros.features.windows import WindowBatch
from vdna_pr_ros.methods import build_method
from vdna_pr_ros.vdna.calibration import Calibration
from vdna_pr_ros.vdna.distances import emd_per_neuron
from vdna_pr_ros.vdna.histogram import Binner, normalise
from vdna_pr_ros.vdna.quantiles import quantile_codes, quantile_emd
from vdna_pr_ros.vdna.selection import select_neurons, selected_layers

MNV2_NEURONS = (576, 576, 576, 576, 960, 960, 960, 960, 960, 960, 1280)


def _hist(rows: int, bins: int, seed: int = 0) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    return normalise(torch.randint(0, 6, (rows, bins), generator=gen) ** 2)


def _calibration(bins: int = 20, neurons=(6, 10), backbone: str = 'tiny:test',
                 shift: float = 0.0) -> Calibration:
    n = sum(neurons)
    return Calibration(backbone, tuple(f'layer{i + 1}' for i in range(len(neurons))),
                       tuple(neurons), bins, torch.zeros(n) + shift, torch.ones(n) * 6)


def _features(calib: Calibration, frames: int = 9, seed: int = 0) -> TraverseFeatures:
    gen = torch.Generator().manual_seed(seed)
    counts = torch.randint(0, 4, (frames, calib.n_neurons, calib.bins), generator=gen)
    return TraverseFeatures(counts.to(torch.uint8).numpy(),
                            np.zeros((frames, calib.n_neurons), np.float32),
                            np.zeros((frames, 6, 8, 3), np.uint8), np.arange(frames),
                            [f'f{i}' for i in range(frames)], calib.meta())


def _checkpoint(tmp_path, calib: Calibration, name: str = 'e.pt') -> str:
    torch.manual_seed(0)
    ckpt = EncoderCheckpoint(NeuronEncoder(calib.bins), TrainingHead(calib.n_neurons, 4, 16),
                             calib, 5, EncoderConfig(head_dim=16), {'traverses': ['a', 'b']})
    path = tmp_path / name
    ckpt.save(path)
    return str(path)


def test_encoder_shapes_and_unit_codes():
    enc = NeuronEncoder(100)
    codes = enc(_hist(3 * 7, 100).view(3, 7, 100))
    assert codes.shape == (3, 7, 4)
    assert torch.allclose(codes.norm(dim=-1), torch.ones(3, 7), atol=1e-5)
    desc = code_descriptor(codes)
    assert desc.shape == (3, 28)
    assert torch.allclose(desc.norm(dim=1), torch.ones(3), atol=1e-5)


def test_codes_are_per_neuron():
    # E is shared, not mixed across neurons: a neuron's code ignores the other neurons
    enc = NeuronEncoder(50)
    hist = _hist(10, 50)
    alone = enc.encode(hist[3:4])
    together = enc.encode(hist)
    assert torch.allclose(alone[0], together[3], atol=1e-6)
    assert not torch.allclose(together[0], together[1])  # no collapse at initialisation


@pytest.mark.parametrize('bins', [100, 500, 37])
def test_unrolled_gemms_equal_the_convolutions(bins):
    torch.manual_seed(bins)
    enc = NeuronEncoder(bins)
    hist = _hist(40, bins)
    assert torch.allclose(enc(hist), enc.reference_forward(hist), atol=1e-5)
    weights = torch.arange(4.0)
    grads = []
    for fn in (enc, enc.reference_forward):
        enc.zero_grad()
        (fn(hist) * weights).sum().backward()
        grads.append([p.grad.clone() for p in enc.parameters()])
    # float32 sums in another order can flip a ReLU at ~0 for a few units: loose, not exact
    for fast, ref in zip(*grads):
        assert (fast - ref).norm() <= 2e-3 * ref.norm() + 1e-6


def test_six_convs_and_three_linears():
    enc = NeuronEncoder(500)
    assert len(enc.convs) == 6 and len(enc.linears) == 3
    assert enc.convs[0].kernel_size == enc.convs[0].stride == (25,)  # 500 bins -> 20 patches


def test_encoder_rejects_bad_shapes():
    with pytest.raises(ConfigError, match='six conv layers'):
        NeuronEncoder(100, EncoderConfig(channels=[8, 8, 8]))
    with pytest.raises(ConfigError, match='must patchify'):
        NeuronEncoder(100, EncoderConfig(kernels=[5, 3, 3, 3, 3, 3], strides=[2, 1, 1, 1, 1, 1]))
    with pytest.raises(ConfigError, match='must be positive'):
        NeuronEncoder(100, EncoderConfig(strides=[0, 2, 0, 2, 1, 1]))
    with pytest.raises(ConfigError, match='100-bin'):
        NeuronEncoder(100)(torch.rand(2, 50))


def test_head_subset_uses_the_matching_columns():
    head = TrainingHead(12, 4, 8)
    codes = torch.nn.functional.normalize(torch.randn(3, 12, 4), dim=-1)
    sub = torch.tensor([1, 5, 7])
    masked = torch.zeros_like(codes)
    masked[:, sub] = codes[:, sub]
    assert torch.allclose(head(codes[:, sub], sub), head(masked), atol=1e-6)
    assert head(codes).shape == (3, 8)
    assert torch.allclose(head(codes).norm(dim=1), torch.ones(3))
    with pytest.raises(ConfigError, match='expects codes of 12'):
        head(codes[:, :5])


def test_checkpoint_round_trip_is_self_contained(tmp_path):
    calib = _calibration()
    path = _checkpoint(tmp_path, calib)
    ckpt = EncoderCheckpoint.load(path)
    assert ckpt.calibration.calibration_id == calib.calibration_id
    assert torch.equal(ckpt.calibration.lo, calib.lo)
    assert torch.equal(ckpt.calibration.hi, calib.hi)
    assert ckpt.seq_len == 5 and ckpt.training_data == {'traverses': ['a', 'b']}
    assert ckpt.calibration.layer_names == calib.layer_names
    hist = _hist(16, calib.bins)
    torch.manual_seed(0)
    fresh = NeuronEncoder(calib.bins)
    assert torch.allclose(ckpt.encoder.encode(hist), fresh.encode(hist))
    ckpt.check_compatible(calib.meta())


def test_checkpoint_refuses_other_backbone_or_calibration(tmp_path):
    path = _checkpoint(tmp_path, _calibration())
    ckpt = EncoderCheckpoint.load(path)
    with pytest.raises(IncompatibleArtefactError, match='backbone'):
        ckpt.check_compatible(_calibration(backbone='tiny:other').meta())
    with pytest.raises(IncompatibleArtefactError, match='calibration'):
        ckpt.check_compatible(_calibration(shift=-0.5).meta())
    with pytest.raises(IncompatibleArtefactError, match='bins'):
        ckpt.check_compatible(_calibration(bins=30).meta())
    with pytest.raises(IncompatibleArtefactError, match='layer list'):
        ckpt.check_compatible({**_calibration().meta(), 'layer_names': ['x', 'y']})


def test_checkpoint_file_errors(tmp_path):
    with pytest.raises(ArtefactFormatError, match='does not exist'):
        EncoderCheckpoint.load(tmp_path / 'missing.pt')
    bad = tmp_path / 'bad.pt'
    bad.write_bytes(b'not a checkpoint')
    with pytest.raises(ArtefactFormatError, match='not a readable'):
        EncoderCheckpoint.load(bad)
    _calibration().save(tmp_path / 'calib.pt')
    with pytest.raises(ArtefactFormatError, match="expected a 'vdna-pr-encoder'"):
        EncoderCheckpoint.load(tmp_path / 'calib.pt')


def test_vdna_pr_methods(tmp_path):
    calib = _calibration()
    path = _checkpoint(tmp_path, calib)
    feats = _features(calib)
    codes = build_method(DescriptorConfig(method='vdna-pr', checkpoint=path), calib.meta())
    desc = codes.window_descriptors(feats, 5)
    assert desc.shape == (5, 16 * 4)
    assert np.allclose(np.linalg.norm(desc, axis=1), 1, atol=1e-5)
    last = build_method(DescriptorConfig(method='vdna-pr', checkpoint=path, selection='-1'),
                        calib.meta())
    assert last.window_descriptors(feats, 5).shape == (5, 10 * 4)
    assert np.allclose(last.window_descriptors(feats, 5), desc[:, 24:] * np.sqrt(16 / 10),
                       atol=1e-5)
    head = build_method(DescriptorConfig(method='vdna-pr-w', checkpoint=path), calib.meta())
    assert head.window_descriptors(feats, 5).shape == (5, 16)
    assert codes.describe()['encoder_id'] == EncoderCheckpoint.load(path).encoder_id


def test_vdna_pr_methods_refuse_bad_input(tmp_path):
    calib = _calibration()
    path = _checkpoint(tmp_path, calib)
    with pytest.raises(IncompatibleArtefactError, match='calibration'):
        build_method(DescriptorConfig(method='vdna-pr', checkpoint=path),
                     _calibration(shift=0.5).meta())
    with pytest.raises(ConfigError, match='projects all neurons'):
        build_method(DescriptorConfig(method='vdna-pr-w', checkpoint=path, selection='-1'),
                     calib.meta())
    with pytest.raises(ConfigError, match='out of range'):
        build_method(DescriptorConfig(method='vdna-pr', checkpoint=path, selection='3'),
                     calib.meta())


@pytest.mark.parametrize('spec,layers,count', [
    ('all', MOBILENET_V2_LAYERS, 9344),
    ('-1', ('Conv_1',), 1280),
    ('11', ('Conv_1',), 1280),
    ('10:11', MOBILENET_V2_LAYERS[9:], 2240),
    ('-3:-1', MOBILENET_V2_LAYERS[8:], 3200),
    ('expanded_conv_16/expand,Conv_1', ('expanded_conv_16/expand', 'Conv_1'), 2240),
])
def test_neuron_selection_by_name(spec, layers, count):
    assert tuple(selected_layers(spec, MOBILENET_V2_LAYERS)) == tuple(layers)
    idx = select_neurons(spec, MOBILENET_V2_LAYERS, MNV2_NEURONS)
    assert idx.numel() == count
    assert torch.equal(idx, idx.unique())  # sorted, no duplicates
    offsets = np.cumsum((0,) + MNV2_NEURONS)
    first = offsets[list(MOBILENET_V2_LAYERS).index(layers[0])]
    assert idx[0].item() == first


def test_neuron_selection_rejects_unknown_names():
    with pytest.raises(ConfigError, match="'block12' is neither"):
        select_neurons('block12', MOBILENET_V2_LAYERS, MNV2_NEURONS)
    with pytest.raises(ConfigError, match='empty'):
        select_neurons('5:3', MOBILENET_V2_LAYERS, MNV2_NEURONS)


def test_quantile_distance_of_point_masses_is_exact_emd():
    # one point mass per neuron: every quantile moves by the same amount, so k = 4 is exact
    bins = 10
    a, b = torch.zeros(3, bins), torch.zeros(3, bins)
    a[torch.arange(3), torch.tensor([0, 2, 9])] = 1
    b[torch.arange(3), torch.tensor([5, 2, 1])] = 1
    exact = emd_per_neuron(a, b)
    approx = quantile_emd(quantile_codes(a, 4), quantile_codes(b, 4))
    assert exact.tolist() == pytest.approx([1.0, 0.0, 1.6])
    assert approx.tolist() == pytest.approx(exact.tolist(), abs=1e-6)


# -- the shipped encoder, calibration policy, bin pooling ----------------------------------
def test_per_domain_policy_accepts_any_calibration_of_the_same_layers(tmp_path):
    calib = _calibration(bins=20)
    ckpt = EncoderCheckpoint.load(_checkpoint(tmp_path, calib))
    shipped = inference_copy(ckpt)
    shipped.save(tmp_path / 'shipped.pt')
    shipped = EncoderCheckpoint.load(tmp_path / 'shipped.pt')
    assert shipped.head is None and shipped.calibration_policy == POLICY_PER_DOMAIN
    assert shipped.encoder_id == ckpt.encoder_id
    shipped.check_compatible(_calibration(bins=20, shift=-0.5).meta())  # other ranges: fine
    assert shipped.pooling(100) == 5
    with pytest.raises(IncompatibleArtefactError, match='not a multiple of 20'):
        shipped.check_compatible(_calibration(bins=30).meta())
    with pytest.raises(IncompatibleArtefactError, match='backbone'):
        shipped.check_compatible(_calibration(bins=20, backbone='tiny:other').meta())
    with pytest.raises(IncompatibleArtefactError, match='calibration'):  # exact policy
        ckpt.check_compatible(_calibration(bins=20, shift=-0.5).meta())


def test_pooled_bins_are_the_histograms_e_was_trained_on(tmp_path):
    """500-bin counts summed 5:1 equal 100-bin counts over the same ranges (the binning)."""
    fine, coarse = _calibration(bins=100), _calibration(bins=20)
    gen = torch.Generator().manual_seed(0)
    layers = [torch.rand((3, n, 50), generator=gen) * 6 for n in fine.neurons_per_layer]
    c_fine = Binner(fine).bin_batch(layers).sum(dim=0, keepdim=True).to(torch.int32)
    c_coarse = Binner(coarse).bin_batch(layers).sum(dim=0, keepdim=True).to(torch.int32)
    assert torch.equal(c_fine.view(1, 16, 20, 5).sum(-1), c_coarse)
    path = tmp_path / 'shipped.pt'
    inference_copy(EncoderCheckpoint.load(_checkpoint(tmp_path, coarse))).save(path)
    cfg = DescriptorConfig(method='vdna-pr', checkpoint=str(path))
    pooled = build_method(cfg, fine.meta())
    direct = build_method(cfg, coarse.meta())
    batch = WindowBatch(c_fine, torch.zeros(1, 1, 16), None)
    assert torch.allclose(pooled.describe_windows(batch),
                          direct.describe_windows(WindowBatch(c_coarse, batch.pooled, None)))


def test_default_vdna_pr_falls_back_to_quantile_for_another_backbone(caplog):
    calib = _calibration()
    method = build_method(DescriptorConfig(method='vdna-pr'), calib.meta())
    assert method.name == 'vdna-quantile'
    lines = [r.getMessage() for r in caplog.records if 'using vdna-quantile' in r.getMessage()]
    assert len(lines) == 1 and 'backbone' in lines[0] and SHIPPED_NAME in lines[0]
    with pytest.raises(IncompatibleArtefactError, match='backbone'):  # W needs the real E
        build_method(DescriptorConfig(method='vdna-pr-w'), calib.meta())


def test_shipped_encoder_is_installed_and_fits_the_shared_mobilenet(mobilenet_path):
    path = shipped_path()
    assert path is not None and path.name == SHIPPED_NAME
    ckpt = load_shipped()
    assert ckpt.head is None and ckpt.calibration_policy == POLICY_PER_DOMAIN
    assert sum(p.numel() for p in ckpt.encoder.parameters()) < 10_000
    assert ckpt.training_data['split_after'] == 'images-19040.png'
    assert all('nordland' in t for t in ckpt.training_data['traverses'])
    backbone = build_backbone(BackboneConfig(kind='onnx', weights=str(mobilenet_path)))
    calib = _calibration(bins=500, neurons=tuple(backbone.neurons_per_layer))
    calib = Calibration(backbone.backbone_id, tuple(backbone.layer_names),
                        tuple(backbone.neurons_per_layer), 500, calib.lo, calib.hi)
    method = build_method(DescriptorConfig(method='vdna-pr'), calib.meta())
    assert method.name == 'vdna-pr'  # the shipped E fits: no fallback
    if method.name == 'vdna-pr':
        assert method.pool == 500 // ckpt.calibration.bins

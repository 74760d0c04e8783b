"""Baselines on hand-checkable properties: VLAD sizes and norms, SeqSLAM diagonals, EMD limit."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from vdna_pr_ros.backbones import build_backbone
from vdna_pr_ros.baselines.seqslam import (
    enhance_contrast, patch_normalise, SeqSlam, sequence_scores)
from vdna_pr_ros.baselines.vlad import (
    hard_assign, hard_vlad, load_seqvlad_checkpoint, local_sets, NetVlad, resolve_vlad_layer,
    save_seqvlad_checkpoint, SeqVladCalib, SeqVladFrozen)
from vdna_pr_ros.config import DescriptorConfig
from vdna_pr_ros.errors import ArtefactFormatError, ConfigError, IncompatibleArtefactError
from vdna_pr_ros.features.frames import extract_features, FrameEncoder, TraverseFeatures
from vdna_pr_ros.features.windows import iter_windows
from vdna_pr_ros.methods import build_method
from vdna_pr_ros.vdna.calibration import calibrate
from vdna_pr_ros.vdna.histogram import normalise
from vdna_pr_ros.vdna.quantiles import quantile_codes, quantile_emd

META = {'layer_names': ['a', 'b'], 'neurons_per_layer': [4, 6], 'calibration_id': 'c0',
        'backbone_id': 'test-backbone', 'bins': 8}


def _feats(local: np.ndarray | None = None, thumbs: np.ndarray | None = None,
           layer: str = 'b') -> TraverseFeatures:
    """Hand-made features: only the arrays a test needs carry information."""
    n = len(local) if local is not None else len(thumbs)
    if thumbs is None:
        thumbs = np.zeros((n, 60, 80, 3), np.uint8)
    return TraverseFeatures(np.ones((n, 10, 8), np.uint8), np.zeros((n, 10), np.float32),
                            thumbs, np.arange(n, dtype=np.int64), [f'{i}' for i in range(n)],
                            {**META, 'local_layer': layer, 'source': 'synthetic'},
                            None if local is None else local.astype(np.float16))


def test_vlad_layer_resolution():
    assert resolve_vlad_layer('all', ['a', 'b']) == 'b'
    assert resolve_vlad_layer('1', ['a', 'b']) == 'a'
    assert resolve_vlad_layer('b', ['a', 'b']) == 'b'
    with pytest.raises(ConfigError, match='names 2 layers'):
        resolve_vlad_layer('1:2', ['a', 'b'])


def test_hard_assignment_hand_case():
    centres = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
    x = torch.tensor([[[1.0, 0.0], [0.6, 0.8], [0.8, 0.6]]])
    assert hard_assign(x, centres).tolist() == [[0, 1, 0]]
    # centre 0: (1,0)-(1,0) + (0.8,0.6)-(1,0) = (-0.2, 0.6); centre 1: (0.6,0.8)-(0,1)
    block0 = np.array([-0.2, 0.6]) / np.hypot(0.2, 0.6)
    block1 = np.array([0.6, -0.2]) / np.hypot(0.6, 0.2)
    expected = np.concatenate([block0, block1]) / np.sqrt(2)
    np.testing.assert_allclose(hard_vlad(x, centres)[0].numpy(), expected, atol=1e-6)


def test_seqvlad_calib_dimensions_and_norms():
    rng = np.random.default_rng(0)
    local = rng.random((30, 6, 10)).astype(np.float32)
    method = SeqVladCalib(DescriptorConfig(method='seqvlad-calib'), META, clusters=8)
    assert method.local_layer == 'b' and method.size_label(5) == '8 x 6'
    feats = _feats(local)
    method.fit(feats)
    assert tuple(method.centres.shape) == (8, 6)
    desc = method.window_descriptors(feats, 3)
    assert desc.shape == (28, 8 * 6)
    np.testing.assert_allclose(np.linalg.norm(desc, axis=1), 1.0, atol=1e-5)
    blocks = np.linalg.norm(desc.reshape(28, 8, 6), axis=2)
    live = blocks > 1e-6
    # intra-normalised: every non-empty block has the same norm 1 / sqrt(#non-empty)
    np.testing.assert_allclose(blocks[live], np.repeat(1 / np.sqrt(live.sum(1)), live.sum(1)),
                               atol=1e-5)
    assert method.describe()['centres_id'] is not None


def test_seqvlad_window_is_one_set_of_all_frames():
    rng = np.random.default_rng(1)
    local = rng.random((12, 6, 10)).astype(np.float32)
    feats = _feats(local)
    method = SeqVladCalib(DescriptorConfig(method='seqvlad-calib'), META, clusters=4)
    method.fit(feats)
    batch = next(iter_windows(feats, 4))
    got = method.describe_windows(batch)[0]
    one_set = torch.from_numpy(local[:4].astype(np.float16).astype(np.float32))
    one_set = torch.nn.functional.normalize(one_set.permute(0, 2, 1).reshape(1, 40, 6), dim=-1)
    torch.testing.assert_close(got, hard_vlad(one_set, method.centres)[0])
    # order of the frames inside the window does not matter
    shuffled = local_sets(batch.local[:1, [3, 1, 0, 2]])
    torch.testing.assert_close(hard_vlad(shuffled, method.centres)[0], got)


def test_vlad_not_applicable_without_positions():
    feats = _feats(np.ones((20, 6, 1), np.float32))
    method = SeqVladCalib(DescriptorConfig(method='seqvlad-calib'), META)
    with pytest.raises(ConfigError, match="not applicable to layer 'b'.*1 spatial position"):
        method.fit(feats)
    with pytest.raises(ConfigError, match="local features of layer 'a'"):
        SeqVladCalib(DescriptorConfig(method='seqvlad-calib', selection='a'), META).fit(
            _feats(np.ones((20, 6, 4), np.float32)))


def test_netvlad_checkpoint_round_trip(tmp_path):
    rng = np.random.default_rng(2)
    local = rng.random((20, 6, 10)).astype(np.float32)
    feats = _feats(local)
    calib = SeqVladCalib(DescriptorConfig(method='seqvlad-calib'), META, clusters=4)
    calib.fit(feats)
    model = NetVlad(4, 6)
    sets = local_sets(torch.from_numpy(local[None, :5]))
    model.init_from(calib.centres, sets[0])
    with torch.no_grad():
        soft = model(sets)
    # a sharp NetVLAD initialisation is close to hard assignment
    assert float((soft * hard_vlad(sets, calib.centres)).sum()) > 0.9
    path = tmp_path / 'seqvlad.pt'
    save_seqvlad_checkpoint(path, model, {'backbone_id': META['backbone_id'], 'layer': 'b'})
    back, meta = load_seqvlad_checkpoint(path)
    assert meta['clusters'] == 4 and meta['layer'] == 'b'
    method = build_method(DescriptorConfig(method='seqvlad-frozen', checkpoint=str(path)), META)
    assert isinstance(method, SeqVladFrozen) and method.size_label(5) == '4 x 6'
    desc = method.window_descriptors(feats, 5)
    torch.testing.assert_close(torch.from_numpy(desc[:1]), soft, atol=1e-3, rtol=1e-3)
    with pytest.raises(IncompatibleArtefactError, match='seqvlad-frozen backbone mismatch'):
        SeqVladFrozen(DescriptorConfig(method='seqvlad-frozen', checkpoint=str(path)),
                      {**META, 'backbone_id': 'other'})
    with pytest.raises(ConfigError, match='needs a trained checkpoint'):
        SeqVladFrozen(DescriptorConfig(method='seqvlad-frozen'), META)
    with pytest.raises(ArtefactFormatError, match='does not exist'):
        SeqVladFrozen(DescriptorConfig(method='seqvlad-frozen',
                                       checkpoint=str(tmp_path / 'none.pt')), META)


def _places(n: int, seed: int = 0) -> np.ndarray:
    """Distinct smooth random scenes, one per place, as 80 x 60 RGB thumbnails."""
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 256, (n, 6, 8, 3)).astype(np.float32)
    import cv2
    return np.stack([cv2.resize(s, (80, 60), interpolation=cv2.INTER_CUBIC) for s in small]
                    ).clip(0, 255).astype(np.uint8)


def _noisy(images: np.ndarray, sigma: float, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return (images + rng.normal(0, sigma, images.shape)).clip(0, 255).astype(np.uint8)


def test_patch_normalisation_zero_mean_unit_std():
    frames = patch_normalise(_places(3)).reshape(3, 4, 8, 8, 8)
    np.testing.assert_allclose(frames.mean(dim=(2, 4)).numpy(), 0.0, atol=1e-4)
    np.testing.assert_allclose(frames.std(dim=(2, 4), unbiased=False).numpy(), 1.0, atol=1e-3)


def test_seqslam_recovers_diagonal():
    places = _places(80)
    map_feats = _feats(thumbs=places)
    query_feats = _feats(thumbs=_noisy(places, 60, 1))
    method = build_method(DescriptorConfig(method='seqslam'), META)
    assert isinstance(method, SeqSlam) and not method.has_descriptor
    dist, idx = method.rank(map_feats, query_feats, 5, 5, 3)
    assert idx.shape == (76, 3) and np.all(np.diff(dist, axis=1) >= 0)
    # map entry e is the window ending at frame e + 4, query window q ends at frame q + 4
    assert np.mean(idx[:, 0] == np.arange(76)) >= 0.95


def test_seqslam_sequences_beat_single_frames_under_noise():
    places = _places(80, seed=3)
    map_feats = _feats(thumbs=_noisy(places, 160, 4))
    query_feats = _feats(thumbs=_noisy(places, 160, 5))
    method = build_method(DescriptorConfig(method='seqslam'), META)
    _, single = method.rank(map_feats, query_feats, 1, 1, 1)
    _, seq = method.rank(map_feats, query_feats, 1, 10, 1)
    single_r1 = np.mean(single[9:, 0] == np.arange(9, 80))
    seq_r1 = np.mean(seq[:, 0] == np.arange(9, 80))
    assert seq_r1 >= 0.95 > single_r1


def test_seqslam_recovers_other_speed_within_velocity_range():
    places = _places(140, seed=6)
    speed = 1.2  # map frames per query frame, inside the default range 0.8..1.25
    shown = np.round(speed * np.arange(110)).astype(int)
    map_feats = _feats(thumbs=_noisy(places, 100, 8))
    query_feats = _feats(thumbs=_noisy(places[shown], 100, 7))
    method = build_method(DescriptorConfig(method='seqslam'), META)
    _, idx = method.rank(map_feats, query_feats, 1, 14, 1)
    assert np.mean(np.abs(idx[:, 0] - shown[13:]) <= 1) >= 0.95
    # a search at speed 1 only loses the line: the velocity search is what recovers it
    fixed = SeqSlam(DescriptorConfig(method='seqslam'), META, velocities=(1.0,))
    _, idx = fixed.rank(map_feats, query_feats, 1, 14, 1)
    assert np.mean(np.abs(idx[:, 0] - shown[13:]) <= 1) < 0.8


def test_contrast_enhancement_is_local_standardisation():
    diff = torch.tensor(np.random.default_rng(8).random((30, 4)), dtype=torch.float32)
    enhanced = enhance_contrast(diff, window=10)
    i, j = 15, 2
    local = diff[10:21, j].double()
    want = (diff[i, j] - local.mean()) / local.std(unbiased=False)
    assert abs(float(enhanced[i, j]) - float(want)) < 1e-5
    assert sequence_scores(enhanced, 1).shape == (30, 4)


def _tiny_features(n: int = 8):
    """Real features of random images through the tiny-random backbone."""
    backbone = build_backbone('tiny-random')
    rng = np.random.default_rng(0)
    images = [rng.integers(0, 256, (40, 48, 3), dtype=np.uint8) for _ in range(n)]
    calib = calibrate(backbone, [images], bins=64, source='random')
    frames = [SimpleNamespace(rgb=im, stamp_ns=i, name=f'{i}') for i, im in enumerate(images)]
    encoder = FrameEncoder(backbone, calib, local_layer='conv3')
    return extract_features(encoder, frames, 4, 'random', progress=False), calib


def test_exact_emd_equals_quantile_limit():
    feats, calib = _tiny_features()
    meta = calib.meta()
    emd = build_method(DescriptorConfig(method='vdna-emd'), meta)
    dist, idx = emd.rank(feats, feats, 2, 2, 7)
    hist = torch.cat([normalise(b.counts) for b in iter_windows(feats, 2)])
    codes = quantile_codes(hist, 4096)
    approx = quantile_emd(codes[:, None], codes[None, :]).mean(dim=-1).numpy()
    np.testing.assert_allclose(dist, np.take_along_axis(approx, idx, axis=1), atol=2e-3)
    assert np.all(idx[:, 0] == np.arange(7)) and np.allclose(dist[:, 0], 0)


def test_seqvlad_calib_on_real_backbone_features():
    feats, calib = _tiny_features()
    method = build_method(DescriptorConfig(method='seqvlad-calib'), calib.meta())
    assert method.local_layer == 'conv3'
    method.fit(feats)  # 8 frames x 16 positions = 128 features for 64 centres
    dist, idx = method.rank(feats, feats, 3, 3, 2)
    assert np.all(idx[:, 0] == np.arange(6)) and np.allclose(dist[:, 0], 0, atol=1e-3)


def test_seqvlad_training_with_project_mining(tmp_path):
    from vdna_pr_ros.baselines.seqvlad_train import LocalRoute, train_seqvlad
    from vdna_pr_ros.config import TrainConfig
    from vdna_pr_ros.training.labels import make_labels
    rng = np.random.default_rng(9)
    route = rng.random((40, 6, 8)).astype(np.float32)
    map_local = (route + 0.3 * rng.random(route.shape)).astype(np.float16)
    query_local = (route + 0.3 * rng.random(route.shape)).astype(np.float16)
    windows = LocalRoute([map_local, query_local], 3).windows
    assert len(windows) == 2 * 38 and windows.place[37] == 39 and windows.start[38] == 0
    labels = make_labels(windows, 1, 4)
    assert set(labels.positives[0].tolist()) == {38, 39}  # frames 2, 3 of the other traverse
    cfg = TrainConfig(epochs=2, cache_queries=30, cache_negatives=60, keep_hardest=10,
                      refresh_every=20, batch_triplets=4, negatives_per_triplet=2,
                      pos_frames=1, neg_frames=4, lr=1e-2, triplets_per_epoch=40)
    model, history = train_seqvlad(map_local, query_local, 3, cfg, clusters=8, progress=False)
    losses = [e['loss'] for e in history['epochs']]
    assert len(losses) == 2 and all(np.isfinite(losses)) and history['alpha'] > 0
    assert history['stop_reason'] == 'completed 2 epochs'
    path = tmp_path / 'trained.pt'
    save_seqvlad_checkpoint(path, model, {'backbone_id': META['backbone_id'], 'layer': 'b',
                                          'history': history})
    method = SeqVladFrozen(DescriptorConfig(method='seqvlad-frozen', checkpoint=str(path)), META)
    assert method.window_descriptors(_feats(map_local), 3).shape == (38, 8 * 6)

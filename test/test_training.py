"""Training: labels, the mining cache schedule, the trainer (real Nordland frames) and the CLI."""

from __future__ import annotations

import shutil

from conftest import require_shared
import numpy as np
import pytest
import torch
import yaml

from vdna_pr_ros.backbones import build_backbone
from vdna_pr_ros.cli import train as train_cli
from vdna_pr_ros.config import BackboneConfig, EncoderConfig, TrainConfig
from vdna_pr_ros.encoder.checkpoint import EncoderCheckpoint
from vdna_pr_ros.errors import DatasetError, IncompatibleArtefactError, TrainingError
from vdna_pr_ros.features.frames import TraverseFeatures
from vdna_pr_ros.training.contrastive import ContrastiveTrainer, info_nce
from vdna_pr_ros.training.curve import plot_history
from vdna_pr_ros.training.data import calibrate_on, frame_range, load_or_extract, split_at_name
from vdna_pr_ros.training.labels import make_labels
from vdna_pr_ros.training.mining import MiningCache
from vdna_pr_ros.training.trainer import Trainer
from vdna_pr_ros.training.windows import make_windows
from vdna_pr_ros.vdna.calibration import Calibration


def _synthetic(frames: int, neurons: int = 4, bins: int = 8, seed: int = 0) -> TraverseFeatures:
    gen = np.random.default_rng(seed)
    counts = gen.integers(0, 5, (frames, neurons, bins)).astype(np.uint8)
    meta = {'calibration_id': 'synthetic', 'source': f'synthetic{seed}'}
    return TraverseFeatures(counts, np.zeros((frames, neurons), np.float32),
                            np.zeros((frames, 4, 4, 3), np.uint8), np.arange(frames),
                            [f'{i:04d}.png' for i in range(frames)], meta)


def _place_describe(windows):
    """Descriptor = the window's place: hardness is then distance along the route."""
    return lambda ids: torch.from_numpy(windows.place[ids][:, None].astype(np.float32))


# -- windows and labels ------------------------------------------------------------------
def test_windows_sum_their_frames():
    feats = [_synthetic(12), _synthetic(12, seed=1)]
    windows = make_windows(feats, 3)
    assert len(windows) == 20
    ids = np.array([13, 0, 9])
    counts = windows.counts(ids)
    expected = feats[1].counts[3:6].sum(0, dtype=np.int32)
    assert np.array_equal(counts[0].numpy(), expected)
    sub = windows.counts(ids, torch.tensor([1, 3]))
    assert torch.equal(sub, counts[:, [1, 3]])
    part, bulk = next(windows.traverse_counts(0))
    assert torch.equal(bulk[9], counts[2]) and part[9] == 9


def test_queries_without_positive_are_reported_and_excluded(caplog):
    windows = make_windows([_synthetic(30), _synthetic(20, seed=1)], 5)
    labels = make_labels(windows, 1, 4)
    # windows 17..25 of the longer traverse end at frames 21..29, more than 1 frame past the
    # other traverse's last window (frame 19)
    assert labels.excluded.tolist() == list(range(17, 26))
    assert 'have no positive and are excluded' in caplog.text
    assert labels.queries.size == len(windows) - 9
    assert '9 without one excluded' in labels.summary()
    q = labels.queries[3]
    assert all(abs(windows.place[p] - windows.place[q]) <= 1 for p in labels.positives[q])
    assert all(windows.traverse[p] != windows.traverse[q] for p in labels.positives[q])


def test_empty_or_single_place_datasets_fail():
    with pytest.raises(DatasetError, match='at least two traverses'):
        make_windows([_synthetic(10)], 5)
    with pytest.raises(DatasetError, match='fewer than one window'):
        make_windows([_synthetic(3), _synthetic(10)], 5)
    single = make_windows([_synthetic(6), _synthetic(6, seed=1)], 5)
    with pytest.raises(DatasetError, match='single place'):
        make_labels(single, 1, 10)
    with pytest.raises(DatasetError, match='0 <= pos <= neg'):
        make_labels(single, 5, 1)


# -- mining cache schedule ---------------------------------------------------------------
def _cache(**overrides):
    windows = make_windows([_synthetic(60), _synthetic(60, seed=1)], 5)
    labels = make_labels(windows, 1, 5)
    settings = {'cache_queries': 40, 'cache_negatives': 80, 'keep_hardest': 6,
                'refresh_every': 30, 'negatives_per_triplet': 3, **overrides}
    cfg = TrainConfig(**settings)
    return windows, labels, MiningCache(labels, cfg, np.random.default_rng(0))


def test_mining_picks_nearest_positive_and_hardest_valid_negatives():
    windows, labels, cache = _cache(cache_negatives=1000)  # every window is a candidate
    trip = cache.refresh(_place_describe(windows))
    assert len(trip) == 40 and not trip.kept.any()
    place, trav = windows.place, windows.traverse
    gap = np.abs(place[trip.negatives] - place[trip.query][:, None])
    assert (gap > 5).all()
    assert (trav[trip.negatives] != trav[trip.query][:, None]).all()
    assert (np.abs(place[trip.positive] - place[trip.query]) == 0).all()  # nearest positive
    # hardest = the closest places beyond the negative radius: two at 6, two at 7 frames
    assert (gap <= 8).all()  # 6, 7, 8 at the ends of the route
    inside = (place[trip.query] >= 11) & (place[trip.query] <= 48)  # room on both sides
    assert (np.sort(gap[inside], axis=1) == [6, 6, 7]).all()


def test_mining_schedule_refresh_and_kept_hardest():
    windows, labels, cache = _cache()
    describe = _place_describe(windows)
    assert cache.due  # nothing mined yet
    cache.refresh(describe)
    used = np.concatenate(list(cache.batches(4)))
    assert used.size == 30 and np.unique(used).size == 30  # refresh_every triplets, no repeat
    assert cache.due
    losses = np.linspace(0, 1, used.size)
    cache.record(used, losses)
    previous = cache.triplets
    hardest = used[np.argsort(-losses)[:6]]
    cache.refresh(describe)
    assert cache.refreshes == 2 and len(cache.triplets) == 40 + 6
    kept = cache.triplets.take(np.flatnonzero(cache.triplets.kept))
    assert np.array_equal(np.sort(kept.query), np.sort(previous.query[hardest]))
    assert np.allclose(np.sort(kept.loss), np.sort(losses)[-6:])


def test_small_cache_is_used_once_per_refresh():
    windows, labels, cache = _cache(refresh_every=1500)
    cache.refresh(_place_describe(windows))
    assert sum(len(b) for b in cache.batches(7)) == len(cache.triplets) == 40


def test_mining_rejects_bad_schedules():
    windows = make_windows([_synthetic(20), _synthetic(20, seed=1)], 5)
    labels = make_labels(windows, 1, 3)
    with pytest.raises(TrainingError, match='refresh_every must be >= 1'):
        MiningCache(labels, TrainConfig(refresh_every=0), np.random.default_rng(0))
    with pytest.raises(TrainingError, match='only 1 positive'):
        MiningCache(labels, TrainConfig(positives_per_triplet=2), np.random.default_rng(0))


# -- trainer on real frames --------------------------------------------------------------
@pytest.fixture(scope='module')
def nordland_small(tmp_path_factory):
    """Copy the first 70 Nordland frames of each season to a temporary folder."""
    src = require_shared('data', 'nordland_64x32')
    root = tmp_path_factory.mktemp('nordland')
    for season in ('summer', 'winter'):
        (root / season).mkdir()
        for f in sorted((src / season).iterdir())[:70]:
            shutil.copy(f, root / season / f.name)
    return root


def _features(root, backbone, bins):
    calib = calibrate_on(backbone, [root / 'summer', root / 'winter'], bins, every_n=5)
    feats = [load_or_extract(backbone, calib, root / s, root / 'cache', progress=False)
             for s in ('summer', 'winter')]
    return calib, feats


def _split(feats, seq_len=5):
    parts = [split_at_name(f, 'images-00500.png') for f in feats]
    return (make_windows([p[0] for p in parts], seq_len),
            make_windows([p[1] for p in parts], seq_len))


@pytest.fixture(scope='module')
def tiny_features(nordland_small):
    """Histograms of the tiny random backbone on the real frames (fast; logic tests only)."""
    return _features(nordland_small, build_backbone('tiny-random'), 16)


def _tiny_trainer(tiny_features, tmp_path, **overrides):
    calib, feats = tiny_features
    train, val = _split(feats)
    labels = make_labels(train, 1, 4)
    cfg = TrainConfig(**{'epochs': 2, 'cache_queries': 30, 'cache_negatives': 60,
                         'keep_hardest': 5, 'refresh_every': 12, 'triplets_per_epoch': 16,
                         'batch_triplets': 4, 'neurons_per_step': 16,
                         'out_dir': str(tmp_path), **overrides})
    return Trainer(train, labels, val, calib, EncoderConfig(head_dim=8), cfg, {'test': 1},
                   progress=False)


def test_training_resumes_exactly(tiny_features, tmp_path):
    straight = _tiny_trainer(tiny_features, tmp_path / 'a').run()
    _tiny_trainer(tiny_features, tmp_path / 'b', epochs=1).run()
    resumed = _tiny_trainer(tiny_features, tmp_path / 'b').run(resume=True)
    assert resumed.epochs_done == straight.epochs_done == 2
    assert [h['epoch'] for h in resumed.history] == [0, 1, 2]
    a = EncoderCheckpoint.load(straight.last_path)
    b = EncoderCheckpoint.load(resumed.last_path)
    assert a.encoder_id == b.encoder_id
    assert b.training_data == {'test': 1} and b.seq_len == 5


def test_non_finite_loss_stops_early_with_the_reason(tiny_features, tmp_path):
    trainer = _tiny_trainer(tiny_features, tmp_path)
    with torch.no_grad():
        trainer.encoder.linears[0].weight.fill_(float('nan'))
    result = trainer.run()
    assert result.failed and result.stop_reason.startswith('non-finite loss at epoch 1')
    assert result.epochs_done == 0 and result.best_path.exists()


def test_resume_refuses_another_calibration(tiny_features, tmp_path):
    _tiny_trainer(tiny_features, tmp_path, epochs=1).run()
    trainer = _tiny_trainer(tiny_features, tmp_path)
    lo = trainer.calibration.lo.clone()
    trainer.calibration = Calibration(*[getattr(trainer.calibration, f) for f in (
        'backbone_id', 'layer_names', 'neurons_per_layer', 'bins')], lo - 1,
        trainer.calibration.hi)
    with pytest.raises(IncompatibleArtefactError, match='calibration'):
        trainer.run(resume=True)


def test_short_real_training_learns(nordland_small, tmp_path, mobilenet_path):
    """
    Train on real MobileNetV2 Conv_1 histograms: the loss falls and recall rises.

    A functional check of the whole loop (mining, gradients, validation, best checkpoint), so
    recall is measured on the training frames: 16-window held-out sets are too noisy to show a
    rise in seconds. Generalisation to held-out places is what the Nordland run measures.
    """
    backbone = build_backbone(BackboneConfig(kind='onnx', weights=str(mobilenet_path),
                                             layers=['Conv_1']))
    calib, feats = _features(nordland_small, backbone, 32)
    train = make_windows([frame_range(f, 0, 50) for f in feats], 5)
    labels = make_labels(train, 1, 4)
    cfg = TrainConfig(epochs=2, lr=3e-3, cache_queries=92, cache_negatives=92, keep_hardest=10,
                      refresh_every=46, triplets_per_epoch=92, batch_triplets=8,
                      neurons_per_step=256, scale_invariant=True, negatives_from_top=10,
                      loss_on='codes', out_dir=str(tmp_path))
    trainer = Trainer(train, labels, train, calib, EncoderConfig(head_dim=16), cfg,
                      progress=False)
    result = trainer.run()
    losses = [h['loss'] for h in result.history[1:]]
    assert losses[-1] < losses[0]
    recall = [h['codes_r1'] + h['codes_r5'] for h in result.history]
    assert max(recall[1:]) > recall[0]
    assert result.best_recall == max(h['codes_r1'] for h in result.history)


# -- contrastive training ----------------------------------------------------------------
def test_info_nce_prefers_matching_rows_and_masks_non_negatives():
    gen = torch.Generator().manual_seed(0)
    a = torch.nn.functional.normalize(torch.randn(6, 8, generator=gen), dim=1)
    scale = torch.tensor(0.0)
    every = torch.ones(6, 6, dtype=torch.bool)
    matched = info_nce(a, a, every, scale)
    shuffled = info_nce(a, a.roll(1, dims=0), every, scale)
    assert matched < np.log(6) < shuffled
    # a masked row/column never competes: masking every negative but one is 2-way softmax
    one = torch.zeros(6, 6, dtype=torch.bool)
    one[0, 1] = one[1, 0] = True
    assert info_nce(a[:2], a[:2], one[:2, :2], scale) < np.log(2)
    with pytest.raises(TrainingError, match='no valid negative'):
        info_nce(a, a, torch.zeros(6, 6, dtype=torch.bool), scale)


def _contrastive(tiny_features, tmp_path, **overrides):
    calib, feats = tiny_features
    train, val = _split(feats)
    labels = make_labels(train, 1, 4)
    cfg = TrainConfig(**{'loss': 'contrastive', 'epochs': 2, 'steps_per_epoch': 3,
                         'batch_places': 12, 'neurons_per_step': 16, 'emd_weight': 0.5,
                         'pretrain_steps': 2, 'out_dir': str(tmp_path), **overrides})
    return ContrastiveTrainer(train, labels, val, calib, EncoderConfig(head_dim=8), cfg,
                              {'test': 1}, progress=False)


def test_contrastive_training_is_seeded_resumable_and_reports_the_quantile_bar(
        tiny_features, tmp_path):
    straight = _contrastive(tiny_features, tmp_path / 'a').run()
    again = _contrastive(tiny_features, tmp_path / 'b').run()
    assert [h['loss'] for h in straight.history] == [h['loss'] for h in again.history]
    assert all(np.isfinite(h['loss']) for h in straight.history[1:])
    assert len({h['quantile_r1'] for h in straight.history}) == 1  # a fixed reference
    _contrastive(tiny_features, tmp_path / 'c', epochs=1).run()
    resumed = _contrastive(tiny_features, tmp_path / 'c').run(resume=True)
    assert (EncoderCheckpoint.load(resumed.last_path).encoder_id
            == EncoderCheckpoint.load(straight.last_path).encoder_id)


def test_patience_stops_when_validation_stops_improving(tiny_features, tmp_path):
    # a learning rate this small cannot move validation recall: no epoch beats epoch 0
    result = _contrastive(tiny_features, tmp_path, epochs=10, lr=1e-12, pretrain_steps=0,
                          patience=2).run()
    assert result.epochs_done == 2 and 'patience' in result.stop_reason
    assert EncoderCheckpoint.load(result.best_path).info['epoch'] == 0


def test_collapse_stops_training_with_the_reason(tiny_features, tmp_path):
    trainer = _contrastive(tiny_features, tmp_path)
    with torch.no_grad():  # every histogram gets the same code: the collapse to detect
        for lin in trainer.encoder.linears:
            lin.weight.zero_()
        trainer.encoder.linears[-1].bias.fill_(1.0)
    result = trainer.run()
    assert result.stop_reason.startswith('collapse at epoch 1, step 0')


def test_training_curve_is_a_png(tmp_path):
    history = [{'epoch': 0, 'loss': None, 'codes_r1': 0.1, 'quantile_r1': 0.1},
               {'epoch': 1, 'loss': 4.0, 'codes_r1': 0.2, 'head_r1': 0.1, 'quantile_r1': 0.1}]
    path = plot_history(history, tmp_path / 'curve.png')
    assert path.read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'


# -- CLI ---------------------------------------------------------------------------------
def test_cli_trains_from_yaml(nordland_small, tmp_path, capsys):
    cfg = {'backbone': {'kind': 'tiny-random'}, 'vdna': {'bins': 16, 'seq_len': 5},
           'encoder': {'head_dim': 8},
           'train': {'traverses': [str(nordland_small / 'summer'), str(nordland_small / 'winter')],
                     'split_after': 'images-00500.png', 'cache_dir': str(tmp_path / 'cache'),
                     'out_dir': str(tmp_path / 'run'), 'epochs': 1, 'cache_queries': 20,
                     'cache_negatives': 40, 'refresh_every': 10, 'triplets_per_epoch': 12,
                     'neg_frames': 4}}
    path = tmp_path / 'train.yaml'
    path.write_text(yaml.safe_dump(cfg))
    save = tmp_path / 'best_copy.pt'
    assert train_cli.main(['--config', str(path), '--save', str(save), '--no-progress']) == 0
    out = capsys.readouterr().out
    assert 'completed 1 epochs' in out and save.exists()
    assert (tmp_path / 'run' / 'curve.png').exists()
    ckpt = EncoderCheckpoint.load(save)
    assert ckpt.training_data['split_after'] == 'images-00500.png'
    assert (tmp_path / 'run' / 'calibration.pt').exists()


def test_cli_reports_bad_configs(tmp_path, capsys):
    path = tmp_path / 'train.yaml'
    path.write_text(yaml.safe_dump({'train': {'traverses': ['only-one']}}))
    assert train_cli.main(['--config', str(path)]) == 1
    assert 'ERROR: train.traverses' in capsys.readouterr().err
    path.write_text(yaml.safe_dump({'train': {'loss_on': 'nowhere'}}))
    assert train_cli.main(['--config', str(path), '--traverses', 'a', 'b']) == 1
    assert 'ERROR:' in capsys.readouterr().err


def test_frame_range_and_split_errors():
    feats = _synthetic(10)
    assert len(frame_range(feats, 2, 5)) == 3
    with pytest.raises(DatasetError, match='outside the traverse'):
        frame_range(feats, 5, 20)
    with pytest.raises(DatasetError, match="'nope.png' is not in"):
        split_at_name(feats, 'nope.png')

"""The cascade's dense stage: 64x32 Nordland windows, map files, the decision, the live runner."""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path

from conftest import require_shared
import numpy as np
import pytest
import torch

from vdna_pr_ros.artefacts import load_artefact, save_artefact, tensors_checksum
from vdna_pr_ros.backbones import build_backbone
from vdna_pr_ros.config import BackboneConfig, config_from_dict, VdnaConfig, VerifyConfig
from vdna_pr_ros.errors import ArtefactFormatError, ConfigError
from vdna_pr_ros.io.images import read_image_file
from vdna_pr_ros.maps import MapDatabase
from vdna_pr_ros.maps.local_features import GridDescriptors, LocalFeatures
from vdna_pr_ros.maps.map_file import MAP_FORMAT_VERSION, MAP_KIND
from vdna_pr_ros.matching.decision import (
    ClosureCalibration, decide, loop_closure, verification_closes)
from vdna_pr_ros.pipeline.live import LivePipeline
from vdna_pr_ros.pipeline.run_records import Frame
from vdna_pr_ros.pipeline.runner import LiveRunner
from vdna_pr_ros.vdna.calibration import calibrate
from vdna_pr_ros.verification import (
    FeatureExtractor, NOT_VERIFIABLE, QueryFrames, REJECTED, VERIFIED, Verifier)
from vdna_pr_ros.verification.dense_describer import DenseDescriber, resolve_layer

#: First frame of the Nordland validation part (the results table's --query-start).
VAL = 1904
#: Validation windows (offsets from VAL) whose rank 1 the dense stage verified in the
#: results table's run, and the distance of the far window each is also tried against.
TRUE_WINDOWS, FAR = (30, 33, 127, 170), 150
L = 5
T0 = 1_600_000_000 * 1_000_000_000
PERIOD = 100_000_000


@pytest.fixture(scope='module')
def nordland():
    """Sorted frame paths of both seasons."""
    root = require_shared('data', 'nordland_64x32')
    return {s: sorted((root / s).iterdir()) for s in ('summer', 'winter')}


@pytest.fixture(scope='module')
def stage():
    """Return the real MobileNetV2 (default layers), the config, describer and extractor."""
    model = require_shared('models', 'mobilenet_v2_1.0_224.onnx')
    backbone = build_backbone(BackboneConfig(kind='onnx', weights=str(model), threads=1))
    cfg = resolve_layer(VerifyConfig(), backbone.layer_names)
    assert cfg.dense_layer == backbone.layer_names[0] == 'expanded_conv_12/expand'
    return (backbone, cfg, DenseDescriber.from_config(cfg, backbone.layer_names, backbone),
            FeatureExtractor.from_config(cfg))


def window(stage, paths: list[Path], start: int) -> list[LocalFeatures]:
    """Features of frames ``start .. start + L - 1``, newest first (each with its grid)."""
    _, _, describer, extractor = stage
    out = []
    for path in paths[start:start + L][::-1]:
        rgb = read_image_file(path)
        out.append(describer.join(extractor, extractor.extract(rgb), rgb))
    return out


def verify(cfg: VerifyConfig, query: list, candidates: list[list]) -> list:
    """Verify ``candidates`` (each its L map frames, newest first) against a query window."""
    frames = QueryFrames.from_features(list(enumerate(query)))
    return Verifier(cfg).verify(frames, range(len(candidates)),
                                # each map frame its own entry number (the pair memo's key)
                                lambda c, n: [(100 * c + k, f) for k, f in
                                              enumerate(candidates[c])][:n], budget_ms=0)


def test_tiny_frames_verify_on_dense_grids_and_far_places_do_not(stage, nordland):
    _, cfg, _, _ = stage
    cfg = dataclasses.replace(cfg, stop_at_verified=False)
    true_ok, far_ok, far_strict = 0, 0, 0
    for q in TRUE_WINDOWS:
        query = window(stage, nordland['winter'], VAL + q)
        assert all(len(f) == 0 and f.dense is not None and len(f.dense) > 50 for f in query)
        true, far = (window(stage, nordland['summer'], VAL + q + d) for d in (0, FAR))
        results = [verify(cfg, query, [cand])[0] for cand in (true, far)]
        assert all(r.verifier == 'dense' for r in results)
        true_ok += results[0].status == VERIFIED
        far_ok += results[1].status == VERIFIED
        if results[0].verified:  # the newest agreeing pair is reported
            assert results[0].inliers >= cfg.dense_min_inliers_coarse
        # the decision reads rank 1: the dense stage leaves rank 2 (verify.dense_top_k 1)
        assert verify(cfg, query, [far, true])[1].status == NOT_VERIFIABLE
        strict = dataclasses.replace(cfg, dense_min_pairs=3)
        far_strict += verify(strict, query, [far])[0].status == VERIFIED
    # one agreeing pair verifies every true window but also a far one: why the dense stage
    # only corroborates the ratio fallback (matching.decision); three pairs reject them all
    assert true_ok >= 3 and far_ok <= 2 and far_strict == 0, (true_ok, far_ok, far_strict)
    # one agreeing pair is not enough when dense_min_pairs asks for more than the window has
    query = window(stage, nordland['winter'], VAL + TRUE_WINDOWS[0])
    true = window(stage, nordland['summer'], VAL + TRUE_WINDOWS[0])
    strict = verify(dataclasses.replace(cfg, dense_min_pairs=L + 1), query, [true])[0]
    assert strict.status == REJECTED and strict.verifier == 'dense'
    off = verify(dataclasses.replace(cfg, dense='off'), query, [true])[0]
    assert off.status == NOT_VERIFIABLE  # the ratio fallback decides, as before


def test_the_dense_layer_must_be_the_backbones(stage):
    backbone = stage[0]
    with pytest.raises(ConfigError, match='not one of the backbone'):
        resolve_layer(VerifyConfig(dense_layer='Conv_9'), backbone.layer_names)
    assert DenseDescriber.from_config(VerifyConfig(dense='off'), backbone.layer_names) is None
    with pytest.raises(ConfigError, match='dense_dims'):
        DenseDescriber('x', dims=600).features(np.ones((576, 196), np.float32), (64, 32))


def grid(seed: int, dims: int = 8) -> GridDescriptors:
    """Return a random 4 x 5 grid with every cell kept but one."""
    rng = np.random.default_rng(seed)
    cells = np.delete(np.arange(20), seed % 20)
    return GridDescriptors(rng.normal(size=(19, dims)).astype(np.float16), cells, (4, 5))


def test_dense_grids_round_trip_through_the_map_file(tmp_path):
    db = MapDatabase(4, 2, {'method': 'test'})
    idx = np.arange(3)[:, None] + np.arange(2)[None, :]
    db.extend(np.zeros((3, 4), np.float32), idx * 10, frame_indices=idx)
    info = FeatureExtractor(dense={'dense_layer': 'a', 'dense_dims': 8}).describe()
    empty = FeatureExtractor().extract(np.zeros((32, 64, 3), np.uint8))
    db.attach_local_features(info, {0: dataclasses.replace(empty, dense=grid(0)),
                                    2: dataclasses.replace(empty, dense=grid(2))})
    db.save(tmp_path / 'm.pt')
    store = MapDatabase.load(tmp_path / 'm.pt').local_features
    assert store.info['dense_layer'] == 'a' and store.get(1) is None
    for j in (0, 2):
        got, want = store.get(j).dense, grid(j)
        np.testing.assert_array_equal(got.descriptors, want.descriptors)
        np.testing.assert_array_equal(got.cells, want.cells)
        assert got.grid == (4, 5) and store.get(j).size == (64, 32)
    meta, tensors = load_artefact(tmp_path / 'm.pt', MAP_KIND, MAP_FORMAT_VERSION)
    # a map written before dense grids (store version 1) reads as a map without any
    old = {k: v for k, v in tensors.items() if not k.startswith('lf_dense_')}
    meta['local_features'] = {**meta['local_features'], 'store_version': 1}
    meta['checksum'] = tensors_checksum(old)
    save_artefact(tmp_path / 'v1.pt', MAP_KIND, MAP_FORMAT_VERSION, meta, old)
    assert MapDatabase.load(tmp_path / 'v1.pt').local_features.get(0).dense is None
    broken = {k: v for k, v in tensors.items() if k != 'lf_dense_cells'}
    broken['lf_dense_grids'] = torch.zeros((2, 2), dtype=torch.int16)
    meta['checksum'] = tensors_checksum(broken)
    save_artefact(tmp_path / 'bad.pt', MAP_KIND, MAP_FORMAT_VERSION, meta, broken)
    with pytest.raises(ArtefactFormatError, match='dense grid arrays incomplete'):
        MapDatabase.load(tmp_path / 'bad.pt')


def test_a_verified_candidate_closes_without_the_sequence_acceptance():
    rejected_by_sequence = {'sequence': False, 'distance': 0.1, 'origin': 'map', 'gate': 0.0,
                            'verification': VERIFIED, 'verifier': 'orb'}
    closed = decide(**rejected_by_sequence, verified_alone=True)
    assert (closed.accepted, closed.loop_closure, closed.decided_by, closed.verifier) == (
        False, True, 'verification', 'orb')
    assert not decide(**rejected_by_sequence).loop_closure  # verify.close_unaccepted off
    gated = decide(**{**rejected_by_sequence, 'gate': 0.05}, verified_alone=True)
    assert not gated.loop_closure and gated.decided_by == 'distance'  # the gate still holds
    unverified = decide(**{**rejected_by_sequence, 'verification': REJECTED},
                        verified_alone=True)
    assert not unverified.loop_closure
    store = decide(None, 0.1, 'store', 0.0, VERIFIED, verified_alone=True)
    assert not store.loop_closure  # no sequence evidence: only the distance gate admits it
    dense = decide(**{**rejected_by_sequence, 'verifier': 'dense'}, verified_alone=True)
    assert not dense.loop_closure  # the dense stage never closes alone


def test_the_dense_stage_corroborates_the_ratio_fallback():
    calibration = ClosureCalibration(0.964)
    accepted = {'sequence': True, 'distance': 0.1, 'origin': 'map', 'gate': 0.0,
                'calibration': calibration}
    closed = decide(**accepted, verification=VERIFIED, ratio=0.95, verifier='dense')
    assert (closed.loop_closure, closed.decided_by, closed.verifier) == (
        True, 'sequence_fallback', 'dense')
    loose = decide(**accepted, verification=VERIFIED, ratio=0.97, verifier='dense')
    assert not loose.loop_closure  # verified, but the ratio is outside the fallback
    vetoed = decide(**accepted, verification=REJECTED, ratio=0.95, verifier='dense')
    assert (vetoed.loop_closure, vetoed.decided_by) == (False, 'verification')
    alone = decide(**accepted, verification=NOT_VERIFIABLE, ratio=0.95)
    assert alone.loop_closure and alone.decided_by == 'sequence_fallback'  # dense off
    closes, by_fallback = verification_closes(
        np.array([VERIFIED, VERIFIED, VERIFIED, REJECTED]), np.array([0.95, 0.97, 0.97, 0.9]),
        0.964, np.array(['dense', 'dense', 'orb', 'dense']))
    assert closes.tolist() == [True, False, True, False]
    assert by_fallback.tolist() == [True, False, False, False]


def test_loop_closure_flags():
    flags = loop_closure(np.array([True, False, False]), np.array([True, False, True]),
                         np.array([False, False, True]))
    assert flags.tolist() == [True, False, True]


def test_the_live_runner_closes_a_64x32_revisit_on_dense_grids(nordland, tmp_path):
    """One stream: 60 summer frames, then the same 60 places in winter (online mode)."""
    model = require_shared('models', 'mobilenet_v2_1.0_224.onnx')
    start = VAL + 120
    paths = nordland['summer'][start:start + 60] + nordland['winter'][start:start + 60]
    backbone_cfg = {'kind': 'onnx', 'weights': str(model), 'threads': 1}
    # calibrated on training-part frames (never on what is scored)
    calib = tmp_path / 'calib.pt'
    calibrate(build_backbone(BackboneConfig(**backbone_cfg)),
              [[read_image_file(p) for p in nordland['summer'][1424:1484]]],
              bins=VdnaConfig().bins, source='nordland training part').save(calib)
    cfg = config_from_dict({
        'backbone': backbone_cfg, 'vdna': {'calibration': str(calib)},
        'verify': {'budget_ms': 0.0},
        'node': {'online': True, 'exclude_recent_s': 3.0}})
    outputs: list = []
    runner = LiveRunner(LivePipeline(cfg), outputs.append, logging.getLogger('test'),
                        threaded=False)
    runner.start()
    for i, path in enumerate(paths):
        runner.submit(Frame(read_image_file(path), T0 + i * PERIOD, 'camera'))
    assert runner.close() == 0
    closures, dense_checked = [], 0
    for out in outputs:
        best = out.result.candidates[0] if out.result.candidates else None
        dense_checked += bool(best) and best['verification']['verifier'] == 'dense'
        if out.result.closure.loop_closure:
            # the query's newest frame (winter index) against the entry's newest (summer)
            query_frame = (out.result.stamp_ns - T0) // PERIOD - 60
            closures.append((query_frame, (best['stamp_ns'] - T0) // PERIOD,
                             out.result.closure))
    assert dense_checked >= 30  # every 64x32 window's rank 1 went through the dense stage
    assert len(closures) >= 3, closures
    assert all(c.verifier == 'dense' and c.decided_by == 'sequence_fallback'
               for _, _, c in closures)
    assert all(abs(q - m) <= 2 for q, m, _ in closures), [(q, m) for q, m, _ in closures]

"""ONNX and tiny-random backbones: real MobileNetV2 layers, shapes, preprocessing, errors."""

from __future__ import annotations

from conftest import require_shared
import numpy as np
import pytest

from vdna_pr_ros.backbones import build_backbone
from vdna_pr_ros.backbones.onnx_backbone import MOBILENET_V2_LAYERS
from vdna_pr_ros.config import BackboneConfig
from vdna_pr_ros.errors import BackboneError
from vdna_pr_ros.io.images import read_image_file


def test_mobilenet_default_layers_are_the_last_eleven_relu6(mobilenet_path):
    backbone = build_backbone(f'onnx:{mobilenet_path}')
    assert backbone.layer_names == MOBILENET_V2_LAYERS
    assert backbone.n_neurons == 9344
    img = read_image_file(require_shared('data', 'gardens_point', 'day_left', 'Image000.jpg'))
    layers = backbone.forward([img, img[:100, :50].copy()])
    assert [a.shape[2] for a in layers] == [196, 196, 196] + [49] * 8
    assert all(a.shape[0] == 2 for a in layers)
    # ReLU6 outputs live in [0, 6]
    assert min(float(a.min()) for a in layers) >= 0
    assert max(float(a.max()) for a in layers) <= 6.0001
    assert backbone.backbone_id.startswith('onnx:mobilenet_v2_1.0_224@ca4f336d937d')


def test_mobilenet_classifies_a_real_photo_consistently(mobilenet_path):
    """Same image twice in a batch gives the same activations (batch independence)."""
    backbone = build_backbone(BackboneConfig(kind='onnx', weights=str(mobilenet_path),
                                             layers=['Conv_1']))
    img = read_image_file(require_shared('data', 'gardens_point', 'day_right', 'Image010.jpg'))
    a, = backbone.forward([img, img])
    assert np.allclose(a[0].numpy(), a[1].numpy(), atol=1e-5)
    assert a.shape == (2, 1280, 49)


def test_onnx_errors(tmp_path, mobilenet_path):
    with pytest.raises(BackboneError, match='does not exist; pass --backbone onnx:'):
        build_backbone(f'onnx:{tmp_path / "missing.onnx"}')
    junk = tmp_path / 'junk.onnx'
    junk.write_bytes(b'not onnx at all')
    with pytest.raises(BackboneError, match='is not a loadable ONNX model'):
        build_backbone(f'onnx:{junk}')
    with pytest.raises(BackboneError, match=r"no output tensor\(s\) \['nope'\]; available"):
        build_backbone(BackboneConfig(kind='onnx', weights=str(mobilenet_path), layers=['nope']))
    with pytest.raises(BackboneError, match="unknown backbone kind 'vgg'; choose one of"):
        build_backbone('vgg:x')


def test_backbone_rejects_bad_image_arrays():
    backbone = build_backbone('tiny-random')
    with pytest.raises(ValueError, match='expected an H x W x 3 RGB array'):
        backbone.forward([np.zeros((8, 8), np.uint8)])
    with pytest.raises(ValueError, match='expected dtype uint8, got uint16'):
        backbone.forward([np.zeros((8, 8, 3), np.uint16)])
    with pytest.raises(ValueError, match='empty batch'):
        backbone.forward([])


def test_tiny_random_is_labelled_and_deterministic():
    a, b = build_backbone('tiny-random'), build_backbone('tiny-random')
    assert a.backbone_id.startswith('tiny-random:')
    img = np.full((20, 30, 3), 128, np.uint8)
    assert all(np.array_equal(x.numpy(), y.numpy())
               for x, y in zip(a.forward([img]), b.forward([img])))

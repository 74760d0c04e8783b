"""
Backbones behind one factory: ``build_backbone(BackboneConfig)``.

Kinds: ``onnx`` (any ONNX graph; the shared MobileNetV2), ``dinov2`` (HF folder / hub id or the
official facebookresearch .pth), ``tiny-random`` (tests only).
"""

from __future__ import annotations

from vdna_pr_ros.backbones.base import Backbone
from vdna_pr_ros.config import BackboneConfig
from vdna_pr_ros.errors import BackboneError

__all__ = ['Backbone', 'BACKBONE_KINDS', 'build_backbone']


def _onnx(cfg: BackboneConfig) -> Backbone:
    from vdna_pr_ros.backbones.onnx_backbone import OnnxBackbone
    return OnnxBackbone(cfg.weights, layers=cfg.layers or None, image_size=cfg.image_size,
                        threads=cfg.threads)


def _dinov2(cfg: BackboneConfig) -> Backbone:
    from vdna_pr_ros.backbones.dinov2 import Dinov2Backbone
    return Dinov2Backbone(cfg.weights, arch=cfg.arch, layers=cfg.layers or None,
                          image_size=cfg.image_size, threads=cfg.threads)


def _tiny(cfg: BackboneConfig) -> Backbone:
    from vdna_pr_ros.backbones.tiny_random import TinyRandomBackbone
    seed = int(cfg.weights) if cfg.weights.isdigit() else 0
    return TinyRandomBackbone(seed=seed, layers=cfg.layers or None)


BACKBONE_KINDS = {'onnx': _onnx, 'dinov2': _dinov2, 'tiny-random': _tiny}


def build_backbone(cfg: BackboneConfig | str) -> Backbone:
    """Build the backbone a config (or a ``kind:weights`` string) describes."""
    if isinstance(cfg, str):
        cfg = BackboneConfig.from_spec(cfg)
    if cfg.threads:
        import torch
        torch.set_num_threads(cfg.threads)
    try:
        builder = BACKBONE_KINDS[cfg.kind]
    except KeyError:
        raise BackboneError(
            f'unknown backbone kind {cfg.kind!r}; choose one of {sorted(BACKBONE_KINDS)} '
            '(e.g. onnx:path/model.onnx, dinov2:facebook/dinov2-base, tiny-random)') from None
    return builder(cfg)

"""
Per-neuron activation ranges: the frame of reference every histogram is binned in.

Histograms are only comparable when binned with the same calibration, so every artefact that
holds histograms or descriptors records :attr:`Calibration.calibration_id` and checks it.
"""

from __future__ import annotations

from dataclasses import dataclass
import hashlib
from typing import Iterable, Sequence

import numpy as np
import torch

from vdna_pr_ros.artefacts import load_artefact, require_match, save_artefact
from vdna_pr_ros.backbones.base import Backbone
from vdna_pr_ros.errors import ActivationError, DatasetError

CALIBRATION_KIND = 'calibration'
CALIBRATION_VERSION = 1
#: Smallest range width; dead neurons (constant output) would otherwise divide by zero.
MIN_WIDTH = 1e-6


@dataclass
class Calibration:
    """Per-neuron [lo, hi] ranges over the concatenated neurons of a backbone's layers."""

    backbone_id: str
    layer_names: tuple[str, ...]
    neurons_per_layer: tuple[int, ...]
    bins: int
    lo: torch.Tensor
    hi: torch.Tensor
    range_scale: float = 1.2
    n_images: int = 0
    source: str = ''

    @property
    def n_neurons(self) -> int:
        """Total neurons covered."""
        return int(self.lo.numel())

    @property
    def calibration_id(self) -> str:
        """Content hash of ranges, layers, bins and backbone: equal ids bin identically."""
        sha = hashlib.sha256()
        sha.update(f'{self.backbone_id}|{self.layer_names}|{self.bins}'.encode())
        sha.update(self.lo.numpy().astype(np.float32).tobytes())
        sha.update(self.hi.numpy().astype(np.float32).tobytes())
        return sha.hexdigest()[:16]

    def check_backbone(self, backbone: Backbone) -> None:
        """Fail loudly when this calibration was measured on another backbone or layer list."""
        hint = 'recalibrate with vdna-pr-calibrate for this backbone and layer list'
        require_match('backbone', self.backbone_id, backbone.backbone_id, hint)
        require_match('layer list', tuple(self.layer_names), tuple(backbone.layer_names), hint)

    def meta(self) -> dict:
        """Compatibility metadata recorded by artefacts built on this calibration."""
        return {'backbone_id': self.backbone_id, 'layer_names': list(self.layer_names),
                'neurons_per_layer': list(self.neurons_per_layer), 'bins': self.bins,
                'calibration_id': self.calibration_id}

    def save(self, path) -> None:
        """Write atomically as a versioned artefact."""
        meta = {'backbone_id': self.backbone_id, 'layer_names': list(self.layer_names),
                'neurons_per_layer': list(self.neurons_per_layer), 'bins': self.bins,
                'range_scale': self.range_scale, 'n_images': self.n_images, 'source': self.source,
                'calibration_id': self.calibration_id}
        save_artefact(path, CALIBRATION_KIND, CALIBRATION_VERSION, meta,
                      {'lo': self.lo.contiguous(), 'hi': self.hi.contiguous()})

    @classmethod
    def load(cls, path) -> 'Calibration':
        """Read a calibration written by :meth:`save`, verifying its content hash."""
        meta, tensors = load_artefact(path, CALIBRATION_KIND, CALIBRATION_VERSION)
        calib = cls(meta['backbone_id'], tuple(meta['layer_names']),
                    tuple(meta['neurons_per_layer']), int(meta['bins']), tensors['lo'],
                    tensors['hi'], float(meta['range_scale']), int(meta['n_images']),
                    meta['source'])
        require_match(f'calibration id of {path}', meta['calibration_id'], calib.calibration_id,
                      'the file is corrupt; recalibrate')
        return calib

    def with_bins(self, bins: int) -> 'Calibration':
        """Return the same ranges with another bin count."""
        return Calibration(self.backbone_id, self.layer_names, self.neurons_per_layer, bins,
                           self.lo, self.hi, self.range_scale, self.n_images, self.source)


def check_finite(layers: Sequence[torch.Tensor], names: Sequence[str]) -> None:
    """Raise :class:`ActivationError` naming the first layer with NaN or inf activations."""
    for name, act in zip(names, layers):
        if not torch.isfinite(act).all():
            bad = int((~torch.isfinite(act)).sum())
            raise ActivationError(f'layer {name!r}: {bad} NaN/inf activation(s); the input or '
                                  'the backbone weights are broken')


def expand_range(mins: torch.Tensor, maxs: torch.Tensor, scale: float):
    """
    Widen [min, max] by ``scale`` about its midpoint.

    Scaling min and max themselves by 1.2 (the literal VDNA convention) would shrink the range
    when min > 0; widening about the midpoint gives the same 20 % head-room on both sides.
    """
    mid, half = (maxs + mins) / 2, (maxs - mins) / 2 * scale
    half = torch.clamp(half, min=MIN_WIDTH / 2)
    return mid - half, mid + half


def calibrate(backbone: Backbone, batches: Iterable[Sequence[np.ndarray]], bins: int,
              range_scale: float = 1.2, source: str = '') -> Calibration:
    """Measure per-neuron min/max over image batches, widened by ``range_scale``."""
    mins = maxs = None
    n_images = 0
    for images in batches:
        layers = backbone.forward(images)
        check_finite(layers, backbone.layer_names)
        lo = torch.cat([a.amin(dim=(0, 2)) for a in layers])
        hi = torch.cat([a.amax(dim=(0, 2)) for a in layers])
        mins = lo if mins is None else torch.minimum(mins, lo)
        maxs = hi if maxs is None else torch.maximum(maxs, hi)
        n_images += len(images)
    if mins is None:
        raise DatasetError(f'cannot calibrate on {source or "the source"}: it holds no images')
    lo, hi = expand_range(mins, maxs, range_scale)
    return Calibration(backbone.backbone_id, tuple(backbone.layer_names),
                       tuple(backbone.neurons_per_layer), int(bins), lo.float(), hi.float(),
                       range_scale, n_images, source)

"""
Dense features of live and map frames from one layer the backbone computes anyway.

The cascade's dense stage (``verify.dense``) needs each frame's grid descriptors. The node
already runs the backbone on every frame for its VDNA, so :class:`DenseDescriber` takes the
``verify.dense_layer`` map out of that pass (no extra network pass) and makes its
:class:`~.dense.DenseFeatures`, the channels optionally projected to ``verify.dense_dims`` by
a fixed random orthonormal matrix (seeded: map and queries must project alike), in the form a
map stores (:class:`~vdna_pr_ros.maps.local_features.GridDescriptors`). Only frames too small
for local features get one (:meth:`DenseDescriber.wanted`): the dense stage runs on no
other pair, and a grid costs 226 kB per map entry with all 576 channels. The offline
tools, which read frames again to extract local features, run the backbone on them
(:meth:`DenseDescriber.extract`). The layer and the projection are part of what a map's stored
features fix (``FeatureExtractor.describe`` records them, checked like the extractor's).
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import numpy as np

from vdna_pr_ros.errors import ConfigError
from vdna_pr_ros.maps.local_features import GridDescriptors, LocalFeatures
from vdna_pr_ros.verification.dense import dense_features, grid_maps
from vdna_pr_ros.verification.features import FeatureExtractor

#: Seed of the channel projection (fixed: a map's entries and its queries must agree).
PROJECTION_SEED = 0


def projection(channels: int, dims: int, seed: int = PROJECTION_SEED) -> np.ndarray:
    """Return a fixed (channels, dims) float32 matrix with orthonormal columns."""
    if not 0 < dims <= channels:
        raise ConfigError(f"verify.dense_dims {dims} must be in 1..{channels} (the layer's "
                          f'channels) or 0 for all')
    q, _ = np.linalg.qr(np.random.default_rng(seed).standard_normal((channels, dims)))
    return q.astype(np.float32)


class DenseDescriber:
    """One backbone layer's grid as dense features (see the module docstring)."""

    def __init__(self, layer: str, dims: int = 0, backbone=None) -> None:
        """Describe ``layer``'s grids (``dims`` 0: all channels); ``backbone`` for extract()."""
        self.layer, self.dims, self.backbone = str(layer), int(dims), backbone
        self._proj: np.ndarray | None = None

    @classmethod
    def from_config(cls, cfg, layer_names: Sequence[str],
                    backbone=None) -> 'DenseDescriber | None':
        """Build from a VerifyConfig for a backbone's layers; None when ``verify.dense`` is off."""
        cfg = resolve_layer(cfg, layer_names)
        if cfg.dense == 'off' or not cfg.enabled or cfg.features == 'none':
            return None
        return cls(cfg.dense_layer, cfg.dense_dims, backbone)

    @staticmethod
    def wanted(extractor: FeatureExtractor, size: tuple[int, int]) -> bool:
        """Whether a frame of ``size`` needs a dense grid: too small for local features."""
        return not extractor.verifiable(*size)

    def features(self, activation, size: tuple[int, int]) -> GridDescriptors | None:
        """
        Dense features of one frame from its (C, P) activations of the layer.

        ``size``: the frame's (width, height). None when the P positions form no square grid
        (a layer that is not a spatial map).
        """
        flat = np.asarray(activation, np.float32)[None]
        try:
            chw = grid_maps(flat)[0]
        except ValueError:
            return None
        if self.dims:
            if self._proj is None or self._proj.shape[0] != chw.shape[0]:
                self._proj = projection(chw.shape[0], self.dims)
            chw = np.einsum('chw,cd->dhw', chw, self._proj)
        feats = dense_features(chw, size)
        return GridDescriptors(feats.descriptors.astype(np.float16), feats.cells, feats.grid)

    def from_layers(self, layers: Sequence, layer_names: Sequence[str],
                    sizes: Sequence[tuple[int, int]]) -> list[GridDescriptors | None]:
        """Dense features of a batch from ``Backbone.forward``'s layers (one per frame)."""
        act = np.asarray(layers[list(layer_names).index(self.layer)], np.float32)
        return [self.features(act[b], sizes[b]) for b in range(len(sizes))]

    def extract(self, rgb: np.ndarray) -> GridDescriptors | None:
        """Run the backbone on one RGB frame and describe it (the offline tools)."""
        if self.backbone is None:
            raise ValueError('DenseDescriber.extract needs the backbone it was built with')
        layers = self.backbone.forward([rgb])
        return self.from_layers(layers, self.backbone.layer_names,
                                [(rgb.shape[1], rgb.shape[0])])[0]

    def join(self, extractor: FeatureExtractor, features: LocalFeatures,
             rgb: np.ndarray) -> LocalFeatures:
        """Return ``features`` with the frame's grid when it needs one (offline tools)."""
        if not self.wanted(extractor, features.size):
            return features
        return dataclasses.replace(features, dense=self.extract(rgb))


def resolve_layer(cfg, layer_names: Sequence[str]):
    """
    Return a VerifyConfig with ``dense_layer`` named: the backbone's first layer when empty.

    Unchanged when the dense stage is off. ConfigError when the layer is not the backbone's.
    """
    if cfg.dense == 'off':
        return cfg
    names = list(layer_names)
    layer = cfg.dense_layer or (names[0] if names else '')
    if layer not in names:
        raise ConfigError(f"verify.dense_layer {layer!r} is not one of the backbone's "
                          f'layers {names}; name one of them or leave it empty (the first)')
    return dataclasses.replace(cfg, dense_layer=layer)

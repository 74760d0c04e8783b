"""
The one small interface every backbone implements.

A backbone takes a batch of RGB uint8 images (H x W x 3 numpy arrays, any size), owns its
preprocessing, and returns the activations of its named layers, one float32 tensor per layer
shaped (batch, neurons, positions).
"""

from __future__ import annotations

import abc
from typing import Sequence

import numpy as np
import torch


class Backbone(abc.ABC):
    """A frozen feature extractor exposing the activations of named layers."""

    #: Stable identifier of architecture + weights; artefacts record it to check compatibility.
    backbone_id: str
    #: Names of the layers returned by :meth:`forward`, in order.
    layer_names: tuple[str, ...]
    #: Neurons (channels) of each returned layer, in order.
    neurons_per_layer: tuple[int, ...]

    @property
    def n_neurons(self) -> int:
        """Total neurons over all returned layers."""
        return int(sum(self.neurons_per_layer))

    def layer_offsets(self) -> dict[str, tuple[int, int]]:
        """Map each layer name to its [start, stop) slice in the concatenated neuron axis."""
        offsets, start = {}, 0
        for name, count in zip(self.layer_names, self.neurons_per_layer):
            offsets[name] = (start, start + count)
            start += count
        return offsets

    @abc.abstractmethod
    def forward(self, images: Sequence[np.ndarray]) -> list[torch.Tensor]:
        """Return one (batch, neurons, positions) float32 tensor per layer in ``layer_names``."""

    def describe(self) -> dict:
        """Return a JSON-able description recorded in artefacts."""
        return {
            'backbone_id': self.backbone_id,
            'layer_names': list(self.layer_names),
            'neurons_per_layer': list(self.neurons_per_layer),
        }


def check_images(images: Sequence[np.ndarray]) -> None:
    """Reject anything that is not a non-empty batch of H x W x 3 uint8 arrays."""
    if len(images) == 0:
        raise ValueError('expected at least one image, got an empty batch')
    for i, img in enumerate(images):
        if not isinstance(img, np.ndarray) or img.ndim != 3 or img.shape[2] != 3:
            shape = getattr(img, 'shape', type(img).__name__)
            raise ValueError(f'image {i}: expected an H x W x 3 RGB array, got {shape}')
        if img.dtype != np.uint8:
            raise ValueError(f'image {i}: expected dtype uint8, got {img.dtype}')
        if img.shape[0] == 0 or img.shape[1] == 0:
            raise ValueError(f'image {i}: zero-size image {img.shape}')

"""A tiny randomly initialised CNN for fast unit tests. Its features mean nothing."""

from __future__ import annotations

from typing import Sequence

import cv2
import numpy as np
import torch
from torch import nn

from vdna_pr_ros.backbones.base import Backbone, check_images


class TinyRandomBackbone(Backbone):
    """Three random conv layers (8, 16, 32 channels); for tests only, never for results."""

    def __init__(self, seed: int = 0, image_size: int = 32, widths: Sequence[int] = (8, 16, 32),
                 layers: Sequence[str] | None = None) -> None:
        gen = torch.Generator().manual_seed(seed)
        convs, c_in = [], 3
        for width in widths:
            conv = nn.Conv2d(c_in, width, 3, stride=2, padding=1)
            with torch.no_grad():
                conv.weight.copy_(torch.randn(conv.weight.shape, generator=gen) * 0.3)
                conv.bias.copy_(torch.randn(conv.bias.shape, generator=gen) * 0.1)
            convs.append(conv)
            c_in = width
        self._convs = nn.ModuleList(convs).eval()
        names = [f'conv{i + 1}' for i in range(len(widths))]
        wanted = list(layers) if layers else names
        unknown = [name for name in wanted if name not in names]
        if unknown:
            from vdna_pr_ros.errors import BackboneError
            raise BackboneError(f'tiny-random has no layer(s) {unknown}; layers: {names}')
        self._keep = [names.index(name) for name in wanted]
        self.layer_names = tuple(wanted)
        self.neurons_per_layer = tuple(int(widths[i]) for i in self._keep)
        self.image_size = int(image_size)
        self.backbone_id = f'tiny-random:seed{seed}-{"x".join(map(str, widths))}'

    def forward(self, images: Sequence[np.ndarray]) -> list[torch.Tensor]:
        """Return one (batch, channels, positions) tensor per kept conv layer."""
        check_images(images)
        size = (self.image_size, self.image_size)
        batch = np.stack([cv2.resize(img, size, interpolation=cv2.INTER_AREA) for img in images])
        x = torch.from_numpy(batch).permute(0, 3, 1, 2).float() / 127.5 - 1.0
        outs = []
        with torch.inference_mode():
            for conv in self._convs:
                x = torch.relu(conv(x))
                outs.append(x.flatten(2))
        return [outs[i].clone() for i in self._keep]

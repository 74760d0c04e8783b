"""
Any ONNX graph as a backbone: named intermediate tensors are read as layers.

Conv feature maps (batch, channels, H, W) give neurons = channels and positions = H x W;
token tensors (batch, tokens, dim) are transposed so that neurons = dim.
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np
import torch

from vdna_pr_ros.backbones.base import Backbone, check_images
from vdna_pr_ros.errors import BackboneError

#: Declared preprocessings: name -> (scale, offset, mean, std);
#: applied as ((x * scale + offset) - mean) / std.
PREPROCESSINGS = {
    # MobileNetV2 (TF-slim): RGB scaled to [-1, 1], no mean/std.
    'minus_one_one': (1 / 127.5, -1.0, (0.0, 0.0, 0.0), (1.0, 1.0, 1.0)),
    'imagenet': (1 / 255.0, 0.0, (0.485, 0.456, 0.406), (0.229, 0.224, 0.225)),
    'unit': (1 / 255.0, 0.0, (0.0, 0.0, 0.0), (1.0, 1.0, 1.0)),
}

#: The last 11 ReLU6 layers of the shared MobileNetV2 (9344 neurons), the default layer list.
MOBILENET_V2_LAYERS = (
    'expanded_conv_12/expand', 'expanded_conv_12/depthwise',
    'expanded_conv_13/expand', 'expanded_conv_13/depthwise',
    'expanded_conv_14/expand', 'expanded_conv_14/depthwise',
    'expanded_conv_15/expand', 'expanded_conv_15/depthwise',
    'expanded_conv_16/expand', 'expanded_conv_16/depthwise',
    'Conv_1',
)


def file_digest(path: Path, length: int = 12) -> str:
    """Return the first ``length`` hex digits of a file's sha256 (weights identity)."""
    sha = hashlib.sha256()
    with open(path, 'rb') as f:
        for chunk in iter(lambda: f.read(1 << 20), b''):
            sha.update(chunk)
    return sha.hexdigest()[:length]


class OnnxBackbone(Backbone):
    """Run an ONNX model with onnxruntime on the CPU and expose named tensors as layers."""

    def __init__(self, weights: str, layers: Sequence[str] | None = None, image_size: int = 224,
                 preprocessing: str = 'minus_one_one', threads: int = 0) -> None:
        import onnxruntime as ort  # heavy import kept out of module import

        path = Path(weights)
        if not weights or not path.is_file():
            raise BackboneError(
                f'ONNX model {weights!r} does not exist; pass --backbone '
                'onnx:<path/to/model.onnx> (the shared MobileNetV2 is '
                '../shared/models/mobilenet_v2_1.0_224.onnx)')
        if preprocessing not in PREPROCESSINGS:
            raise BackboneError(
                f'unknown preprocessing {preprocessing!r}; choose one of {sorted(PREPROCESSINGS)}')
        opts = ort.SessionOptions()
        if threads:
            opts.intra_op_num_threads = threads
        try:
            self._session = ort.InferenceSession(
                str(path), sess_options=opts, providers=['CPUExecutionProvider'])
        except Exception as err:  # onnxruntime raises its own untyped errors
            raise BackboneError(f'{str(path)!r} is not a loadable ONNX model: {err}') from err
        self._input = self._session.get_inputs()[0].name
        available = [o.name for o in self._session.get_outputs()]
        wanted = list(layers) if layers else self._default_layers(available)
        missing = [name for name in wanted if name not in available]
        if missing:
            raise BackboneError(
                f'{path.name} has no output tensor(s) {missing}; available outputs: {available}')
        self.layer_names = tuple(wanted)
        self.image_size = int(image_size)
        self.preprocessing = preprocessing
        self.backbone_id = f'onnx:{path.stem}@{file_digest(path)}'
        self.neurons_per_layer = self._probe_neurons()

    @staticmethod
    def _default_layers(available: list[str]) -> list[str]:
        if all(name in available for name in MOBILENET_V2_LAYERS):
            return list(MOBILENET_V2_LAYERS)
        raise BackboneError(
            'no layer list given and the model is not the shared MobileNetV2; pass layers '
            f'explicitly, chosen from {available}')

    def _probe_neurons(self) -> tuple[int, ...]:
        probe = np.zeros((self.image_size, self.image_size, 3), np.uint8)
        return tuple(int(a.shape[1]) for a in self.forward([probe]))

    def preprocess(self, images: Sequence[np.ndarray]) -> np.ndarray:
        """Resize (area) to image_size and apply the declared normalisation; NCHW float32."""
        check_images(images)
        scale, offset, mean, std = PREPROCESSINGS[self.preprocessing]
        size = (self.image_size, self.image_size)
        batch = np.stack([cv2.resize(img, size, interpolation=cv2.INTER_AREA) for img in images])
        x = batch.astype(np.float32) * scale + offset
        x = (x - np.asarray(mean, np.float32)) / np.asarray(std, np.float32)
        return np.ascontiguousarray(x.transpose(0, 3, 1, 2))

    def forward(self, images: Sequence[np.ndarray]) -> list[torch.Tensor]:
        """Return one (batch, channels, positions) tensor per layer."""
        outputs = self._session.run(list(self.layer_names), {self._input: self.preprocess(images)})
        layers = []
        for name, out in zip(self.layer_names, outputs):
            if out.ndim == 4:
                layers.append(torch.from_numpy(out.reshape(out.shape[0], out.shape[1], -1)))
            elif out.ndim == 3:
                layers.append(torch.from_numpy(np.ascontiguousarray(out.transpose(0, 2, 1))))
            else:
                raise BackboneError(
                    f'output {name!r} has shape {out.shape}: it has no spatial positions; '
                    'choose feature maps (N, C, H, W) or token tensors (N, T, D)')
        return layers

"""
Benchmark the neuron encoder E against one DINOv2 ViT-B/14 forward, side by side in one run.

Target (issue 3): encoding every neuron of one window (9216 ViT-B neurons: 12 blocks x 768)
costs <= 10 % of one ViT-B/14 forward at 224 px on this CPU. Also times the 9344 neurons of the
shared MobileNetV2's last 11 ReLU6 layers and, with --checkpoint, a trained E. The ViT-B has
random weights in the official layout (timing only; no pretrained weights are available here).

With --mobilenet (the shared ONNX), the node's own case (issue 11): the ``vdna-pr`` method
with the shipped E describing one window of 500-bin counts of all 9344 MobileNetV2 neurons
(pooling to E's bins, normalising, encoding), timed next to one MobileNetV2 forward of a 224 px
frame, and the quantile code of the same window for reference.

Usage: python bench/bench_encoder.py [--bins 100 500] [--repeats 7] [--threads 2]
       [--checkpoint runs/encoder_nordland_mnv2.pt] [--out bench/results/encoder.md]
       [--mobilenet ../shared/models/mobilenet_v2_1.0_224.onnx] [--no-vit]
"""

from __future__ import annotations

import argparse
from pathlib import Path
import statistics
import sys
import tempfile
import time

from _common import write_result
import numpy as np
import torch


from vdna_pr_ros.backbones.dinov2 import (  # noqa: E402
    Dinov2Backbone, make_random_dinov2_checkpoint)
from vdna_pr_ros.config import EncoderConfig  # noqa: E402
from vdna_pr_ros.encoder.checkpoint import EncoderCheckpoint  # noqa: E402
from vdna_pr_ros.encoder.model import NeuronEncoder  # noqa: E402

VIT_B_NEURONS = 12 * 768
MOBILENET_NEURONS = 9344


def _ms(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return 1000 * (time.perf_counter() - t0)


def _histograms(n: int, bins: int, seed: int = 0) -> torch.Tensor:
    """ReLU-like window histograms: a spike at 0 plus a random smooth tail."""
    gen = torch.Generator().manual_seed(seed)
    hist = torch.rand((n, bins), generator=gen) ** 4
    hist[:, 0] += torch.rand(n, generator=gen) * bins / 4
    return hist / hist.sum(dim=1, keepdim=True)


def _encoders(bins_list, checkpoint):
    out = [(f'E default, {b} bins', NeuronEncoder(b, EncoderConfig()).eval()) for b in bins_list]
    if checkpoint:
        ckpt = EncoderCheckpoint.load(checkpoint)
        out.append((f'E from {Path(checkpoint).name}, {ckpt.calibration.bins} bins',
                    ckpt.encoder))
    return out


def _node_rows(onnx: str, repeats: int) -> list[tuple]:
    """Time the shipped E (via vdna-pr) and the quantile code next to a MobileNetV2 forward."""
    from vdna_pr_ros.backbones import build_backbone
    from vdna_pr_ros.config import BackboneConfig, DescriptorConfig
    from vdna_pr_ros.encoder.shipped import load_shipped
    from vdna_pr_ros.features.windows import WindowBatch
    from vdna_pr_ros.methods import build_method
    from vdna_pr_ros.vdna.calibration import Calibration

    backbone = build_backbone(BackboneConfig(kind='onnx', weights=onnx))
    n = sum(backbone.neurons_per_layer)
    calib = Calibration(backbone.backbone_id, tuple(backbone.layer_names),
                        tuple(backbone.neurons_per_layer), 500, torch.zeros(n), torch.ones(n))
    image = [np.random.default_rng(0).integers(0, 256, (224, 224, 3), dtype=np.uint8)]
    # a 5-frame window of ReLU-like counts: 14x14 / 7x7 positions per frame
    hist = _histograms(n, 500)
    counts = (hist * 5 * 196).round().to(torch.int32)[None]
    batch = WindowBatch(counts, torch.zeros(1, 5, n), None)
    methods = [('vdna-pr, shipped E', build_method(DescriptorConfig(method='vdna-pr'),
                                                   calib.meta())),
               ('vdna-quantile', build_method(DescriptorConfig(method='vdna-quantile'),
                                              calib.meta()))]
    if methods[0][1].name != 'vdna-pr' or load_shipped() is None:
        raise SystemExit('the shipped encoder does not fit this MobileNetV2; see the log')
    backbone.forward(image)
    rows = []
    for label, method in methods:
        method.describe_windows(batch)  # warm-up
        fwd_ms, enc_ms = [], []
        for _ in range(repeats):
            fwd_ms.append(_ms(lambda: backbone.forward(image)))
            enc_ms.append(_ms(lambda: method.describe_windows(batch)))
        ratio = statistics.median(e / f for e, f in zip(enc_ms, fwd_ms))
        rows.append((f'{label}: one window, {n} MobileNetV2 neurons x 500 bins',
                     statistics.median(enc_ms), statistics.median(fwd_ms),
                     f'{100 * ratio:.1f} %'))
    return rows


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print (and optionally write) a markdown table."""
    parser = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    parser.add_argument('--bins', type=int, nargs='+', default=[100, 500])
    parser.add_argument('--repeats', type=int, default=7)
    parser.add_argument('--threads', type=int, default=0)
    parser.add_argument('--checkpoint', default='')
    parser.add_argument('--out', default='')
    parser.add_argument('--mobilenet', default='', help='ONNX MobileNetV2: time the node case')
    parser.add_argument('--no-vit', action='store_true', help='skip the ViT-B rows')
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    lines = []
    if args.mobilenet:
        lines += [f'torch {torch.__version__}, {torch.get_num_threads()} threads; the shared '
                  'MobileNetV2 forward of one 224 px image timed next to each descriptor', '',
                  '| descriptor of | ms (median) | MobileNetV2 forward ms (median) | '
                  'descriptor / forward (median) |', '|---|---|---|---|']
        lines += [f'| {what} | {ms:.1f} | {fwd:.1f} | {ratio} |'
                  for what, ms, fwd, ratio in _node_rows(args.mobilenet, args.repeats)]
    if args.no_vit:
        return _emit(lines, args.out)
    with tempfile.TemporaryDirectory() as tmp:
        weights = make_random_dinov2_checkpoint(Path(tmp) / 'vitb14.pth', 'vitb14')
        vit = Dinov2Backbone(str(weights), arch='vitb14', image_size=224)
    image = [np.random.default_rng(0).integers(0, 256, (224, 224, 3), dtype=np.uint8)]
    vit.forward(image)  # warm-up
    rows = []
    for name, encoder in _encoders(args.bins, args.checkpoint):
        for label, n in (('ViT-B', VIT_B_NEURONS), ('MobileNetV2', MOBILENET_NEURONS)):
            hist = _histograms(n, encoder.bins)
            encoder.encode(hist)  # warm-up
            # interleaved: the load of a shared machine drifts, so each E timing is divided by
            # a ViT forward timed right next to it and the median ratio is reported
            vit_ms, enc_ms = [], []
            for _ in range(args.repeats):
                vit_ms.append(_ms(lambda: vit.forward(image)))
                enc_ms.append(_ms(lambda: encoder.encode(hist)))
            ratio = statistics.median(e / v for e, v in zip(enc_ms, vit_ms))
            rows.append((f'{name}: one window, {n} {label} neurons',
                         statistics.median(enc_ms), statistics.median(vit_ms),
                         f'{100 * ratio:.1f} %'))
    if lines:
        lines.append('')
    lines += [f'torch {torch.__version__}, {torch.get_num_threads()} threads; DINOv2 ViT-B/14 '
              'forward of one 224 px image timed next to each E timing', '',
              '| E encodes | E ms (median) | ViT-B forward ms (median) | E / forward (median) |',
              '|---|---|---|---|']
    lines += [f'| {what} | {ms:.1f} | {vit:.1f} | {ratio} |' for what, ms, vit, ratio in rows]
    return _emit(lines, args.out)


def _emit(lines: list[str], out: str) -> int:
    text = '\n'.join(lines)
    print(text)
    if out:
        write_result(out, text)
    return 0


if __name__ == '__main__':
    sys.exit(main())

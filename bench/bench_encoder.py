"""
Benchmark the neuron encoder E against one DINOv2 ViT-B/14 forward, side by side in one run.

Target (issue 3): encoding every neuron of one window (9216 ViT-B neurons: 12 blocks x 768)
costs <= 10 % of one ViT-B/14 forward at 224 px on this CPU. Also times the 9344 neurons of the
shared MobileNetV2's last 11 ReLU6 layers and, with --checkpoint, a trained E. The ViT-B has
random weights in the official layout (timing only; no pretrained weights are available here).

Usage: python bench/bench_encoder.py [--bins 100 500] [--repeats 7] [--threads 2]
       [--checkpoint runs/encoder_nordland_mnv2.pt] [--out bench/results/encoder.md]
"""

from __future__ import annotations

import argparse
from pathlib import Path
import statistics
import sys
import tempfile
import time

import numpy as np
import torch

from vdna_pr_ros.backbones.dinov2 import Dinov2Backbone, make_random_dinov2_checkpoint
from vdna_pr_ros.config import EncoderConfig
from vdna_pr_ros.encoder.checkpoint import EncoderCheckpoint
from vdna_pr_ros.encoder.model import NeuronEncoder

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


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print (and optionally write) a markdown table."""
    parser = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    parser.add_argument('--bins', type=int, nargs='+', default=[100, 500])
    parser.add_argument('--repeats', type=int, default=7)
    parser.add_argument('--threads', type=int, default=0)
    parser.add_argument('--checkpoint', default='')
    parser.add_argument('--out', default='')
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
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
    lines = [f'torch {torch.__version__}, {torch.get_num_threads()} threads; DINOv2 ViT-B/14 '
             'forward of one 224 px image timed next to each E timing', '',
             '| E encodes | E ms (median) | ViT-B forward ms (median) | E / forward (median) |',
             '|---|---|---|---|']
    lines += [f'| {what} | {ms:.1f} | {vit:.1f} | {ratio} |' for what, ms, vit, ratio in rows]
    text = '\n'.join(lines)
    print(text)
    if args.out:
        Path(args.out).write_text(text + '\n')
    return 0


if __name__ == '__main__':
    sys.exit(main())

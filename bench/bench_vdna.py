"""
Benchmark the VDNA engine side by side in one run (issue 'Foundation').

Prints, for DINOv2 ViT-B/14 at 224 px (random weights in the official layout: timing only) and
for the shared MobileNetV2 (real weights):
1. binning one frame vs that frame's backbone forward (target: binning <= 10 %);
2. vectorised binning vs a per-neuron ``torch.histc`` loop on the same activations (target:
   >= 20x faster, identical counts);
3. the sliding-window push time for L = 1, 5, 25 (target: flat in L).

Usage: python bench/bench_vdna.py [--mobilenet ../shared/models/mobilenet_v2_1.0_224.onnx]
       [--repeats 10] [--threads 2] [--out bench/results/vdna.md]
"""

from __future__ import annotations

import argparse
from pathlib import Path
import statistics
import sys
import tempfile
import time

from _common import MOBILENET, write_result
import numpy as np
import torch


from vdna_pr_ros.backbones import build_backbone  # noqa: E402
from vdna_pr_ros.backbones.dinov2 import (  # noqa: E402
    Dinov2Backbone, make_random_dinov2_checkpoint)
from vdna_pr_ros.vdna.calibration import calibrate  # noqa: E402
from vdna_pr_ros.vdna.histogram import Binner, histc_reference  # noqa: E402
from vdna_pr_ros.vdna.window import SlidingWindow  # noqa: E402


def _median_ms(fn, repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1000 * statistics.median(times)


def bench_backbone(name: str, backbone, bins: int, repeats: int) -> list[str]:
    """Forward vs binning vs histc loop, and window pushes, for one backbone."""
    rng = np.random.default_rng(0)
    images = [rng.integers(0, 256, (480, 640, 3), dtype=np.uint8) for _ in range(4)]
    calib = calibrate(backbone, [images], bins)
    binner = Binner(calib)
    frame = images[:1]
    layers = backbone.forward(frame)
    fwd = _median_ms(lambda: backbone.forward(frame), repeats)
    binning = _median_ms(lambda: binner.bin_batch(layers), repeats)
    t0 = time.perf_counter()
    reference = histc_reference(layers, calib)
    loop = 1000 * (time.perf_counter() - t0)
    identical = torch.equal(binner.bin_batch(layers)[0].to(torch.int64), reference)
    counts = binner.bin_batch(layers)[0]
    push = {}
    for seq_len in (1, 5, 25):
        window = SlidingWindow(seq_len, calib.n_neurons, bins, dtype=counts.dtype)
        for _ in range(seq_len):
            window.push(counts)
        push[seq_len] = _median_ms(lambda: window.push(counts), repeats * 5)
    return [f'| {name} | {calib.n_neurons} | {bins} | {fwd:.1f} | {binning:.2f} | '
            f'{100 * binning / fwd:.1f} % | {loop:.0f} | {loop / binning:.0f}x | '
            f'{"yes" if identical else "NO"} | {push[1]:.2f} / {push[5]:.2f} / {push[25]:.2f} |']


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print a Markdown table."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument('--mobilenet', default=str(MOBILENET))
    p.add_argument('--bins', type=int, default=500)
    p.add_argument('--repeats', type=int, default=10)
    p.add_argument('--threads', type=int, default=2)
    p.add_argument('--out', help='also write the table to this Markdown file')
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    rows = ['| backbone | neurons | bins | forward ms | binning ms | binning / forward | '
            'histc loop ms | speed-up | identical counts | push ms L=1 / 5 / 25 |',
            '|---|---|---|---|---|---|---|---|---|---|']
    with tempfile.TemporaryDirectory() as tmp:
        ckpt = make_random_dinov2_checkpoint(Path(tmp) / 'dinov2_vitb14_random.pth')
        dino = Dinov2Backbone(str(ckpt), arch='vitb14', threads=args.threads)
        rows += bench_backbone('DINOv2 ViT-B/14 224 px (random weights)', dino, args.bins,
                               args.repeats)
    if Path(args.mobilenet).is_file():
        mnv2 = build_backbone(f'onnx:{args.mobilenet}')
        rows += bench_backbone('MobileNetV2 (shared ONNX, last 11 layers)', mnv2, args.bins,
                               args.repeats)
    else:
        print(f'skipping MobileNetV2: {args.mobilenet} not found', file=sys.stderr)
    table = '\n'.join(rows)
    print(table)
    if args.out:
        write_result(args.out, table)
    return 0


if __name__ == '__main__':
    sys.exit(main())
